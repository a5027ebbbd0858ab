"""The whole calibration: steps 1-4 and the joint refinement, on the virtual rig (or a real one).

:func:`calibrate_virtual_rig` starts the virtual rig, talks to its servos through the
project's DYNAMIXEL driver, reads its rendered cameras, and estimates everything from pixels,
encoder ticks and the boards' definitions only. The virtual technician (:class:`SimStage`)
puts each step's calibration object into the scene and drives the crane. Only after every
estimate is made is the simulator's truth rig read, to score the result.

Conventions written into the rig file (see :mod:`calibration.axes` and :mod:`calibration.crane`):
gimbal base frame with z along the pan axis, x along the tilt axis at home (orthogonalised),
origin on the pan axis at the foot of the common perpendicular with the tilt axis; home
(θ = 0) = the encoder readings at the middle of the step-2 sweeps; crane frame z = slewing
axis (up), x = boom direction at slew 0, origin where the slewing axis meets the floor z = 0.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.axes import AxesResult, PatternGeometry, estimate_axes
from calibration.bundle import canonical_base, to_camera_home_base
from calibration.capture import (
    Capturer,
    GimbalIO,
    SimStage,
    capture_axis_views,
    capture_crane_rotation,
    capture_cross_views,
    find_object,
)
from calibration.crane import (
    CraneResult,
    StereoTipObservation,
    estimate_crane_frame,
    triangulate_tip,
)
from calibration.extrinsics import ExtrinsicsResult, estimate_extrinsics
from calibration.refine import BoardView, GimbalData, RefineResult, joint_refine
from hardware.rig import Rig
from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.gimbal import GimbalModel
from vision.transforms import exp_so3, make_T

NOMINAL_F_PX = 12e-3 / 4.4e-6  # 12 mm lens, 4.4 um pixels: the data-sheet start for step 1
PROFILE = {"profile_velocity": 300, "profile_acceleration": 80}


@dataclass
class ProcedureSettings:
    """How much data each step collects (``fast`` = the reduced CI variant)."""

    intrinsics_views: int = 14
    axis_stops: int = 15
    axis_max_deg: float = 27.0
    axis_grid: int = 3
    cross_offsets_deg: tuple = ((0, 0), (-4, -2), (4, 2), (-4, 3), (4, -3))
    crane_slew_stops: int = 17
    crane_lift_stops: int = 13
    frame_rate_hz: float = 8.0
    refine_intrinsics: bool = True

    @classmethod
    def fast(cls) -> ProcedureSettings:
        return cls(intrinsics_views=8, axis_stops=8, axis_max_deg=20.0, axis_grid=2,
                   cross_offsets_deg=((0, 0), (-4, -2), (4, 2)), crane_slew_stops=10, crane_lift_stops=10)


@dataclass
class ProcedureResult:
    rig: Rig
    intrinsics: list
    axes: list[AxesResult]
    extrinsics: list[ExtrinsicsResult]
    refine: RefineResult | None
    crane: CraneResult | None
    timings_s: dict = field(default_factory=dict)
    plans: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    board_views: list = field(default_factory=list)


def _chessboard_poses(n: int, board, rng) -> list[np.ndarray]:
    """T_cam_board poses that tile the image and tilt the board (the technician's moves).

    Poses whose corners would leave the image of the data-sheet camera (12 mm, 4.4 um, centred)
    are skipped, as a technician watching the live view would.
    """
    P = board.object_points()
    centre = P.mean(0)
    nominal = CameraModel.from_fov(1626, 1236, NOMINAL_F_PX)
    out = []
    grid = [(x, y) for y in (-0.06, 0.0, 0.06) for x in (-0.09, 0.0, 0.09)]
    k = 0
    while len(out) < n and k < 50 * n:
        x, y = grid[k % len(grid)]
        d = 1.55 + 0.3 * ((k // len(grid)) % 2)
        R = exp_so3(np.radians([rng.uniform(-28, 28), rng.uniform(-28, 28), rng.uniform(-10, 10)]))
        c = np.array([x * d, y * d, d])
        T = make_T(R, c - R @ centre)
        k += 1
        uv = nominal.project(P @ T[:3, :3].T + T[:3, 3])
        if np.all(nominal.in_image(uv, 40.0)):
            out.append(T)
    return out


def capture_intrinsics(cap: Capturer, stage: SimStage, cam: str, source, board, n_views: int, rng,
                       progress=None):
    """Step 1 on the virtual rig: a chessboard held at varied poses in front of the camera."""
    from calibration.intrinsics import ViewObservation

    views = []
    size = None
    for k, T in enumerate(_chessboard_poses(n_views, board, rng)):
        stage.hold_board_in_front(cam, board, T)
        t = time.monotonic_ns()
        f = cap.grab(source, t)
        size = (f.image.shape[1], f.image.shape[0])
        det = board.detect_points(f.image)
        if progress is not None:
            progress.update(1)
        if det is None or len(det) == 0:
            continue
        views.append(ViewObservation(f"{cam}-view{k:02d}", det.ids, det.corners_px, det.object_points_m))
    stage.rig.scene.remove("calib_board")
    return views, size


def _tracked_first_guess(cap: Capturer, gios, models, cams, tip_geo: PatternGeometry, tracked_id: int, start):
    """Find the tip board with each gimbal, triangulate the tracked marker: the first aim point."""
    obs_uv, tk = [], []
    for g, s in zip(gios, start, strict=True):
        ticks, ids, corners = find_object(cap, g, tip_geo, s, pan_deg=(-70, 70), tilt_deg=(-10, 40))
        k = np.flatnonzero(ids == tracked_id)
        if len(k) == 0:
            # the tracked marker may be at the edge: use the mean of the board's markers seen
            sel = [i for i, m in enumerate(ids) if int(m) in tip_geo.corners_m]
            obs_uv.append(corners[sel].reshape(-1, 2).mean(0))
        else:
            obs_uv.append(corners[k[0]].mean(0))
        tk.append((ticks[g.pan_id], ticks[g.tilt_id]))
    X, _ = triangulate_tip(cams, models, [StereoTipObservation(obs_uv[0], obs_uv[1], tk[0], tk[1])])
    if not np.all(np.isfinite(X)):
        raise EstimationError("step 4: could not triangulate the crane tip from the first views")
    return X[0]


def calibrate_virtual_rig(settings: ProcedureSettings | None = None, *, seed: int = 0, show_progress: bool = True,
                          rig_yaml=None, log=None) -> ProcedureResult:
    """Run steps 1-4 and the joint refinement on the virtual rig (see module docstring)."""
    from tqdm import tqdm

    from calibration.intrinsics import calibrate_views
    from hardware.dynamixel import DynamixelBus
    from hardware.sim.virtual_rig import DEFAULT, VirtualRig
    from vision import boards as vb
    from vision.calib_boards import Chessboard

    s = settings or ProcedureSettings()
    log = log or (lambda msg: print(msg, file=sys.stderr) if show_progress else None)
    rng = np.random.default_rng(seed)
    timings = {}
    t0 = time.monotonic()
    vrig = VirtualRig.from_yaml(rig_yaml or DEFAULT, frame_rate_hz=s.frame_rate_hz)
    vrig.start(cameras=False, motion=False)
    stage = SimStage(vrig)
    stage.show([])
    bus = DynamixelBus(vrig.port, vrig.bus_baudrate)
    bus.open()
    # what the pipeline knows before calibrating: servo ids per gimbal (the contract), gear 3
    gios = [GimbalIO("gimbal0", 1, 2, vrig.cameras["cam0"]), GimbalIO("gimbal1", 3, 4, vrig.cameras["cam1"])]
    cam_names = ["cam0", "cam1"]
    total = 2 * (s.intrinsics_views + 4 * s.axis_stops + s.axis_grid**2 + 24 + len(s.cross_offsets_deg) + 30) \
        + s.crane_slew_stops + s.crane_lift_stops
    bar = tqdm(total=total, desc="calibrate", file=sys.stderr, disable=not show_progress)
    try:
        bus.configure_extended_position([1, 2, 3, 4], **PROFILE)
        vrig.start_cameras()
        cap = Capturer(bus, progress=bar)
        start_ticks = [cap.read_ticks((g.pan_id, g.tilt_id)) for g in gios]
        timings["startup"] = time.monotonic() - t0

        # ---------------- step 1: intrinsics
        t = time.monotonic()
        board = Chessboard(11, 8, 0.05)
        intr, cams, board_views = [], [], []
        for c, (cam, g) in enumerate(zip(cam_names, gios, strict=True)):
            views, image_size = capture_intrinsics(cap, stage, cam, g.source, board, s.intrinsics_views, rng, bar)
            r = calibrate_views(views, image_size, board_spec=board.spec(), where=f"{cam} chessboard views")
            intr.append(r)
            cams.append(r.camera)
            board_views.append([BoardView(o, u, T) for o, u, T in zip(r.object_points_m, r.corners_px,
                                                                        r.T_cam_board, strict=True)])
            log(f"step 1 {cam}: {len(views)} views, rms {r.rms_px:.3f} px, fx {r.camera.fx:.1f}")
            del c
        timings["intrinsics"] = time.monotonic() - t

        # ---------------- step 2: axes
        t = time.monotonic()
        geo = PatternGeometry.from_board("large", vb.large_axis_pattern())
        axes, plans = [], []
        for c, g in enumerate(gios):
            stage.show([f"axis_pattern_{g.name}"])
            cap.move(start_ticks[c])
            views, plan = capture_axis_views(cap, g, geo, n_stops=s.axis_stops, max_deg=s.axis_max_deg, grid=s.axis_grid)
            a = estimate_axes(cams[c], views, [geo], gimbal=g.name, servo_ids=(g.pan_id, g.tilt_id),
                              gear_ratio=g.gear_ratio,
                              limits_rad=((-np.radians(170), np.radians(170)), (-np.radians(60), np.radians(75))))
            a.model.camera = cam_names[c]
            axes.append(a)
            plans.append({"views": views, **plan})
            log(f"step 2 {g.name}: {a.n_views} views, range {plan['range_deg']}, rms {a.rms_px:.3f} px, "
                f"backlash {np.degrees(a.backlash_rad).round(4).tolist()} deg")
        timings["axes"] = time.monotonic() - t

        # ---------------- step 3: extrinsics
        t = time.monotonic()
        cross_board = vb.CalibrationCross()
        cross = PatternGeometry.from_board("cross", cross_board)
        stage.show(["cross"])
        ext, cross_views = [], []
        for c, g in enumerate(gios):
            cv = capture_cross_views(cap, g, axes[c].model, cams[c], cross, offsets_deg=s.cross_offsets_deg,
                                     search_start=start_ticks[c])
            e = estimate_extrinsics(cams[c], axes[c].model, cv, cross, name=g.name, backlash_rad=axes[c].backlash_rad)
            ext.append(e)
            cross_views.append(cv)
            log(f"step 3 {g.name}: {e.n_views} views, rms {e.rms_px:.3f} px")
        timings["extrinsics"] = time.monotonic() - t

        # ---------------- joint refinement (steps 1-3)
        t = time.monotonic()
        data = [GimbalData(c, ext[c].model, axes[c].backlash_rad, plans[c]["views"], [geo], axes[c].pattern_poses,
                           cross_views[c], refine_backlash=bool(np.any(axes[c].backlash_rad != 0)))
                for c in range(2)]
        ref = joint_refine(cams, data, cross, board_views, refine_intrinsics=s.refine_intrinsics)
        cams_ref = ref.cameras
        models = []
        for c in range(2):
            m = ref.gimbals[c]
            m.camera = cam_names[c]
            models.append(m)
        timings["refine"] = time.monotonic() - t
        log(f"joint refinement: rms {ref.solution.rms_px:.3f} px by step {ref.rms_px_by_step}")

        # ---------------- step 4: crane frame
        t = time.monotonic()
        tip_board = vb.crane_tip_board()
        tip_geo = PatternGeometry.from_board("tip", tip_board)
        stage.show(["tip_board"])
        stage.crane_to("boom", np.radians(77.0))
        stage.crane_to("slew", 0.0)
        guess = _tracked_first_guess(cap, gios, models, cams_ref, tip_geo, tip_board.tracked_id, start_ticks)
        slews = np.concatenate([np.radians(np.linspace(0, 60, s.crane_slew_stops // 2 + 1)),
                                np.radians(np.linspace(-60, 0, s.crane_slew_stops - s.crane_slew_stops // 2 - 1,
                                                       endpoint=False))])
        so, sp = capture_crane_rotation(cap, gios, models, cams_ref, stage, slews, which="slew",
                                        tracked_id=tip_board.tracked_id, first_guess_world=guess)
        stage.crane_to("slew", 0.0)
        lifts = np.radians(np.concatenate([np.linspace(77, 120, s.crane_lift_stops // 2 + 1),
                                           np.linspace(77, 50, s.crane_lift_stops - s.crane_lift_stops // 2)[1:]]))
        lo, lp = capture_crane_rotation(cap, gios, models, cams_ref, stage, lifts, which="boom",
                                        tracked_id=tip_board.tracked_id, first_guess_world=guess)
        crane = estimate_crane_frame(sp, lp)
        timings["crane"] = time.monotonic() - t
        log(f"step 4: {len(sp)} slew + {len(lp)} lift points, circle rms "
            f"{crane.slew_circle.rms_m * 1e3:.2f} / {crane.lift_circle.rms_m * 1e3:.2f} mm")
    finally:
        bar.close()
        try:
            bus.close()
        finally:
            vrig.stop()

    gimbals = {}
    for c, g in enumerate(gios):
        gimbals[g.name] = canonical_base(models[c])
    rig = Rig(name="virtual-rig", provenance=f"calibrated {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} "
              "by stereotrack calibrate all (steps 1-4 + joint refinement)",
              cameras={cam_names[c]: cams_ref[c] for c in range(2)}, gimbals=gimbals,
              bus={"port": None, "baudrate": vrig.bus_baudrate, "protocol": 2.0},
              T_world_crane=crane.T_world_crane,
              boards={"tip_board": tip_board.to_dict(), "cross": cross_board.to_dict(),
                      "axis_pattern": vb.large_axis_pattern().to_dict()})
    timings["total"] = time.monotonic() - t0
    res = ProcedureResult(rig, intr, axes, ext, ref, crane, timings, plans, board_views=board_views)
    res.summary = summarize(res)
    res.truth_rig = vrig.truth_rig()  # read only now, after every estimate (scoring)
    res.stereo_obs = {"slew": so, "lift": lo}
    return res


def summarize(res: ProcedureResult) -> dict:
    out = {
        "timings_s": {k: round(v, 2) for k, v in res.timings_s.items()},
        "intrinsics_rms_px": [float(r.rms_px) for r in res.intrinsics],
        "axes_rms_px": [float(a.rms_px) for a in res.axes],
        "axes_views": [int(a.n_views) for a in res.axes],
        "axes_range_deg": [p.get("range_deg") for p in res.plans],
        "backlash_deg": [np.degrees(a.backlash_rad).tolist() for a in res.axes],
        "gear_check": [a.gear_check for a in res.axes],
        "extrinsics_rms_px": [float(e.rms_px) for e in res.extrinsics],
    }
    if res.refine is not None:
        out["refine_rms_px"] = float(res.refine.solution.rms_px)
        out["refine_rms_px_by_step"] = res.refine.rms_px_by_step
    if res.crane is not None:
        out["crane_axes_angle_deg"] = res.crane.axes_angle_deg
        out["crane_slew_circle_rms_mm"] = res.crane.slew_circle.rms_m * 1e3
        out["crane_lift_circle_rms_mm"] = res.crane.lift_circle.rms_m * 1e3
    return out


def score_against_truth(rig: Rig, truth: Rig, *, span_deg=(25.0, 20.0), n=5) -> dict:
    """Recovered-versus-true errors (the ``--json`` fields of ``calibrate all --sim``)."""
    from calibration.scoring import axis_errors, camera_pose_errors, crane_frame_error_mm

    out = {"axis_direction_error_deg": 0.0, "axis_point_error_mm": 0.0, "encoder_zero_error_deg": 0.0,
           "base_position_error_mm": 0.0, "base_rotation_error_deg": 0.0, "per_gimbal": {}}
    for name, est in rig.gimbals.items():
        tr = truth.gimbals[name]
        # encoder readings over the calibrated range around the truth's home
        kp = tr.pan.gear_ratio * 4096 / 360
        kt = tr.tilt.gear_ratio * 4096 / 360
        ticks = np.array([[tr.pan.zero_ticks + a * kp, tr.tilt.zero_ticks + b * kt]
                          for a in np.linspace(-span_deg[0], span_deg[0], n)
                          for b in np.linspace(-span_deg[1], span_deg[1], n)])
        ae = axis_errors(est, tr, ticks)
        pe = camera_pose_errors(est, tr, ticks)
        out["per_gimbal"][name] = {**ae, **{f"camera_{k}": v for k, v in pe.items()}}
        out["axis_direction_error_deg"] = max(out["axis_direction_error_deg"], ae["pan_direction_deg"], ae["tilt_direction_deg"])
        out["axis_point_error_mm"] = max(out["axis_point_error_mm"], ae["pan_point_mm"], ae["tilt_point_mm"])
        out["encoder_zero_error_deg"] = max(out["encoder_zero_error_deg"], pe["pan_zero_deg"], pe["tilt_zero_deg"])
        out["base_position_error_mm"] = max(out["base_position_error_mm"], pe["position_mm"])
        out["base_rotation_error_deg"] = max(out["base_rotation_error_deg"], pe["rotation_deg"])
    if rig.T_world_crane is not None and truth.T_world_crane is not None:
        out["crane_frame_error_mm"] = crane_frame_error_mm(rig.T_world_crane, truth.T_world_crane)
        out["crane_axis_error_deg"] = float(np.degrees(np.arccos(np.clip(
            rig.T_world_crane[:3, 2] @ truth.T_world_crane[:3, 2], -1, 1))))
    fe, ce = [], []
    for name, cam in rig.cameras.items():
        tc: CameraModel = truth.cameras[name]
        fe += [abs(cam.fx / tc.fx - 1) * 100, abs(cam.fy / tc.fy - 1) * 100]
        ce.append(float(np.hypot(cam.K[0, 2] - tc.K[0, 2], cam.K[1, 2] - tc.K[1, 2])))
    out["focal_error_pct"] = max(fe)
    out["principal_point_error_px"] = max(ce)
    return out


def nominal_models_from(res: ProcedureResult) -> list[GimbalModel]:
    return [to_camera_home_base(m) for m in res.rig.gimbals.values()]


def write_outputs(res: ProcedureResult, out: str | Path, report_dir: str | Path | None = None,
                  score: dict | None = None) -> dict:
    path = res.rig.save(out)
    files = {"rig": str(path)}
    if report_dir is not None:
        from calibration.steps_report import write_report

        files.update(write_report(res, report_dir, score=score))
    return files
