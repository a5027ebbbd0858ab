"""The whole calibration: steps 1-4 and the joint refinement, on a real rig or the virtual one.

A :class:`CalibrationSession` talks to the servos through the project's DYNAMIXEL driver, reads
the cameras, and estimates everything from pixels, encoder ticks and the boards' definitions
only. A "stage" puts each step's calibration object in view and drives the crane:
:class:`PromptStage` asks the technician on a real rig; on the virtual rig
``experiments.virtual_calibration`` uses the simulator's (``hardware.sim.operator.SimStage``)
and reads the simulator's truth rig only after every estimate is made, to score the result.

Conventions written into the rig file (see :mod:`calibration.axes` and :mod:`calibration.crane`):
gimbal base frame with z along the pan axis, x along the tilt axis at home (orthogonalised),
origin on the pan axis at the foot of the common perpendicular with the tilt axis; home
(θ = 0) = the encoder readings at the middle of the step-2 sweeps (with the boards around the
gimbal: the sweeps' start pose); crane frame z = slewing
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
    capture_axis_views,
    capture_crane_rotation,
    capture_cross_views,
    find_object,
)
from calibration.crane import (
    CraneResult,
    StereoTipObservation,
    estimate_crane_arm,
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

    #: step 1: with the 12-coefficient lens the principal point is told from the camera's
    #: orientation only by the distortion centre, a weak signal: many views, steep tilts, board
    #: corners out to the image corners (experiments/README.md, "The principal point")
    intrinsics_views: int = 40
    intrinsics_tilt_deg: float = 35.0  # per board axis; beyond ~50 deg in all the corner finder errs (0.1-1 px)
    intrinsics_spread: float = 1.5
    intrinsics_distances_m: tuple = (1.2, 1.55, 1.85)
    axis_stops: int = 15
    axis_max_deg: float = 27.0
    axis_grid: int = 3
    #: extra step-2 boards put up around each gimbal (2 m away, facing it) so the sweeps span wide
    #: angles (the encoder's periodic error over more than a horn turn, the gear's eccentricity,
    #: well-conditioned axis lines); each board's pose is an unknown of the bundle. For the pan
    #: sweep at these azimuths [deg] (level with the camera), then moved for the tilt sweep to
    #: these elevations [deg] (straight ahead). Both empty: the one board straight ahead and
    #: sweeps as far as it stays in view (probed, up to axis_max_deg).
    axis_pan_boards: tuple = (-70.0, -40.0, 40.0, 70.0)
    axis_tilt_boards: tuple = (-44.0, -26.0, 26.0, 40.0, 54.0, 68.0)
    axis_pan_deg: tuple = (-80.0, 80.0)  # +-240 deg of horn (3:1)
    #: up past the balance angle of a gravity-loaded tilt (+40..+55 deg on the virtual rig), where
    #: its gear changes flank: the step there is its dead band (calibration.balance)
    axis_tilt_deg: tuple = (-48.0, 70.0)
    axis_pan_stops: int = 33
    axis_tilt_stops: int = 31
    cross_offsets_deg: tuple = ((0, 0), (-4, -2), (4, 2), (-4, 3), (4, -3))
    crane_slew_stops: int = 17
    crane_lift_stops: int = 13
    frame_rate_hz: float = 8.0
    refine_intrinsics: bool = True
    lens_model: str = "auto"  # "auto": chosen by residual structure (calibration.lens_model), or a MODELS key

    @classmethod
    def fast(cls) -> ProcedureSettings:
        return cls(intrinsics_views=8, intrinsics_tilt_deg=28.0, intrinsics_spread=1.0,
                   intrinsics_distances_m=(1.55, 1.85), axis_stops=8, axis_max_deg=20.0, axis_grid=2, axis_pan_boards=(),
                   axis_tilt_boards=(),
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


def _chessboard_poses(n: int, board, rng, max_tilt_deg: float = 28.0, spread: float = 1.0,
                      distances_m: tuple = (1.55, 1.85)) -> list[np.ndarray]:
    """T_cam_board poses that tile the image and tilt the board (the technician's moves).

    Board centres on a 3 x 3 grid of directions (+-0.09 / +-0.06 rad times ``spread``) at each of
    ``distances_m`` in turn, tilted up to ``max_tilt_deg`` about both board axes. Poses whose
    corners would leave the image of the data-sheet camera (12 mm, 4.4 um, centred) are skipped,
    as a technician watching the live view would.
    """
    P = board.object_points()
    centre = P.mean(0)
    nominal = CameraModel.from_fov(1626, 1236, NOMINAL_F_PX)
    out = []
    grid = [(x * spread, y * spread) for y in (-0.06, 0.0, 0.06) for x in (-0.09, 0.0, 0.09)]
    k = 0
    while len(out) < n and k < 50 * n:
        x, y = grid[k % len(grid)]
        d = distances_m[(k // len(grid)) % len(distances_m)]
        R = exp_so3(np.radians([rng.uniform(-max_tilt_deg, max_tilt_deg), rng.uniform(-max_tilt_deg, max_tilt_deg),
                                   rng.uniform(-10, 10)]))
        c = np.array([x * d, y * d, d])
        T = make_T(R, c - R @ centre)
        k += 1
        uv = nominal.project(P @ T[:3, :3].T + T[:3, 3])
        if np.all(nominal.in_image(uv, 40.0)):
            out.append(T)
    return out


def capture_intrinsics(cap: Capturer, stage, cam: str, source, board, n_views: int, rng,
                       progress=None, **plan):
    """Step 1 on the virtual rig: a chessboard held at varied poses in front of the camera
    (``plan``: the keywords of :func:`_chessboard_poses`)."""
    from calibration.intrinsics import ViewObservation

    views = []
    size = None
    for k, T in enumerate(_chessboard_poses(n_views, board, rng, **plan)):
        stage.hold_board_in_front(cam, board, T)
        t = cap.now_ns()
        f = cap.grab(source, t)
        size = (f.image.shape[1], f.image.shape[0])
        det = board.detect_points(f.image)
        if progress is not None:
            progress.update(1)
        if det is None or len(det) == 0:
            continue
        views.append(ViewObservation(f"{cam}-view{k:02d}", det.ids, det.corners_px, det.object_points_m))
    stage.remove_board("calib_board")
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


class PromptStage:
    """The technician on a real rig: prints what to do and waits for Enter (stdin)."""

    def __init__(self, stream=sys.stderr, answers=None):
        self.stream = stream
        self.answers = answers  # where Enter comes from (None: stdin)

    def _ask(self, msg: str) -> None:
        print(f"calibration: {msg} -- press Enter when done", file=self.stream, flush=True)
        (self.answers or sys.stdin).readline()

    def show(self, names: list[str]) -> None:
        if names:
            self._ask(f"make only these objects visible to the cameras: {', '.join(names)}")

    def place_board_around(self, gimbal: str, name: str, board, azimuth_deg: float, elevation_deg: float,
                           distance_m: float = 2.0) -> None:
        self._ask(f"put up the board {name} ({board.spec()}) about {distance_m:.1f} m from {gimbal}, facing it, "
                  f"{azimuth_deg:+.0f} deg to the left and {elevation_deg:+.0f} deg up from its home view; "
                  "fix it (it must not move during the sweeps)")

    def hold_board_in_front(self, cam: str, board, T_cam_board, name: str = "calib_board") -> None:
        d = T_cam_board[2, 3]
        self._ask(f"hold the {board.spec()} board about {d:.1f} m in front of {cam}, tilted, at a new image region")

    def remove_board(self, name: str = "calib_board") -> None:
        self._ask("take the hand-held board out of view")

    def crane_to(self, which: str, value_rad: float) -> None:
        self._ask(f"move the crane {which} joint to {np.degrees(value_rad):.1f} deg and keep it still")


def _nominal_gimbal(ids: tuple[int, int], gear: tuple[float, float], initial: Rig | None, name: str) -> GimbalModel:
    """The data-sheet gimbal (sign +1, the rig file's limits if any, else the gimbal's travel) for homing."""
    from vision.gimbal import AxisModel

    lim = ((-np.radians(170), np.radians(170)), (-np.radians(60), np.radians(75)))
    sign = (1, 1)
    if initial is not None and name in initial.gimbals:
        gi = initial.gimbals[name]
        lim, sign = (gi.pan.limits_rad, gi.tilt.limits_rad), (gi.pan.sign, gi.tilt.sign)
    axes = [AxisModel(ids[k], np.eye(3)[2 - k], np.zeros(3), 0.0, sign[k], gear[k], lim[k]) for k in range(2)]
    return GimbalModel(name, axes[0], axes[1])


class CalibrationSession:
    """One calibration session on a rig: the bus, the cameras, the stage, and each step's results.

    ``CalibrationSession.real(port, sources)`` uses a real bus and camera sources with a
    :class:`PromptStage`; on the virtual rig ``experiments.virtual_calibration.virtual_session``
    builds one with the simulator's bus, cameras and stage. ``stage`` has ``show(names)``,
    ``hold_board_in_front(cam, board, T_cam_board)``, ``remove_board()`` and
    ``crane_to(joint, angle_rad)``.
    """

    def __init__(self, bus, sources: dict[str, object], stage, *, settings: ProcedureSettings | None = None,
                 initial: Rig | None = None, show_progress: bool = True, seed: int = 0, log=None,
                 baudrate: int = 1_000_000, closer=None, rig_name: str = "rig", homing: bool = True,
                 timebase=time, poll_cost_s: float = 0.0):
        from tqdm import tqdm

        self.s = settings or ProcedureSettings()
        self.bus = bus
        self.stage = stage
        self.initial = initial
        self.rng = np.random.default_rng(seed)
        self.log = log or ((lambda msg: print(msg, file=sys.stderr)) if show_progress else (lambda msg: None))
        self.baudrate = baudrate
        self._closer = closer
        self.rig_name = rig_name
        self.t0 = time.monotonic()
        ids = {"gimbal0": (1, 2), "gimbal1": (3, 4)}
        cams = {"gimbal0": "cam0", "gimbal1": "cam1"}
        gear = {"gimbal0": (3.0, 3.0), "gimbal1": (3.0, 3.0)}
        if initial is not None:
            for name, g in initial.gimbals.items():
                ids[name] = (g.pan.servo_id, g.tilt.servo_id)
                cams[name] = g.camera
                gear[name] = (g.pan.gear_ratio, g.tilt.gear_ratio)
        self.gimbal_names = sorted(ids)
        self.cam_names = [cams[n] for n in self.gimbal_names]
        self.gios = [GimbalIO(n, *ids[n], sources[cams[n]], gear[n]) for n in self.gimbal_names]
        self.all_sources = [g.source for g in self.gios]
        self.bar = tqdm(total=0, desc="calibrate", file=sys.stderr, disable=not show_progress)
        self.timebase = timebase  # the time module, or the virtual rig's SimClock (lock-step)
        self.cap = Capturer(bus, progress=self.bar, timebase=timebase, poll_cost_s=poll_cost_s)
        self.timings: dict[str, float] = {}
        self.intr: list = []
        self.board_views: list = []
        self.cams: list[CameraModel] = []
        if initial is not None:
            self.cams = [initial.cameras[c] for c in self.cam_names]
        self.axes: list[AxesResult] = []
        self.plans: list = []
        self.ext: list[ExtrinsicsResult] = []
        self.cross_views: list = []
        self.ref: RefineResult | None = None
        self.models: list[GimbalModel] = []  # camera-home base
        if initial is not None:
            self.models = [to_camera_home_base(initial.gimbals[n]) for n in self.gimbal_names]
        self._initial_backlash = {}
        if initial is not None:
            for n, g in initial.gimbals.items():
                self._initial_backlash[n] = np.array([g.pan.backlash_rad, g.tilt.backlash_rad])
        self.crane: CraneResult | None = None
        self.T_world_crane = None if initial is None else initial.T_world_crane
        self.crane_arm = None if initial is None else initial.crane_arm
        self.stereo_obs: dict = {}
        self.homing: dict = {}
        self.camera_time_offsets: dict = {} if initial is None else dict(initial.camera_time_offsets)
        self.time_offset_results: dict = {}
        self.flank_checks: dict = {}  # per gimbal: the preloaded tilt's dead band from its flank change
        self.lens_choice: dict = {}
        self._set_stamp_offsets()
        if initial is not None:  # the rig file's play: a free axis has backlash and no gravity flank
            for g in initial.gimbals.values():
                for a in (g.pan, g.tilt):
                    self.cap.free[a.servo_id] = a.backlash_rad > 0 and a.gravity_flank == 0
        if homing:
            self._home(ids, gear)
        self.start_ticks = [self.cap.read_ticks((g.pan_id, g.tilt_id)) for g in self.gios]
        from vision import boards as vb

        self.axis_board = vb.large_axis_pattern()
        self.geo = PatternGeometry.from_board("large", self.axis_board)
        # the extra step-2 boards: 12 markers each, ids after the large pattern's (DICT_4X4_250: 8
        # fit); the pan sweep's (landscape) and the tilt sweep's (portrait) are never up together
        for what, v in (("pan", self.s.axis_pan_boards), ("tilt", self.s.axis_tilt_boards)):
            if len(v) > 8:
                raise EstimationError(f"at most 8 extra step-2 boards per sweep fit the marker ids; {len(v)} {what} boards asked for")
        self.extra_boards = {
            "pan": [(f"pan_board{k + 1}", vb.large_axis_pattern(148 + 12 * k, 4, 3), az, 0.0)
                    for k, az in enumerate(self.s.axis_pan_boards)],
            "tilt": [(f"tilt_board{k + 1}", vb.large_axis_pattern(148 + 12 * k, 3, 4), 0.0, el)
                     for k, el in enumerate(self.s.axis_tilt_boards)]}
        self.sweep_geos = {k: [self.geo] + [PatternGeometry.from_board(n, b) for n, b, _, _ in v]
                           for k, v in self.extra_boards.items()}
        self.geos = [self.geo] + self.sweep_geos["pan"][1:] + self.sweep_geos["tilt"][1:]
        self.wide_step2 = bool(self.s.axis_pan_boards or self.s.axis_tilt_boards)
        self.cross_board = vb.CalibrationCross()
        self.cross = PatternGeometry.from_board("cross", self.cross_board)
        self.tip_board = vb.crane_tip_board()
        self.timings["startup"] = time.monotonic() - self.t0

    def _home(self, ids: dict, gear: dict) -> None:
        """Resolve the power-up ambiguity before any tick is used (servos configured, torque on).

        With a rig file that has zeros: which third of the 3:1 gear each axis powered up in
        (``resolve_power_up``). A first session: the zero each axis's low stop implies, from the
        data-sheet geometry (sign +1, the gimbal's limits); step 2 then measures home precisely.
        """
        from types import SimpleNamespace

        from hardware import homing

        t = time.monotonic()
        self.cap.activate([], self.all_sources)  # no rendering while the bus polls the stall
        if self.initial is not None and all(a.zero_ticks for g in self.initial.gimbals.values() for a in (g.pan, g.tilt)):
            res = homing.resolve_power_up(self.bus, self.initial, timebase=self.timebase)
            self.homing = {sid: {"turns": r.turns, "method": r.method} for sid, r in res.items()}
        else:
            nominal = SimpleNamespace(gimbals={n: _nominal_gimbal(ids[n], gear[n], self.initial, n) for n in ids})
            self.homing = {sid: {"zero_from_stop": z}
                           for sid, z in homing.zero_from_stops(self.bus, nominal, timebase=self.timebase).items()}
        self.log(f"homing: {self.homing}")
        self.timings["homing"] = time.monotonic() - t

    # ------------------------------------------------------------------ construction
    @classmethod
    def real(cls, port: str, sources: dict[str, object], *, baudrate: int = 1_000_000, initial: Rig | None = None,
             stage: PromptStage | None = None, **kw):
        from hardware.dynamixel import DynamixelBus

        bus = DynamixelBus(port, baudrate)
        bus.open()
        ids = [1, 2, 3, 4] if initial is None else [a.servo_id for g in initial.gimbals.values() for a in (g.pan, g.tilt)]
        bus.configure_extended_position(ids, **PROFILE)
        for src in sources.values():
            src.start()

        def closer():
            try:
                bus.close()
            finally:
                for src in sources.values():
                    src.stop()

        return cls(bus, sources, stage or PromptStage(), initial=initial, closer=closer, baudrate=baudrate, **kw)

    def close(self) -> None:
        self.bar.close()
        if self._closer is not None:
            self._closer()
            self._closer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _timed(self, name, fn):
        t = time.monotonic()
        out = fn()
        self.timings[name] = self.timings.get(name, 0.0) + time.monotonic() - t
        return out

    # ------------------------------------------------------------------ steps
    def step1(self) -> None:
        from calibration.intrinsics import calibrate_views
        from vision.calib_boards import Chessboard

        def run():
            board = Chessboard(11, 8, 0.05)
            self.bar.total += 2 * self.s.intrinsics_views
            self.intr, self.cams, self.board_views = [], [], []
            for cam, g in zip(self.cam_names, self.gios, strict=True):
                self.cap.activate([g.source], self.all_sources)
                views, size = capture_intrinsics(self.cap, self.stage, cam, g.source, board, self.s.intrinsics_views,
                                                 self.rng, self.bar, max_tilt_deg=self.s.intrinsics_tilt_deg,
                                                 spread=self.s.intrinsics_spread,
                                                 distances_m=self.s.intrinsics_distances_m)
                if self.s.lens_model == "auto":
                    from calibration.lens_model import choose_lens_model

                    ch = choose_lens_model(views, size, board_spec=board.spec(), where=f"{cam} chessboard views")
                    r = ch.result
                    self.lens_choice[cam] = {"model": ch.model, "reason": ch.reason, "candidates": ch.candidates}
                    self.log(f"step 1 {cam}: lens model {ch.reason}")
                else:
                    r = calibrate_views(views, size, model=self.s.lens_model, board_spec=board.spec(),
                                        where=f"{cam} chessboard views")
                self.intr.append(r)
                self.cams.append(r.camera)
                self.board_views.append([BoardView(o, u, T) for o, u, T in
                                         zip(r.object_points_m, r.corners_px, r.T_cam_board, strict=True)])
                self.log(f"step 1 {cam}: {len(views)} views, rms {r.rms_px:.3f} px, fx {r.camera.fx:.1f}")
        self._timed("intrinsics", run)

    def _need_cameras(self):
        if not self.cams:
            self.cams = [CameraModel.from_fov(1626, 1236, NOMINAL_F_PX) for _ in self.cam_names]
            self.log("no intrinsics given: starting from the data-sheet camera (12 mm, 4.4 um)")

    def step2(self, use_initial: bool = False) -> None:
        self._need_cameras()

        def run():
            self.axes, self.plans = [], []
            if self.wide_step2:
                self.bar.total += 2 * (2 * self.s.axis_pan_stops + 2 * self.s.axis_tilt_stops + self.s.axis_grid**2)
            else:
                self.bar.total += 2 * (4 * self.s.axis_stops + self.s.axis_grid**2 + 22)
            for c, g in enumerate(self.gios):
                views, plan = self.capture_step2(c)
                init = None
                lim = ((-np.radians(170), np.radians(170)), (-np.radians(60), np.radians(75)))
                if self.initial is not None:
                    gi = self.initial.gimbals[g.name]
                    lim = (gi.pan.limits_rad, gi.tilt.limits_rad)
                    if use_initial:
                        init = gi
                # home: the start pose when the sweeps are not symmetric about it (the wide plan)
                zero = tuple(float(t) for t in plan["start_ticks"]) if self.wide_step2 and init is None else None
                a = estimate_axes(self.cams[c], views, self.geos, gimbal=g.name, servo_ids=(g.pan_id, g.tilt_id),
                                  gear_ratio=g.gear_ratio, limits_rad=lim, initial=init, zero_ticks=zero,
                                  stamp_offset_ns=self._stamp_offset_ns(c))
                a.model.camera = self.cam_names[c]
                self.axes.append(a)
                self.plans.append({**plan, "views": a.views})
                # from now on every capture of this gimbal reads its angles as step 2 found its play
                self.cap.free.update({g.pan_id: not a.preloaded[0], g.tilt_id: not a.preloaded[1]})
                self.log(f"step 2 {g.name}: {a.n_views} views, range {plan['range_deg']}, rms {a.rms_px:.3f} px, "
                         f"backlash {np.degrees(a.backlash_rad).round(4).tolist()} deg (approach offset "
                         f"{np.degrees(a.approach_offset_rad).round(4).tolist()} +- "
                         f"{np.degrees(a.backlash_sigma_rad).round(4).tolist()}, preloaded {a.preloaded}), gear check {a.gear_check}, "
                         f"reading scatter [deg] {a.reading_choice}")
            self.models = [a.model for a in self.axes]
        self._timed("axes", run)

    def capture_step2(self, c: int) -> tuple[list, dict]:
        """Step 2's views of gimbal ``c``: the boards put up around it (``axis_boards``), else the
        one board straight ahead with probed ranges."""
        g = self.gios[c]
        self.cap.activate([g.source], self.all_sources)
        self.stage.show([f"axis_pattern_{g.name}"])
        self.cap.move(self.start_ticks[c])
        if not self.wide_step2:
            return capture_axis_views(self.cap, g, self.geo, n_stops=self.s.axis_stops,
                                      max_deg=self.s.axis_max_deg, grid=self.s.axis_grid)
        from calibration.capture import capture_wide_axis_views

        def show(sweep: str) -> None:  # the technician puts up (moves) the boards of this sweep
            names = [f"axis_pattern_{g.name}"]
            for n, b, az, el in self.extra_boards.get(sweep, []):
                names.append(f"{n}_{g.name}")
                if hasattr(self.stage, "place_board_around"):
                    self.stage.place_board_around(g.name, names[-1], b, az, el)
            self.stage.show(names)

        grid_deg = (0.6 * self.s.axis_max_deg, 0.4 * self.s.axis_max_deg)
        return capture_wide_axis_views(self.cap, g, self.sweep_geos, show, pan_deg=self.s.axis_pan_deg,
                                       tilt_deg=self.s.axis_tilt_deg, n_pan=self.s.axis_pan_stops,
                                       n_tilt=self.s.axis_tilt_stops, grid_deg=grid_deg, grid=self.s.axis_grid)

    def _stamp_offset_ns(self, c: int) -> int:
        """Camera c's stamp delay on its true mid-exposure [ns] (0 until the time-offset step ran)."""
        o = self.camera_time_offsets.get(self.cam_names[c])
        return 0 if o is None else int(round(o["offset_s"] * 1e9))

    def _set_stamp_offsets(self) -> None:
        self.cap.stamp_offset_ns = {getattr(g.source, "name", self.cam_names[c]): self._stamp_offset_ns(c)
                                    for c, g in enumerate(self.gios)}

    def time_offsets(self) -> None:
        """Each camera's stamp offset from a steady pan sweep across the step-2 pattern.

        Needs the gimbal models (step 2 of this session or the rig file) and the intrinsics. The
        pattern's pose relative to the gimbal comes from a still frame at the sweep's start.
        """
        from calibration.axes import solve_pnp
        from calibration.capture import capture_time_offset_sweep
        from calibration.time_offset import estimate_time_offset

        self._need_cameras()
        if not self.models:
            raise EstimationError("the time-offset step needs the gimbal models of step 2 (run 'calibrate axes' or give --rig)")

        def run():
            self.camera_time_offsets = {}
            for c, g in enumerate(self.gios):
                self.cap.activate([g.source], self.all_sources)
                self.stage.show([f"axis_pattern_{g.name}"])
                ticks, ids, corners, _ = self.cap.view(g, self.start_ticks[c])
                P, uv = self.geo.match(ids, corners)
                if len(P) < 8:
                    raise EstimationError(f"time offset {g.name}: the axis pattern is not in view at the start pose")
                T_cam_pat, _ = solve_pnp(self.cams[c], P, uv)
                m = self.models[c]
                T_gp = m.T_gimbal_cam(*m.angles_from_ticks(ticks[g.pan_id], ticks[g.tilt_id])) @ T_cam_pat
                if c < len(self.axes) and m is self.axes[c].model:  # step 2's pattern pose: all its views
                    T_gp = self.axes[c].pattern_poses.get(self.geo.name, T_gp)
                views, tt, tk = capture_time_offset_sweep(self.cap, g, self.geo, self.start_ticks[c],
                                                          restore_profile=PROFILE)
                b = self.backlash[c]
                # out: pan towards +ticks, on that flank (bundle convention), back: the other; tilt still
                try:
                    r = estimate_time_offset(views, self.cams[c], m, T_gp, tt, tk, play_rad=(-b[0] / 2, 0.0),
                                             where=f"time offset {self.cam_names[c]}")
                except EstimationError as exc:  # this camera keeps no offset; the others may have one
                    self.log(str(exc))
                    continue
                self.camera_time_offsets[self.cam_names[c]] = {"offset_s": r.offset_s, "sigma_s": r.sigma_s}
                self.time_offset_results[self.cam_names[c]] = r
                self.log(f"time offset {self.cam_names[c]}: {r.offset_s * 1e3:.3f} +- {r.sigma_s * 1e3:.3f} ms from "
                         f"{r.n_views} frames at {r.speed_deg_s:.1f} deg/s (rms {r.rms_px_at_zero:.2f} px at 0 -> "
                         f"{r.rms_px:.2f} px)")
            self._set_stamp_offsets()
        self._timed("time_offset", run)

    def step3(self) -> None:
        self._need_cameras()
        if not self.models:
            raise EstimationError("step 3 needs the gimbal models of step 2 (run 'calibrate axes' or give --rig)")

        def run():
            self.stage.show(["cross"])
            self.ext, self.cross_views = [], []
            self.bar.total += 2 * (len(self.s.cross_offsets_deg) + 12)
            for c, g in enumerate(self.gios):
                self.cap.activate([g.source], self.all_sources)
                back = self.backlash[c]  # step 2 of this run, else the rig file's
                cv = capture_cross_views(self.cap, g, self.models[c], self.cams[c], self.cross,
                                         offsets_deg=self.s.cross_offsets_deg, search_start=self.start_ticks[c])
                e = estimate_extrinsics(self.cams[c], self.models[c], cv, self.cross, name=g.name, backlash_rad=back)
                self.ext.append(e)
                self.cross_views.append(e.views)
                self.log(f"step 3 {g.name}: {e.n_views} views, rms {e.rms_px:.3f} px (per view {np.round(e.per_view_rms_px, 3).tolist()}), single-view spread "
                         f"{e.per_view_position_spread_mm:.2f} mm")
            self.models = [e.model for e in self.ext]
        self._timed("extrinsics", run)

    def refine(self) -> None:
        if not (self.axes and self.ext):
            raise EstimationError("the joint refinement needs the data of steps 2 and 3 from this session")

        def run():
            import dataclasses

            from calibration.tick_history import with_effective_ticks

            for c in range(len(self.gios)):  # the step-2 readings at the exposures as now known
                free = tuple(not p for p in self.axes[c].preloaded)
                self.plans[c]["views"] = [with_effective_ticks(v, free, self._stamp_offset_ns(c))
                                          for v in self.plans[c]["views"]]
            data = []
            for c, a in enumerate(self.axes):
                back, cross = np.array(a.backlash_rad, float), self.cross_views[c]
                if a.flank_change is not None:  # the tilt's dead band: its flank per view as in step 2
                    back[1] = a.approach_offset_rad[1]
                    cross = [dataclasses.replace(v, approach=(v.approach[0], 0)) for v in cross]
                data.append(GimbalData(c, self.ext[c].model, back, self.plans[c]["views"], self.geos,
                                       a.pattern_poses, cross, refine_backlash=bool(np.any(back != 0))))
            self.ref = joint_refine(self.cams, data, self.cross, self.board_views or None,
                                    refine_intrinsics=self.s.refine_intrinsics)
            self.cams = list(self.ref.cameras)
            self.models = []
            for c, m in enumerate(self.ref.gimbals):
                m.camera = self.cam_names[c]
                self.models.append(m)
            self.log(f"joint refinement: rms {self.ref.solution.rms_px:.3f} px by step {self.ref.rms_px_by_step}, "
                     f"{self.ref.solution.n_iterations} evaluations")
        self._timed("refine", run)

    def step4(self) -> None:
        self._need_cameras()
        if not self.models or np.allclose(self.models[0].T_world_gimbal, np.eye(4)):
            raise EstimationError("step 4 needs gimbal models with base poses (steps 2 and 3, or --rig)")

        def run():
            s = self.s
            tb = self.tip_board
            tip_geo = PatternGeometry.from_board("tip", tb)
            self.cap.activate(self.all_sources, self.all_sources)
            self.stage.show(["tip_board"])
            self.stage.crane_to("boom", np.radians(77.0))
            self.stage.crane_to("slew", 0.0)
            self.bar.total += s.crane_slew_stops + s.crane_lift_stops + 20
            guess = _tracked_first_guess(self.cap, self.gios, self.models, self.cams, tip_geo, tb.tracked_id,
                                         self.start_ticks)
            # each rotation in two segments outwards from the start pose, so every stop is near the last
            sp_all, lp_all, so, lo = [], [], [], []
            h = s.crane_slew_stops // 2 + 1
            for seg in (np.linspace(0, 60, h), np.linspace(0, -60, s.crane_slew_stops - h + 2)[1:]):
                self.stage.crane_to("slew", 0.0)
                o, pts = capture_crane_rotation(self.cap, self.gios, self.models, self.cams, self.stage,
                                                np.radians(seg), which="slew", tracked_id=tb.tracked_id,
                                                first_guess_world=guess, backlash_rad=self.backlash,
                                                tilt_flank=self.tilt_flanks)
                so += o
                sp_all.append(pts)
            self.stage.crane_to("slew", 0.0)
            h = s.crane_lift_stops // 2 + 1
            for seg in (np.linspace(77, 120, h), np.linspace(77, 50, s.crane_lift_stops - h + 2)[1:]):
                self.stage.crane_to("boom", np.radians(77.0))
                o, pts = capture_crane_rotation(self.cap, self.gios, self.models, self.cams, self.stage,
                                                np.radians(seg), which="boom", tracked_id=tb.tracked_id,
                                                first_guess_world=guess, backlash_rad=self.backlash,
                                                tilt_flank=self.tilt_flanks)
                lo += o
                lp_all.append(pts)
            sp, lp = np.vstack(sp_all), np.vstack(lp_all)
            self.crane = estimate_crane_frame(sp, lp)
            self.T_world_crane = self.crane.T_world_crane
            self.crane_arm = estimate_crane_arm(self.crane, lo)
            self.stereo_obs = {"slew": so, "lift": lo}
            self.log(f"step 4: {len(sp)} slew + {len(lp)} lift points, circle rms "
                     f"{self.crane.slew_circle.rms_m * 1e3:.2f} / {self.crane.lift_circle.rms_m * 1e3:.2f} mm, "
                     f"axes angle {self.crane.axes_angle_deg:.3f} deg")
        self._timed("crane", run)

    @property
    def tilt_flanks(self) -> list:
        """Per gimbal the preloaded tilt's flank change of step 2 (None: not seen), with the
        refined dead band when the joint refinement ran."""
        import dataclasses

        out = []
        for c in range(len(self.gios)):
            fc = self.axes[c].flank_change if c < len(self.axes) else None
            if fc is not None and self.ref is not None:
                fc = dataclasses.replace(fc, step_rad=float(self.ref.backlash_rad[c][1]))
            out.append(fc)
        return out

    @property
    def backlash(self) -> list[np.ndarray]:
        """Backlash per gimbal (pan, tilt) [rad]: refined, else step 2, else the rig file's (none: 0).

        A preloaded axis (step 2 saw no approach-dependent offset) keeps 0: its play shows only
        under acceleration; a refined value is clipped at 0 (the bundle's offset is signed)."""
        if self.ref is not None:
            out = []
            for c, b in enumerate(self.ref.backlash_rad):
                b = np.maximum(np.asarray(b, float), 0.0)
                if c < len(self.axes):
                    b = np.where(self.axes[c].preloaded, 0.0, b)
                out.append(b)
            return out
        if self.axes:
            return [a.backlash_rad for a in self.axes]
        return [self._initial_backlash.get(n, np.zeros(2)) for n in self.gimbal_names]

    def _play_fields(self, gimbals: dict) -> None:
        """Backlash, its sigma and the gravity flank into the rig file's axes (after steps 2/refine)."""
        from calibration.axes import gravity_flank

        sig_ref = self.ref.param_sigma if self.ref is not None else {}
        for c, name in enumerate(self.gimbal_names):
            if name not in gimbals or c >= len(self.axes):
                continue
            g, a = gimbals[name], self.axes[c]
            for k, ax in enumerate((g.pan, g.tilt)):
                ax.backlash_rad = float(self.backlash[c][k])
                ax.backlash_sigma_rad = float(sig_ref.get(f"g{c}.{('pan', 'tilt')[k]}.backlash", a.backlash_sigma_rad[k]))
            if a.flank_change is not None:  # the preloaded tilt's dead band (gravity_balance uses it)
                step = self.ref.backlash_rad[c][1] if self.ref is not None else a.approach_offset_rad[1]
                g.tilt.backlash_rad = abs(float(step))
            if a.preloaded[1] and not np.allclose(g.T_world_gimbal, np.eye(4)):
                # up = the crane's slewing axis when step 4 ran, else the world (cross) z
                up = self.T_world_crane[:3, 2] if self.T_world_crane is not None else np.array([0.0, 0.0, 1.0])
                g.tilt.gravity_flank = gravity_flank(g, -(g.T_world_gimbal[:3, :3].T @ up))
                if a.flank_change is not None:  # the step's sign against the one the geometry predicts
                    o = float(a.approach_offset_rad[1])
                    ok = int(np.sign(o)) == -a.model.tilt.sign * g.tilt.gravity_flank
                    self.flank_checks[name] = {"dead_band_deg": float(np.degrees(g.tilt.backlash_rad)),
                                               "sigma_deg": float(np.degrees(g.tilt.backlash_sigma_rad)),
                                               "change_at_tilt_deg": float(np.degrees(
                                                   a.model.tilt.ticks_to_rad(a.flank_change.ticks))),
                                               "sign_agrees_with_geometry": bool(ok)}
                    if not ok:
                        self.log(f"{name}: the tilt's flank change has the sign the geometry does not predict")

    # ------------------------------------------------------------------ outputs
    def result(self, what: str = "steps") -> ProcedureResult:
        gimbals = {}
        for c, name in enumerate(self.gimbal_names):
            if c < len(self.models):
                gimbals[name] = canonical_base(self.models[c])
        if not gimbals:
            raise EstimationError("nothing calibrated yet")
        self._play_fields(gimbals)
        rig = Rig(name=self.rig_name,
                  provenance=f"calibrated {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} by stereotrack "
                  f"calibrate {what}; gimbal base: z = pan axis, x = tilt axis at home, origin on the pan axis; "
                  + ("home = the step-2 start pose" if self.wide_step2 else "home = middle of the step-2 sweeps"),
                  cameras={self.cam_names[c]: self.cams[c] for c in range(len(self.cam_names))}, gimbals=gimbals,
                  bus={"port": None, "baudrate": self.baudrate, "protocol": 2.0},
                  T_world_crane=self.T_world_crane, crane_arm=self.crane_arm,
                  camera_time_offsets=dict(self.camera_time_offsets),
                  boards={"tip_board": self.tip_board.to_dict(), "cross": self.cross_board.to_dict(),
                          "axis_pattern": self.axis_board.to_dict()})
        self.timings["total"] = time.monotonic() - self.t0
        res = ProcedureResult(rig, self.intr, self.axes, self.ext, self.ref, self.crane, dict(self.timings), self.plans,
                              board_views=self.board_views)
        res.summary = summarize(res)
        if self.flank_checks:
            res.summary["tilt_flank_change"] = dict(self.flank_checks)
        if self.lens_choice:
            res.summary["lens_model"] = {k: v["model"] for k, v in self.lens_choice.items()}
            res.summary["lens_model_reason"] = {k: v["reason"] for k, v in self.lens_choice.items()}
        res.stereo_obs = self.stereo_obs
        return res


def summarize(res: ProcedureResult) -> dict:
    out = {
        "timings_s": {k: round(v, 2) for k, v in res.timings_s.items()},
        "intrinsics_rms_px": [float(r.rms_px) for r in res.intrinsics],
        "axes_rms_px": [float(a.rms_px) for a in res.axes],
        "axes_views": [int(a.n_views) for a in res.axes],
        "axes_range_deg": [p.get("range_deg") for p in res.plans],
        "backlash_deg": [np.degrees(a.backlash_rad).tolist() for a in res.axes],
        "backlash_approach_offset_deg": [np.degrees(a.approach_offset_rad).tolist() for a in res.axes],
        "backlash_sigma_deg": [np.degrees(a.backlash_sigma_rad).tolist() for a in res.axes],
        "axis_preloaded": [list(a.preloaded) for a in res.axes],
        # why: each axis's sweep scatter [deg] against the extreme reading (free) and the reading at the exposure
        "axis_reading_scatter_deg": [a.reading_choice for a in res.axes],
        "gear_check": [a.gear_check for a in res.axes],
        "extrinsics_rms_px": [float(e.rms_px) for e in res.extrinsics],
    }
    if res.rig.camera_time_offsets:
        out["camera_time_offset_ms"] = {k: round(v["offset_s"] * 1e3, 4) for k, v in res.rig.camera_time_offsets.items()}
        out["camera_time_offset_sigma_ms"] = {k: round(v["sigma_s"] * 1e3, 4)
                                              for k, v in res.rig.camera_time_offsets.items()}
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
    from calibration.scoring import (
        axis_errors,
        camera_pose_errors,
        crane_frame_error_mm,
        ray_errors,
    )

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
        re = ray_errors(est, rig.cameras[est.camera], tr, truth.cameras[tr.camera], ticks)
        out["per_gimbal"][name] = {**ae, **{f"camera_{k}": v for k, v in pe.items()}, **re}
        out["axis_direction_error_deg"] = max(out["axis_direction_error_deg"], ae["pan_direction_deg"], ae["tilt_direction_deg"])
        out["axis_point_error_mm"] = max(out["axis_point_error_mm"], ae["pan_point_mm"], ae["tilt_point_mm"])
        out["encoder_zero_error_deg"] = max(out["encoder_zero_error_deg"], pe["pan_zero_deg"], pe["tilt_zero_deg"])
        out["base_position_error_mm"] = max(out["base_position_error_mm"], pe["position_mm"])
        # pointing of the same pixels (the camera frame alone trades against the principal point)
        out["base_rotation_error_deg"] = max(out["base_rotation_error_deg"], re["ray_deg"])
        out["camera_frame_rotation_error_deg"] = max(out.get("camera_frame_rotation_error_deg", 0.0), pe["rotation_deg"])
    if rig.T_world_crane is not None and truth.T_world_crane is not None:
        out["crane_frame_error_mm"] = crane_frame_error_mm(rig.T_world_crane, truth.T_world_crane)
        out["crane_axis_error_deg"] = float(np.degrees(np.arccos(np.clip(
            rig.T_world_crane[:3, 2] @ truth.T_world_crane[:3, 2], -1, 1))))
    if rig.crane_arm is not None and truth.crane_arm is not None:
        a, b = rig.crane_arm, truth.crane_arm
        out["crane_arm_pivot_error_mm"] = float(np.hypot(a.pivot_radius_m - b.pivot_radius_m,
                                                         a.pivot_height_m - b.pivot_height_m) * 1e3)
        out["crane_arm_length_error_mm"] = abs(a.arm_length_m - b.arm_length_m) * 1e3
        out["crane_arm_offset_error_deg"] = float(np.degrees(abs(a.arm_angle_offset_rad - b.arm_angle_offset_rad)))
    fe, ce = [], []
    for name, cam in rig.cameras.items():
        tc: CameraModel = truth.cameras[name]
        fe += [abs(cam.fx / tc.fx - 1) * 100, abs(cam.fy / tc.fy - 1) * 100]
        ce.append(float(np.hypot(cam.K[0, 2] - tc.K[0, 2], cam.K[1, 2] - tc.K[1, 2])))
    out["focal_error_pct"] = max(fe)
    out["principal_point_error_px"] = max(ce)
    return out


def sidecar_path(rig_path: str | Path) -> Path:
    """``OUT.yaml`` -> ``OUT.calib.json``: what the rig file has no field for (summary, parameter sigmas)."""
    p = Path(rig_path)
    return p.with_name(p.stem + ".calib.json")


def write_outputs(res: ProcedureResult, out: str | Path, report_dir: str | Path | None = None,
                  score: dict | None = None, backlash: dict | None = None) -> dict:
    import json

    for name, bl in (backlash or {}).items():
        g = res.rig.gimbals[name]
        for ax, v in zip((g.pan, g.tilt), np.asarray(bl, float), strict=True):
            if not ax.gravity_flank:  # a preloaded axis keeps the dead band of its flank change
                ax.backlash_rad = float(v)
    path = res.rig.save(out)
    files = {"rig": str(path)}
    extra = {"summary": res.summary}
    if res.refine is not None:
        extra["parameter_sigma"] = res.refine.param_sigma
    sc = sidecar_path(path)
    sc.write_text(json.dumps(extra, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    files["sidecar"] = str(sc)
    if report_dir is not None:
        from calibration.steps_report import write_report

        files.update(write_report(res, report_dir, score=score))
    return files
