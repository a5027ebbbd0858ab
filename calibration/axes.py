"""Calibration step 2: the two axes of one gimbal from views of a large coded pattern.

The gimbal turns one axis at a time through a wide range while its camera watches a pattern
that stays fixed relative to the gimbal base. Each frame's pattern pose (solvePnP) and the
encoder readings give, in closed form:

- the relative camera motions ``T_cam_r_cam_i = T_cam_r_pattern · T_cam_i_pattern⁻¹`` of one
  sweep are screw motions about the moving axis (expressed in the camera frame of the reference
  frame r): the rotation vectors, regressed on the encoder tick differences, give the axis
  direction, the encoder sign and a gear-ratio check; ``(I − R_i) q = t_i − ω (ω·t_i)`` gives a
  point on the axis (the seed's circle fits of the pattern paths, done with all frames at once);
- the tilt axis is fixed in the camera frame; the pan axis seen at tilt θ_t0 maps back to home
  through ``exp([S_tilt] θ_t0)``;

then a bundle adjustment over every corner of every frame refines both screw axes, the pattern
pose(s), the backlash of each axis (when the data approach stops from both directions) and,
optionally, the intrinsics, with a robust loss.

Conventions of the result (documented in the rig file's provenance):

- base frame = camera frame at home, ``M_gimbal_cam = I`` (:func:`calibration.bundle.canonical_base`
  re-expresses it with z along the pan axis);
- home = the encoder readings ``zero_ticks``: taken from the input rig when given, otherwise the
  middle of the swept tick range of each axis;
- ω_pan points "up" (against the camera's y axis at home), ω_tilt along the camera's +x at
  home; the encoder sign follows from the data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.bundle import GIMBAL, Bundle, GimbalState, Observations, to_camera_home_base
from calibration.tick_history import TickHistory, with_effective_ticks
from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.gimbal import TICKS_PER_MOTOR_TURN, AxisModel, GimbalModel
from vision.transforms import adjoint, exp_se3, invert_T, log_so3, screw_axis

SWEEP_TAGS = {"pan": 1, "tilt": 2, "grid": 3}


@dataclass(frozen=True)
class PatternView:
    """One camera frame of a calibration pattern with the encoder readings at that frame.

    ``ids`` (M,) marker ids, ``corners_px`` (M, 4, 2) OpenCV order, OpenCV pixels. ``approach``
    is the direction (+1/-1, 0 unknown) each axis (pan, tilt) moved last before stopping.
    ``sweep`` names which axis was being swept ("pan", "tilt") or "grid" for combined poses.
    """

    pan_ticks: float
    tilt_ticks: float
    ids: np.ndarray
    corners_px: np.ndarray
    sweep: str = "grid"
    pattern: str = "pattern"
    approach: tuple[int, int] = (0, 0)
    t_ns: int = 0
    #: encoder reads from the start of the view's last move to its exposure (None: only the readings above)
    history: TickHistory | None = None


@dataclass(frozen=True)
class PatternGeometry:
    """Marker corners of one pattern in its own frame: ``corners_m[id]`` (4, 3) [m]."""

    name: str
    corners_m: dict[int, np.ndarray]

    @classmethod
    def from_board(cls, name: str, board) -> PatternGeometry:
        """From any board with ``all_corners() -> (ids (M,), corners (M, 4, 3))``."""
        ids, corners = board.all_corners()
        return cls(name, {int(i): np.asarray(c, float) for i, c in zip(ids, corners, strict=True)})

    def match(self, ids: np.ndarray, corners_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Object points (K, 3) and image points (K, 2) for the detected ids known to this pattern."""
        P, uv = [], []
        for i, c in zip(np.asarray(ids).ravel(), np.asarray(corners_px).reshape(-1, 4, 2), strict=True):
            if int(i) in self.corners_m:
                P.append(self.corners_m[int(i)])
                uv.append(c)
        if not P:
            return np.zeros((0, 3)), np.zeros((0, 2))
        return np.concatenate(P), np.concatenate(uv)


def grazing_markers(T_cam_obj: np.ndarray, geo: PatternGeometry, ids: np.ndarray, max_view_angle_deg: float) -> np.ndarray:
    """Boolean mask (M,) of markers seen at more than ``max_view_angle_deg`` from their normal.

    Corners of strongly foreshortened markers are detected with a bias of pixels (on the
    virtual rig: 1-4 px at 77 deg against 0.02-0.2 px below 65 deg), so they are left out.
    """
    out = np.zeros(len(ids), bool)
    C = invert_T(T_cam_obj)[:3, 3]  # camera centre in the object frame
    for k, i in enumerate(np.asarray(ids).ravel()):
        P = geo.corners_m.get(int(i))
        if P is None:
            continue
        n = np.cross(P[1] - P[0], P[3] - P[0])
        v = C - P.mean(0)
        cosang = abs(n @ v) / (np.linalg.norm(n) * np.linalg.norm(v))
        out[k] = np.degrees(np.arccos(np.clip(cosang, 0, 1))) > max_view_angle_deg
    return out


def drop_grazing(camera: CameraModel, geo: PatternGeometry, ids: np.ndarray, corners_px: np.ndarray,
                 max_view_angle_deg: float = 70.0) -> tuple[np.ndarray, np.ndarray]:
    """(ids, corners) without the markers seen too obliquely (pose from a first PnP on all)."""
    P, uv = geo.match(ids, corners_px)
    if len(P) < 8:
        return ids, corners_px
    T, _ = solve_pnp(camera, P, uv)
    bad = grazing_markers(T, geo, ids, max_view_angle_deg)
    keep = ~bad
    if sum(int(i) in geo.corners_m for i in np.asarray(ids)[keep]) < 2:
        return ids, corners_px
    return np.asarray(ids)[keep], np.asarray(corners_px)[keep]


def solve_pnp(camera: CameraModel, P_obj_m: np.ndarray, uv_px: np.ndarray) -> tuple[np.ndarray, float]:
    """T_cam_obj (4, 4) and the RMS reprojection error [px] from >= 6 correspondences.

    SQPnP (globally optimal, planar or not) starts, Levenberg-Marquardt refines.
    """
    P = np.ascontiguousarray(P_obj_m, dtype=np.float64).reshape(-1, 1, 3)
    uv = np.ascontiguousarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
    if len(P) < 6:
        raise EstimationError(f"solvePnP needs at least 6 points, got {len(P)}")
    ok, rvec, tvec = cv2.solvePnP(P, uv, camera.K, camera.dist, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise EstimationError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(P, uv, camera.K, camera.dist, rvec, tvec)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    pred = camera.project(P.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3])
    rms = float(np.sqrt(np.mean(np.sum((pred - uv.reshape(-1, 2)) ** 2, 1))))
    return T, rms


@dataclass(frozen=True)
class AxisFit:
    """Closed-form fit of one axis from one sweep (in the camera frame of the sweep's reference view)."""

    omega_cam: np.ndarray  # (3,) unit, oriented along +angle of increasing ticks
    q_cam_m: np.ndarray  # (3,) point on the axis closest to the reference camera centre
    rad_per_tick: float  # measured |dθ/dticks|
    span_rad: float  # swept angle range
    n_views: int
    ref_view: int  # index into the views list
    fit_rms_rad: float  # rotation vector residual RMS


def fit_axis_from_poses(T_cam_pattern: list[np.ndarray], ticks: np.ndarray, *, name: str = "axis",
                        min_span_deg: float = 5.0, min_views: int = 4) -> AxisFit:
    """Axis line from pattern poses during a sweep of one axis (closed form, all frames).

    Parameters
    ----------
    T_cam_pattern : K poses (4, 4) of the (fixed) pattern in the moving camera.
    ticks : (K,) encoder readings of the swept axis.
    """
    ticks = np.asarray(ticks, float)
    K = len(T_cam_pattern)
    if K < min_views:
        raise EstimationError(f"{name}: only {K} views with the pattern in sight; need at least {min_views}")
    r = int(np.argmin(np.abs(ticks - np.median(ticks))))
    Tr = T_cam_pattern[r]
    A = [Tr @ invert_T(T) for T in T_cam_pattern]  # T_camr_cami
    rv = np.array([log_so3(a[:3, :3]) for a in A])
    dt = ticks - ticks[r]
    if np.sum(dt**2) <= 0:
        raise EstimationError(f"{name}: the encoder did not move during the sweep")
    g = (rv * dt[:, None]).sum(0) / np.sum(dt**2)
    k = float(np.linalg.norm(g))
    if k <= 0:
        raise EstimationError(f"{name}: no rotation seen during the sweep")
    w = g / k
    span = k * (ticks.max() - ticks.min())
    if np.degrees(span) < min_span_deg:
        raise EstimationError(
            f"{name}: the sweep covers only {np.degrees(span):.2f} deg; need at least {min_span_deg:g} deg "
            "to determine the axis (widen the rotation range)")
    fit_rms = float(np.sqrt(np.mean(np.sum((rv - np.outer(dt, g)) ** 2, 1))))
    rows, rhs = [], []
    for a in A:
        R, t = a[:3, :3], a[:3, 3]
        rows.append(np.eye(3) - R)
        rhs.append(t - w * (w @ t))
    rows.append(w[None, :])
    rhs.append(np.zeros(1))
    q = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return AxisFit(w, q, k, float(span), K, r, fit_rms)


@dataclass
class AxesResult:
    """Step 2 result for one gimbal (base frame = camera at home, M = I)."""

    model: GimbalModel
    backlash_rad: np.ndarray  # (2,) pan, tilt (0 when not determined)
    pan_fit: AxisFit
    tilt_fit: AxisFit
    rms_px: float
    n_views: int
    n_points: int
    gear_check: dict  # measured / nominal rad per tick per axis
    view_poses: list[np.ndarray]  # T_cam_pattern per used view (PnP)
    view_index: list[int]  # index of each used view in the input list
    residuals_px: np.ndarray  # (N, 2) final residuals
    point_view: np.ndarray  # (N,) index into view_index of each residual
    uv_px: np.ndarray  # (N, 2) observed points
    pattern_poses: dict[str, np.ndarray]  # T_gimbal_pattern
    cov: np.ndarray | None = None
    param_names: list[str] = field(default_factory=list)
    camera: CameraModel | None = None  # refined intrinsics if requested
    #: the bundle's approach-dependent offset per axis (signed; what was measured) and its sigma
    approach_offset_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))
    backlash_sigma_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))
    preloaded: tuple[bool, bool] = (False, False)
    #: the input views with the readings the estimate used (effective ticks, see calibration.tick_history)
    views: list = field(default_factory=list)
    #: per axis the scatter [deg] of its sweep's rotations against each candidate reading (choose_free_axes)
    reading_choice: dict = field(default_factory=dict)
    #: a preloaded tilt's flank change in the sweep (calibration.balance), None if not seen; then
    #: ``approach_offset_rad[1]`` is its dead band (signed: the angle past the change is the
    #: reading's minus it) and ``backlash_sigma_rad[1]`` its sigma
    flank_change: object = None


def parameters_significant(res, tag: str, p: float = 1e-3) -> bool:
    """Whether the parameters named ``*.<tag>*`` differ from 0 jointly (chi-square test, covariance)."""
    from scipy.stats import chi2

    idx = [i for i, n in enumerate(res.names) if f".{tag}" in n]
    if not idx:
        return False
    c = res.x[idx]
    C = res.cov[np.ix_(idx, idx)]
    stat = float(c @ np.linalg.lstsq(C, c, rcond=None)[0])
    return stat > chi2.isf(p, len(idx))


def classify_play(offset_rad: float, sigma_rad: float, *, min_play_rad: float = np.radians(0.02),
                  n_sigma: float = 3.0) -> tuple[float, bool]:
    """(backlash at rest [rad], preloaded) from the bundle's approach-dependent angle offset.

    A free gear stage lands on opposite flanks after moves in opposite directions: the offset
    between the two approaches is its backlash. A preloaded stage (gravity on the tilt axis) rests
    on the same flank after either approach: the offset is zero within its noise (or slightly
    negative: the servo's settling error also depends on the approach), and the play it has shows
    only under acceleration. Then the play at rest is 0 and the axis's zero lies on the loaded
    flank; reporting a negative "backlash" would be meaningless.
    """
    b, s = float(offset_rad), float(sigma_rad)
    if b > max(n_sigma * s, min_play_rad):
        return b, False
    return 0.0, True


def gravity_flank(model: GimbalModel, g_base: np.ndarray) -> int:
    """Tick direction (+-1) whose move leaves the tilt gear on the flank gravity holds it on.

    ``g_base``: gravity's direction in the gimbal base frame. The camera (its centre ~ the centre of
    mass) hangs off the tilt axis; gravity's torque about the axis pushes the output ahead of the
    horn in the angle direction sign(torque), which is where a move in the opposite tick direction
    (times the encoder sign) would leave it.
    """
    t = model.tilt
    c = model.M_gimbal_cam[:3, 3]
    tau = float(t.omega @ np.cross(c - t.q_m, np.asarray(g_base, float)))
    if abs(tau) < 1e-6:
        return 0
    return int(-np.sign(tau) * t.sign)


def choose_free_axes(camera: CameraModel, views: list[PatternView], patterns: list[PatternGeometry], *,
                     stamp_offset_ns: int = 0, min_views: int = 8) -> tuple[tuple[bool, bool], dict]:
    """Which axes are free (angle = extreme reading of the move) and which preloaded (angle =
    reading at the exposure), each from its own sweep.

    The camera's rotation about the swept axis (PnP of every view, relative to the middle one)
    is regressed on each candidate reading with a smooth curve of the reading (the periodic
    error, eccentricity) and a step between the two approach directions (the play); the
    candidate that leaves the smaller scatter is the axis's behaviour. Hunting and settling
    make the wrong candidate scatter by a tick or more (0.03 deg at the axis), which the PnP
    rotations resolve easily. Returns ((pan_free, tilt_free), {axis: {candidate: rms_deg}}).
    """
    geo = {p.name: p for p in patterns}
    free, info = [True, True], {}
    for axis, name in ((0, "pan"), (1, "tilt")):
        sel, poses = [], []
        # one board per sweep: rotations relative to each other are known only within one board
        pats = [v.pattern for v in views if v.sweep == name and v.history is not None and v.pattern in geo]
        if not pats:
            continue
        best = max(set(pats), key=pats.count)
        for v in views:
            if v.sweep != name or v.history is None or v.pattern != best:
                continue
            P, uv = geo[v.pattern].match(v.ids, v.corners_px)
            if len(P) < 8:
                continue
            poses.append(solve_pnp(camera, P, uv)[0])
            sel.append(v)
        if len(sel) < min_views or len({v.approach[axis] for v in sel}) < 2:
            continue
        cand = {}
        for key, f in (("extreme", True), ("at_exposure", False)):
            cand[key] = np.array([(with_effective_ticks(v, (f, f), stamp_offset_ns).pan_ticks,
                                   with_effective_ticks(v, (f, f), stamp_offset_ns).tilt_ticks)[axis] for v in sel])
        fit = fit_axis_from_poses(poses, cand["at_exposure"], name=f"{name} sweep", min_span_deg=0.0)
        Tr = poses[fit.ref_view]
        ang = np.array([log_so3((Tr @ invert_T(T))[:3, :3]) @ fit.omega_cam for T in poses])
        appr = np.array([v.approach[axis] for v in sel], float)
        rms = {}
        for key, tk in cand.items():
            x = (tk - tk.mean()) / max(np.ptp(tk), 1.0)
            A = np.stack([np.ones_like(x), x, x**2, x**3, appr], 1)
            r = ang - A @ np.linalg.lstsq(A, ang, rcond=None)[0]
            rms[key] = float(np.degrees(np.sqrt(np.sum(r**2) / max(len(r) - A.shape[1], 1))))
        free[axis] = rms["extreme"] <= rms["at_exposure"]
        info[name] = rms
    return (free[0], free[1]), info


def drop_reversed(views: list[PatternView], free: tuple[bool, bool], stamp_offset_ns: int = 0,
                  max_reversal_ticks: float = 2.0) -> list[PatternView]:
    """The views without those whose free axis went back by more than ``max_reversal_ticks``
    against its approach after reaching its extreme (:meth:`TickHistory.reversal`): the extreme
    reading then no longer gives its angle, and which flank it rests on depends on the dead band
    still to be estimated. On the virtual rig 2 of gimbal0's 163 step-2 views (0.017 deg each,
    a 5-tick reversal against a 4.4-tick dead band); kept, they shift its axis points."""
    out = []
    for v in views:
        h = v.history
        if h is not None and len(h.t_ns):
            r = h.reversal(int(v.t_ns) - int(stamp_offset_ns), tuple(v.approach))
            if any(f and r[a] > max_reversal_ticks for a, f in enumerate(free)):
                continue
        out.append(v)
    return out


def estimate_axes(camera: CameraModel, views: list[PatternView], patterns: list[PatternGeometry], *,
                  stamp_offset_ns: int = 0, max_reversal_ticks: float = 2.0, **kw) -> AxesResult:
    """Calibrate the pan and tilt axes of one gimbal (step 2); see :func:`estimate_axes_once`.

    Views with an encoder history (:class:`calibration.tick_history.TickHistory`) are first
    sorted into free and preloaded axes (:func:`choose_free_axes`); each axis's angles then come
    from the readings that hold for it (the stamp minus ``stamp_offset_ns`` is the exposure),
    and a preloaded axis has no play at rest; a view whose free axis reversed after its approach
    is left out (:func:`drop_reversed`). A preloaded tilt whose sweep crosses its balance
    angle gets its dead band from the flank change (:mod:`calibration.balance`; ``flank_change``,
    ``approach_offset_rad[1]``).
    """
    if not any(getattr(v, "history", None) is not None for v in views):
        res = estimate_axes_once(camera, views, patterns, **kw)
        res.views = list(views)
        return res
    free, info = choose_free_axes(camera, views, patterns, stamp_offset_ns=stamp_offset_ns)
    views = drop_reversed(views, free, stamp_offset_ns, max_reversal_ticks)
    eff = [with_effective_ticks(v, free, stamp_offset_ns) for v in views]
    res = estimate_axes_once(camera, eff, patterns, force_preloaded=(not free[0], not free[1]), **kw)
    fc = None
    if not free[1]:  # a preloaded tilt: its dead band shows where its load changes flank
        from calibration import balance

        home = (kw.get("zero_ticks") or (None, float(np.median([v.tilt_ticks for v in eff]))))[1]
        kw1 = {**kw, "encoder_harmonics": len(res.model.pan.encoder_fourier_ticks)}
        if not res.model.pan.gear_fourier_ticks:
            kw1["gear_min_span_deg"] = np.inf
        if kw1.get("initial") is None:  # warm start: the candidates differ only past the change
            kw1["initial"] = res.model

        def once(vs, flank):
            return estimate_axes_once(camera, vs, patterns, force_preloaded=(not free[0], True),
                                      flank_step=(False, flank), **kw1)

        fc, eff, res = balance.search(once, eff, home, res)
    res.views = eff
    res.reading_choice = info
    res.flank_change = fc
    return res


def estimate_axes_once(camera: CameraModel, views: list[PatternView], patterns: list[PatternGeometry], *,
                       gimbal: str = "gimbal0", servo_ids: tuple[int, int] = (1, 2),
                       gear_ratio: tuple[float, float] = (3.0, 3.0), zero_ticks: tuple[float, float] | None = None,
                       limits_rad: tuple[tuple[float, float], tuple[float, float]] | None = None,
                       refine: bool = True, refine_intrinsics: bool = False, min_span_deg: float = 5.0,
                       max_pnp_rms_px: float = 3.0, initial: GimbalModel | None = None,
                       encoder_harmonics: int = 2, force_preloaded: tuple[bool, bool] = (False, False),
                       flank_step: tuple[bool, bool] = (False, False),
                       gear_min_span_deg: float = 90.0) -> AxesResult:
    """Calibrate the pan and tilt axes of one gimbal (step 2) from the views' readings as given.

    Parameters
    ----------
    camera : intrinsics of the gimbal's camera (step 1).
    views : frames of the pan sweep (``sweep="pan"``, tilt constant), of the tilt sweep
        (``sweep="tilt"``, pan constant) and optionally combined poses (``"grid"``).
    patterns : geometry of every pattern the views may contain (matched by marker id).
    zero_ticks : encoder readings that define home (θ = 0); default the middle of each sweep.
    initial : start the bundle adjustment from this model (any base frame; its zero_ticks
        define home) instead of the closed-form sweep fits, which are then only reported.
    encoder_harmonics : Fourier terms of the periodic error of one horn turn estimated in the
        bundle (``AxisModel.encoder_fourier_ticks``; 0: none). The sweeps must cover a good part
        of a horn turn (the constant of the error is the zero, its mean over the sweep is not seen).
    gear_min_span_deg : the gimbal gear's eccentricity (once per output turn,
        ``AxisModel.gear_fourier_ticks``) is estimated when both sweeps span at least this much
        of the axis and the data show it (chi-square test); a narrow sweep sees only its slope.

    Raises
    ------
    EstimationError if a sweep is missing, too short, or the pattern is not seen often enough.
    """
    geo = {p.name: p for p in patterns}
    used, poses, objpts, imgpts = [], [], [], []
    for i, v in enumerate(views):
        if v.pattern not in geo:
            raise EstimationError(f"{gimbal}: view {i} names unknown pattern '{v.pattern}' (known: {sorted(geo)})")
        P, uv = geo[v.pattern].match(v.ids, v.corners_px)
        if len(P) < 8:
            continue
        T, rms = solve_pnp(camera, P, uv)
        if rms > max_pnp_rms_px:
            continue
        used.append(i)
        poses.append(T)
        objpts.append(P)
        imgpts.append(uv)
    if not used:
        raise EstimationError(f"{gimbal}: the calibration pattern was not seen in any of the {len(views)} views")
    sweeps = {}
    for name in ("pan", "tilt"):
        sel = [j for j, i in enumerate(used) if views[i].sweep == name]
        if not sel:
            raise EstimationError(f"{gimbal}: no usable view of the {name} sweep (pattern not seen or sweep missing)")
        # one pattern per sweep for the closed form: the most frequently seen one
        pats = [views[used[j]].pattern for j in sel]
        best = max(set(pats), key=pats.count)
        sel = [j for j in sel if views[used[j]].pattern == best]
        col = 0 if name == "pan" else 1
        tk = np.array([(views[used[j]].pan_ticks, views[used[j]].tilt_ticks)[col] for j in sel])
        sweeps[name] = (sel, tk, fit_axis_from_poses([poses[j] for j in sel], tk, name=f"{gimbal} {name} sweep",
                                                     min_span_deg=min_span_deg))
    nominal = [2 * np.pi / (TICKS_PER_MOTOR_TURN * g) for g in gear_ratio]
    all_ticks = np.array([(views[i].pan_ticks, views[i].tilt_ticks) for i in used])
    if zero_ticks is None:
        zp = 0.5 * (sweeps["pan"][1].min() + sweeps["pan"][1].max())
        zt = 0.5 * (sweeps["tilt"][1].min() + sweeps["tilt"][1].max())
        zero_ticks = (float(np.round(zp)), float(np.round(zt)))
    if initial is None:
        # --- tilt axis: fixed in the camera frame, expressed at the reference view
        tf = sweeps["tilt"][2]
        w_t, q_t = tf.omega_cam, tf.q_cam_m
        s_t = 1
        if w_t[0] < 0:  # orient along the camera's +x; the encoder sign absorbs the flip
            w_t, s_t = -w_t, -1
        lim = limits_rad or ((-np.pi, np.pi), (-np.pi, np.pi))
        tilt = AxisModel(servo_ids[1], w_t, q_t, zero_ticks[1], s_t, gear_ratio[1], lim[1])
        # --- pan axis seen at the pan sweep's tilt angle -> home
        pf = sweeps["pan"][2]
        sel_p = sweeps["pan"][0]
        tilt_ticks_pan = np.median([views[used[j]].tilt_ticks for j in sel_p])
        th_t0 = float(tilt.ticks_to_rad(tilt_ticks_pan))
        S_p_cam = screw_axis(pf.omega_cam, pf.q_cam_m)
        S_p = adjoint(exp_se3(tilt.screw * th_t0)) @ S_p_cam
        w_p, v_p = S_p[:3], S_p[3:]
        q_p = np.cross(w_p, v_p)
        s_p = 1
        if w_p[1] > 0:  # "up" = against the camera's y axis (y points down in OpenCV)
            w_p, s_p = -w_p, -1
        pan = AxisModel(servo_ids[0], w_p, q_p, zero_ticks[0], s_p, gear_ratio[0], lim[0])
        model = GimbalModel(camera=gimbal, pan=pan, tilt=tilt)
    else:
        model = to_camera_home_base(initial)
        model.camera = gimbal
        tf, pf = sweeps["tilt"][2], sweeps["pan"][2]
    gear_check = {"pan": pf.rad_per_tick / nominal[0], "tilt": tf.rad_per_tick / nominal[1]}
    # --- pattern poses in the base frame from the frame nearest home of each pattern
    pattern_names = sorted({views[i].pattern for i in used})
    pattern_poses = {}
    for pn in pattern_names:
        js = [j for j, i in enumerate(used) if views[i].pattern == pn]
        th = np.array([model.angles_from_ticks(*all_ticks[j]) for j in js])
        j = js[int(np.argmin(np.sum(th**2, 1)))]
        T_gc = model.T_gimbal_cam(*model.angles_from_ticks(*all_ticks[j]))
        pattern_poses[pn] = T_gc @ poses[j]
    # --- observations for the bundle
    obs = Observations.empty()
    obj_index = {pn: k for k, pn in enumerate(pattern_names)}
    for j, i in enumerate(used):
        v = views[i]
        obs.add_frame(cam=0, gimbal=0, obj=obj_index[v.pattern], kind=GIMBAL, P_obj_m=objpts[j],
                      uv_px=imgpts[j], ticks=(v.pan_ticks, v.tilt_ticks), approach=v.approach,
                      tag=SWEEP_TAGS.get(v.sweep, 0))
    appr = np.array([views[i].approach for i in used])
    # an axis's play is seen with both approaches, or (flank_step) past a loaded axis's flank change
    both = [bool(np.any(appr[:, a] > 0) and np.any(appr[:, a] < 0)) or flank_step[a] for a in range(2)]
    state = GimbalState(model, 0)
    result_cov, names = None, []
    cam_out = camera
    if refine:
        def solve(n_enc, gear):
            b = Bundle([camera], [state], [pattern_poses[pn] for pn in pattern_names], obs,
                       refine_intrinsics=refine_intrinsics, refine_backlash=any(both), refine_encoder=n_enc,
                       refine_gear=gear)
            return b, b.solve()

        span = [np.degrees(np.ptp(all_ticks[:, k]) * nominal[k]) for k in range(2)]
        gear = bool(min(span) >= gear_min_span_deg)
        b, res = solve(int(encoder_harmonics), gear)
        if gear and not parameters_significant(res, "gear"):
            gear = False
            b, res = solve(int(encoder_harmonics), gear)
        if encoder_harmonics and not parameters_significant(res, "enc"):
            encoder_harmonics = 0  # no periodic error the data can see: the simpler model
            b, res = solve(0, gear)
        cams, gims, objs = b.state_at(res.x)
        model, back = gims[0]
        cam_out = cams[0]
        offset = np.array(back, float)
        sig = np.zeros(2)
        for k, nm in enumerate(("pan", "tilt")):
            key = f"g0.{nm}.backlash"
            if key in res.names:
                i = res.names.index(key)
                sig[k] = float(np.sqrt(max(res.cov[i, i], 0.0)))
        if encoder_harmonics:
            for ax, nm in ((model.pan, "pan"), (model.tilt, "tilt")):
                idx = [res.names.index(f"g0.{nm}.enc{n}{cs}") for n in range(1, encoder_harmonics + 1) for cs in "cs"]
                ax.encoder_fourier_sigma_ticks = np.sqrt(np.maximum(np.diag(res.cov)[idx], 0)).reshape(-1, 2).tolist()
        if gear:
            for ax, nm in ((model.pan, "pan"), (model.tilt, "tilt")):
                idx = [res.names.index(f"g0.{nm}.gear{cs}") for cs in "cs"]
                ax.gear_fourier_sigma_ticks = np.sqrt(np.maximum(np.diag(res.cov)[idx], 0)).tolist()
        preloaded = [False, False]
        for k in range(2):
            if force_preloaded[k]:
                back[k], preloaded[k] = 0.0, True
            elif both[k]:
                back[k], preloaded[k] = classify_play(offset[k], sig[k])
            else:
                back[k] = 0.0
        pattern_poses = {pn: objs[k] for k, pn in enumerate(pattern_names)}
        resid = res.residuals_px
        rms = res.rms_px
        result_cov, names = res.cov, res.names
    else:
        back, offset, sig, preloaded = np.zeros(2), np.zeros(2), np.zeros(2), [False, False]
        b = Bundle([camera], [state], [pattern_poses[pn] for pn in pattern_names], obs,
                   refine_axes=False, refine_objects=False)
        resid = b.residuals(np.zeros(0)).reshape(-1, 2)
        rms = float(np.sqrt(np.mean(np.sum(resid**2, 1))))
    return AxesResult(model=model, backlash_rad=np.asarray(back, float), pan_fit=pf, tilt_fit=tf,
                      rms_px=float(rms), n_views=len(used), n_points=len(obs.frame),
                      gear_check=gear_check, view_poses=poses, view_index=used,
                      residuals_px=resid, point_view=obs.frame.copy(), uv_px=obs.uv_px.copy(),
                      pattern_poses=pattern_poses, cov=result_cov, param_names=names, camera=cam_out,
                      approach_offset_rad=offset, backlash_sigma_rad=sig, preloaded=tuple(preloaded))
