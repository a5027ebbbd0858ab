"""One synchronised pair of detections -> measurements: a pure function, no threads, no state.

:func:`measure_pair` takes what the loop knows about one pair (each camera's markers, exposure
time, gimbal angles and rates at that exposure, the filter's tip velocity) and returns the
camera poses, the triangulated markers, the board pose and tip, or the single-camera (PnP) tip
when only one camera sees the board, plus the events the loop counts as faults.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from tracker.board import BoardModel, BoardPose, fit_board
from tracker.counters import ms
from tracker.estimation import (
    MarkerTriangulation,
    _ray_distance_m,
    fast_undistort_normalized,
    stereo_corners,
    triangulate_markers,
)
from tracker.types import StereoResult
from vision.transforms import apply_T, rodrigues_to_T

log = logging.getLogger(__name__)


@dataclass
class PairInput:
    """What the loop knows about one pair (or group of N >= 2 synchronised frames), per camera.

    markers : {camera: (ids (N,), corners_px (N, 4, 2))}.
    t_exposure_ns : {camera: mid-exposure time}.
    angles_rad : {camera: (pan, tilt) of its gimbal at that exposure, or None (no encoder data)}.
    rates_rad_s : {camera: (pan, tilt) angular rates at that exposure, or None}.
    velocity_m_s : the filter's tip velocity at the pair time (motion compensation), or None.
    """

    markers: dict[str, tuple[np.ndarray, np.ndarray]]
    t_exposure_ns: dict[str, int]
    angles_rad: dict[str, tuple[float, float] | None]
    rates_rad_s: dict[str, tuple[float, float] | None] = field(default_factory=dict)
    velocity_m_s: np.ndarray | None = None

    @property
    def t_pair_ns(self) -> int:
        t = list(self.t_exposure_ns.values())
        return sum(t) // len(t)


@dataclass
class PairMeasurement:
    """The measurements of one pair.

    T_world_cam : {camera: pose at its exposure} for cameras with encoder data.
    fast : a gimbal axis turned faster than the limit during an exposure (no tip measured).
    markers : the triangulated markers (empty without two poses).
    pose : the board fit (None: not measured, rejected, or taken while fast).
    mono : (tip_world_m, T_world_board) from one camera's PnP when there is no stereo tip.
    events : fault names to count ("stale_encoder", "fit_rejected", "fast_gimbal_frames").
    latency_ms : {"pose", "triangulate", "fit"}.
    """

    T_world_cam: dict[str, np.ndarray]
    fast: bool
    markers: MarkerTriangulation
    pose: BoardPose | None
    mono: tuple[np.ndarray, np.ndarray] | None
    events: list[str]
    latency_ms: dict[str, float]

    @property
    def tip_world_m(self) -> np.ndarray | None:
        return None if self.pose is None else self.pose.tip_world_m


def measure_pair(pair: PairInput, *, cameras: dict, gimbals: dict, board: BoardModel, config,
                 clock=time.monotonic_ns) -> PairMeasurement:
    """Measure one pair (module docstring).

    Parameters
    ----------
    pair : :class:`PairInput`.
    cameras : {camera: CameraModel}, in the triangulation's camera order.
    gimbals : {camera: GimbalModel of its gimbal}.
    board : the tracked board.
    config : :class:`tracker.config.MeasureConfig`.
    clock : for the stage latencies only.
    """
    events: list[str] = []
    lat: dict[str, float] = {}
    t0 = clock()
    T_world_cam, fast = {}, False
    for c, a in pair.angles_rad.items():
        if a is None:
            continue
        T_world_cam[c] = gimbals[c].T_world_cam(*a)
        w = pair.rates_rad_s.get(c)
        if config.max_measure_rate_rad_s and w is not None and max(abs(w[0]), abs(w[1])) > config.max_measure_rate_rad_s:
            fast = True
    t1 = clock()
    lat["pose"] = ms(t0, t1)
    if len(T_world_cam) < len(pair.angles_rad):
        events.append("stale_encoder")

    tri = MarkerTriangulation.empty()
    corners = None  # two views: their undistorted corners, shared with the refinement's re-triangulation
    if len(T_world_cam) >= 2:
        cams = [c for c in cameras if c in T_world_cam]
        T_tri = T_world_cam
        if config.motion_compensation and pair.velocity_m_s is not None:
            T_tri = motion_compensated(T_world_cam, pair.t_exposure_ns, pair.t_pair_ns, pair.velocity_m_s)
        try:
            if len(cams) == 2 and config.method == "midpoint":
                corners = stereo_corners([cameras[c] for c in cams], [pair.markers[c] for c in cams])
            tri = triangulate_views(cameras, T_tri, pair.markers, cams, config.method, corners=corners)
        except Exception as exc:
            log.debug("triangulation failed: %s", exc)
    t2 = clock()
    lat["triangulate"] = ms(t1, t2)
    pose = None
    if len(tri):
        try:
            pose = fit_board(board, tri)
        except Exception as exc:
            log.debug("board fit failed: %s", exc)
        if pose is not None and pose.rms_m > config.max_fit_rms_m:
            events.append("fit_rejected")
            pose = None
        if pose is not None and config.refine_angles:  # tracker.angle_refine
            from tracker.angle_refine import remeasure

            T_world_cam, tri, pose = remeasure(pair, T_world_cam, tri, pose, cameras=cameras, gimbals=gimbals,
                                               board=board, config=config, corners=corners)
    lat["fit"] = ms(t2, clock())

    # a pose taken while a gimbal slews fast is smeared and timing-sensitive: the markers are
    # still reported, but the tip does not enter the filter
    if fast and pose is not None:
        events.append("fast_gimbal_frames")
        pose = None
    mono = None
    if pose is None and not fast and config.mono_sigma_m:
        # no stereo tip: one camera that sees the board still locates it (PnP), far less
        # precisely in depth; that keeps the filter's track, so the other camera can be pointed
        # from 3D instead of searching. Never reported as a measured tip.
        mono = mono_tip(pair.markers, T_world_cam, cameras, board)
    return PairMeasurement(T_world_cam, fast, tri, pose, mono, events, lat)


def triangulate_views(cameras: dict, T_world_cam: dict, markers: dict, cams: list, method: str, *, corners=None):
    """The markers of the views ``cams``: the two-view path for a pair (``corners``: its
    :class:`tracker.estimation.StereoCorners`, if made), :func:`triangulate_markers_n` for more."""
    if len(cams) == 2:
        return triangulate_markers([cameras[c] for c in cams], [T_world_cam[c] for c in cams],
                                   [markers[c] for c in cams], method=method, corners=corners)
    return triangulate_markers_n([cameras[c] for c in cams], [T_world_cam[c] for c in cams],
                                 [markers[c] for c in cams], method=method)


def triangulate_markers_n(cameras: list, T_world_cams: list, detections: list, method: str = "midpoint",
                          ) -> MarkerTriangulation:
    """Every corner of every marker seen by two or more of V >= 2 views, triangulated from all
    the views that see it (least-squares midpoint for > 2 views,
    :func:`vision.triangulation.triangulate_rays`; other methods through
    :func:`vision.triangulation.triangulate_pixels`). A marker id decoded twice in one view is
    ambiguous there and that view is left out for it. ``ray_gap_m``: the sum of the corner's
    distances from the rays of the views that saw it (two views: as
    :func:`tracker.estimation.triangulate_markers`); ``reproj_err_px``: the largest reprojection
    error over them.
    """
    V = len(cameras)
    if V < 2 or len(T_world_cams) != V or len(detections) != V:
        raise ValueError(f"triangulate_markers_n needs >= 2 views with poses and detections, got {V}")
    rows: list[dict[int, int]] = []  # per view: {marker id: row in its detections}, duplicates left out
    for ids, _ in detections:
        lst = np.asarray(ids, np.int64).ravel().tolist()
        first = {}
        for k, i in enumerate(lst):
            first[i] = -1 if i in first else k
        rows.append({i: k for i, k in first.items() if k >= 0})
    count: dict[int, int] = {}
    for r in rows:
        for i in r:
            count[i] = count.get(i, 0) + 1
    ids = np.asarray(sorted(i for i, n in count.items() if n >= 2), np.int64)
    if not len(ids):
        return MarkerTriangulation.empty()
    M = len(ids)
    uv = []
    for (_, corners), r in zip(detections, rows, strict=True):
        c = np.asarray(corners, float).reshape(-1, 4, 2)
        u = np.full((M, 4, 2), np.nan)
        hit = [(m, r[i]) for m, i in enumerate(ids.tolist()) if i in r]
        if hit:
            u[[m for m, _ in hit]] = c[[k for _, k in hit]]
        uv.append(u.reshape(-1, 2))
    Ts = [np.asarray(T, float) for T in T_world_cams]
    if method == "midpoint":
        p, gap, err = _midpoint_n(cameras, Ts, uv)
    else:
        from vision.triangulation import triangulate_pixels

        tri = triangulate_pixels(list(cameras), Ts, uv, method=method)
        p, err = tri.p_world_m, np.asarray(tri.reproj_err_px, float)
        gap = np.zeros(len(p))
        with np.errstate(invalid="ignore"):
            for cam, T, u in zip(cameras, Ts, uv, strict=True):
                seen = np.isfinite(u).all(1)
                if seen.any():
                    gap[seen] += _ray_distance_m(cam, T, u[seen], p[seen])
    ok = np.all(np.isfinite(p.reshape(M, 4, 3)), axis=(1, 2))
    return MarkerTriangulation(ids=ids[ok], corners_world_m=p.reshape(M, 4, 3)[ok],
                               ray_gap_m=gap.reshape(M, 4)[ok], reproj_err_px=err.reshape(M, 4)[ok])


def _midpoint_n(cameras: list, Ts: list, uv: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares midpoint of V views for N points (NaN pixels: not seen): (p (N, 3), ray gap
    sum (N,), largest reprojection error (N,)). Each view's pixels are undistorted once
    (:func:`tracker.estimation.fast_undistort_normalized`, as the two-view path) and its rays
    reused for the ray distances: the general path undistorted every view twice with the
    Gauss-Newton method, ~7x the cost for four views."""
    from vision.triangulation import triangulate_rays

    V, N = len(uv), len(uv[0])
    dirs = np.full((V, N, 3), np.nan)
    seen = np.zeros((V, N), bool)
    for v, (cam, T, u) in enumerate(zip(cameras, Ts, uv, strict=True)):
        seen[v] = np.isfinite(u).all(1)
        if seen[v].any():
            xy = fast_undistort_normalized(cam, u[seen[v]])
            dirs[v, seen[v]] = xy @ T[:3, :2].T + T[:3, 2]  # R @ (x, y, 1)
    centres = np.stack([T[:3, 3] for T in Ts])
    p, _ = triangulate_rays(centres, dirs)
    with np.errstate(invalid="ignore"):
        d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        dist = np.linalg.norm(np.cross(p[None] - centres[:, None], d), axis=-1)  # (V, N)
        gap = np.where(seen, dist, 0.0).sum(0)
        err = np.full(N, -np.inf)
        fin = np.isfinite(p).all(1)
        for v, (cam, T, u) in enumerate(zip(cameras, Ts, uv, strict=True)):
            p_cam = (p[fin] - T[:3, 3]) @ T[:3, :3]
            e = np.full(N, np.inf)  # behind a camera that saw it: inf
            if len(p_cam):
                proj = cam.project_opencv(p_cam)
                e[fin] = np.where(p_cam[:, 2] > 0, np.sqrt(((proj - u[fin]) ** 2).sum(-1)), np.inf)
            err = np.where(seen[v], np.maximum(err, e), err)
    bad = ~np.isfinite(p).all(1)
    err[bad] = np.nan
    gap[bad] = np.nan
    return p, gap, err


def motion_compensated(T_world_cam: dict, t_exposure_ns: dict, t_pair_ns: int, velocity_m_s: np.ndarray) -> dict:
    """Camera poses that make the two exposures simultaneous at ``t_pair_ns``.

    The cameras expose at slightly different times (free-running triggers, timestamp jitter);
    meanwhile the tip moves ~1 mm per ms at full slew. A camera at time t_c seeing the target
    X + v (t_c - t_pair) sees the same rays as a camera shifted by -v (t_c - t_pair) seeing X:
    so shift each camera centre by the filter's velocity and triangulate X at t_pair. (The
    board's rotation over a few ms is neglected.)
    """
    out = {}
    for c, T in T_world_cam.items():
        T2 = T.copy()
        T2[:3, 3] -= velocity_m_s * ((t_exposure_ns[c] - t_pair_ns) * 1e-9)
        out[c] = T2
    return out


def mono_tip(markers: dict, T_world_cam: dict, cameras: dict, board: BoardModel):
    """(tip_world_m, T_world_board) from the camera seeing most board markers (solvePnP), or None."""
    import cv2

    best = None
    for c, (ids, _) in markers.items():
        if c not in T_world_cam:
            continue
        on = np.isin(ids, board.ids)
        if on.sum() and (best is None or on.sum() > best[1]):
            best = (c, int(on.sum()), on)
    if best is None:
        return None
    c, _, on = best
    ids, corners_px = markers[c]
    obj = board.corners_of(ids[on]).reshape(-1, 3)
    img = corners_px[on].reshape(-1, 2)
    cam = cameras[c]
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not ok:
        return None
    T_cam_board = rodrigues_to_T(rvec.ravel(), tvec.ravel())
    if T_cam_board[2, 3] <= 0:
        return None
    T_world_board = T_world_cam[c] @ T_cam_board
    return apply_T(T_world_board, board.tip_point_m), T_world_board


def stereo_result(frame_index: int, jobs: dict, dets: dict, meas: PairMeasurement, out, *, boom, angles_rad: dict,
                  image_error_px: dict, control_rad_s: dict, latency_ms: dict, dropped: dict, camera_names,
                  tracked_id: int) -> StereoResult:
    """The loop's published record of one pair: its measurements, the filter's output ``out``,
    the boom configuration, the control step, the latencies and drop counts."""
    t_exp = [j.t_exposure_ns for j in jobs.values()]
    tri, pose = meas.markers, meas.pose
    return StereoResult(
        frame_index=frame_index,
        t_ns=int(sum(t_exp) // len(t_exp)),
        T_world_cam=meas.T_world_cam,
        angles_rad=angles_rad,
        marker_ids=tri.ids,
        marker_corners_world_m=tri.corners_world_m,
        tip_world_m=meas.tip_world_m,
        tip_filtered_world_m=out.position_m,
        tip_velocity_m_s=out.velocity_m_s,
        T_world_board=None if pose is None else pose.T_world_board,
        boom=boom,
        image_error_px=image_error_px,
        control_rad_s=control_rad_s,
        detections={c: (dets[c].ids, dets[c].corners_px) for c in camera_names},
        latency_ms=latency_ms,
        dropped=dropped,
        lost={c: tracked_id not in dets[c].ids.tolist() for c in camera_names},
        triangulation_residual=tri.ray_gap_m.mean(axis=1) if len(tri) else np.zeros(0),
        roi_px={c: dets[c].roi for c in camera_names},
        reproj_err_px=np.sqrt(np.mean(tri.reproj_err_px**2, axis=1)) if len(tri) else np.zeros(0),
        fit_rms_m=None if pose is None else pose.rms_m,
        gated=out.gated,
        t_exposure_ns={c: j.t_exposure_ns for c, j in jobs.items()},
        seq={c: j.seq for c, j in jobs.items()},
    )


def rig_for_models(rig, config):
    """The rig file as the loop uses it with ``config`` (:class:`tracker.config.MeasureConfig`):
    unchanged, or a copy without the models switched off (``encoder_model``: no periodic-error
    terms; ``lens_model``: OpenCV's five coefficients fitted to the full lens). For ablations."""
    import copy

    if config.encoder_model and config.lens_model:
        return rig
    rig = copy.deepcopy(rig)
    if not config.encoder_model:
        for g in rig.gimbals.values():
            for a in (g.pan, g.tilt):
                a.encoder_fourier_ticks, a.encoder_fourier_sigma_ticks = [], []
                a.gear_fourier_ticks, a.gear_fourier_sigma_ticks = [], []
    if not config.lens_model:
        rig.cameras = {k: c.five_coefficient_equivalent() for k, c in rig.cameras.items()}
    return rig
