"""The virtual rig: gimbals (two in virtual_rig.yaml, four in virtual_rig_4.yaml: as many as the
file lists) with simulated servos on ONE simulated DYNAMIXEL bus, a rendered camera on each, the
crane scene, and the ground truth of every frame (hardware/sim only).

The program under test sees only what a real rig gives it: :attr:`VirtualRig.port` (a
pseudo-terminal with the servos, e.g. 1..4: gimbal0 pan/tilt, gimbal1 pan/tilt) and
:attr:`VirtualRig.cameras` (frame sources). The rig configures nothing on the servos itself;
the pipeline's driver does that over the bus, as on real hardware.

True mechanics of a gimbal (product of exponentials with the imperfect TRUE axes)::

    θ_axis(t) = sign · (SimServo.output_angle_rad(t) − zero_angle)   (gear play, eccentricity, lag inside)
    T_world_cam(t) = T_world_gimbal · exp([S_pan] θ_pan) · exp([S_tilt] θ_tilt) · M_gimbal_cam

:meth:`VirtualRig.truth_rig` exports exactly that as a :class:`hardware.rig.Rig` (provenance
"simulator-truth", ``zero_ticks`` = the hidden zero in encoder ticks), so that the rig's
encoder -> pose chain reproduces the true pose apart from the imperfections a rig file cannot
hold (gear backlash with gravity preload, eccentricity, the encoder's periodic error, hunting and
settling at rest, lag, quantisation: :mod:`hardware.sim.drivetrain`, set up by
:mod:`hardware.sim.imperfections` from the YAML). Scoring and bootstrapping only: estimation code
never calls it. :func:`ideal_config` switches the issue-10 imperfections off.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.gimbal import GimbalPair, aim_angles
from hardware.rig import CraneArm, Rig, load_yaml_file
from hardware.sim.imperfections import IDEAL_SERVO, axis_mechanics, draw, tilt_gravity
from hardware.sim.scene import (
    Crane,
    CraneGeometry,
    Scene,
    length_bar_pose,
    motion_from_dict,
    pattern_in_front_of,
    pose_from_spec,
)
from hardware.sim.sim_camera import SimCameraSettings, SimCameraSource
from hardware.sim.truth import FrameTruth, TruthRecorder
from vision.camera import CameraModel
from vision.errors import InputError
from vision.gimbal import TICKS_PER_MOTOR_TURN, AxisModel, GimbalModel

log = logging.getLogger(__name__)

DEFAULT = Path(__file__).with_name("virtual_rig.yaml")

# Nominal camera orientation in the gimbal base frame at home: camera x = gimbal x,
# camera y = -gimbal z, camera z = gimbal y (looking forward along the base's +y).
R_GIMBAL_CAM_NOMINAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

__all__ = ["DEFAULT", "IDEAL_CAMERA", "IDEAL_SERVO", "VirtualRig", "ideal_config", "load_config"]

#: ``camera_defaults`` values that switch the issue-10 camera imperfections off
IDEAL_CAMERA = {"timestamp_offset_ms": 0.0, "drop_probability": 0.0, "electrons_per_dn": 0.0, "f_number": 0.0,
                "vignetting": 0.0, "lighting_gradient": 0.0, "thin_prism": False, "motion_blur": "none"}

SCENE_OBJECTS = ("tip_board", "length_bar", "cross", "axis_pattern_gimbal0", "axis_pattern_gimbal1")


def load_config(path: str | Path = DEFAULT) -> dict:
    path = Path(path)
    cfg = load_yaml_file(path, "virtual rig file")
    if not isinstance(cfg, dict):
        raise InputError(f"{path}: expected a mapping at the top level")
    return cfg


def camera_from_config(d: dict, where: str, *, thin_prism: bool = True) -> CameraModel:
    """The TRUE camera: K, the OpenCV distortion and (if ``thin_prism``) the thin-prism terms s1..s4
    appended as OpenCV's 12-coefficient vector."""
    try:
        K = [[float(d["fx"]), 0.0, float(d["cx"])], [0.0, float(d["fy"]), float(d["cy"])], [0.0, 0.0, 1.0]]
        dist = np.asarray(d.get("dist", [0, 0, 0, 0, 0]), float)
        prism = d.get("thin_prism")
        if thin_prism and prism is not None and np.any(np.asarray(prism, float) != 0):
            prism = np.asarray(prism, float)
            if prism.shape != (4,) or len(dist) > 8:
                raise InputError(f"{where}.thin_prism: expected [s1, s2, s3, s4] beside a dist of <= 8 coefficients")
            dist = np.r_[dist, np.zeros(8 - len(dist)), prism]
        return CameraModel(K=np.array(K), dist=dist, image_size=tuple(d.get("image_size", (1626, 1236))))
    except KeyError as exc:
        raise InputError(f"{where}: missing field {exc.args[0]!r}") from None


def ideal_config(config: dict) -> dict:
    """A copy of a virtual-rig mapping with every servo, gear, timing and imaging imperfection of
    issue 10 switched off (the geometry, noise, blur and jitter stay): for tests that need one
    imperfection at a time."""
    cfg = copy.deepcopy(config)
    cfg.setdefault("servo_defaults", {}).update(IDEAL_SERVO)
    cfg.setdefault("camera_defaults", {}).update(IDEAL_CAMERA)
    return cfg


@dataclass
class TrueGimbal:
    """A gimbal's TRUE mechanics and its two simulated servos.

    ``model.pan.zero_ticks`` / ``model.tilt.zero_ticks`` hold the hidden zero in PHYSICAL motor
    ticks (the servo model's ``motor_position_ticks`` frame); the exported rig adds the servo's
    current encoder offset (multi-turn resets, homing offset) so it is in Present Position ticks.
    """

    name: str
    model: GimbalModel
    pan_servo: object
    tilt_servo: object

    def _axis_angle(self, axis: AxisModel, servo, t_ns: int) -> float:
        zero_rad = axis.zero_ticks * axis.rad_per_tick
        return float(axis.sign * (servo.output_angle_rad(t_ns) - zero_rad))

    def angles_rad(self, t_ns: int) -> tuple[float, float]:
        """True (pan, tilt) axis angles at ``t_ns`` (past or now) [rad]."""
        return (self._axis_angle(self.model.pan, self.pan_servo, t_ns),
                self._axis_angle(self.model.tilt, self.tilt_servo, t_ns))

    def T_world_cam(self, t_ns: int) -> np.ndarray:
        pan, tilt = self.angles_rad(t_ns)
        return self.model.T_world_cam(pan, tilt)

    def motor_ticks(self, t_ns: int) -> tuple[float, float]:
        return float(self.pan_servo.motor_position_ticks(t_ns)), float(self.tilt_servo.motor_position_ticks(t_ns))

    def error_rad(self, t_ns: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """TRUE (gear-stage error, encoder error) of (pan, tilt) at ``t_ns``, axis direction [rad]."""
        out = []
        for axis, servo in ((self.model.pan, self.pan_servo), (self.model.tilt, self.tilt_servo)):
            out.append((axis.sign * servo.play_rad(t_ns), axis.sign * servo.encoder_error_ticks(t_ns) * axis.rad_per_tick))
        return (out[0][0], out[1][0]), (out[0][1], out[1][1])


def _encoder_offset_ticks(servo) -> int:
    """Present Position minus physical motor ticks (multi-turn resets + Homing Offset), an integer."""
    fn = getattr(servo, "encoder_offset_ticks", None)
    if callable(fn):
        return int(fn())
    with servo._lock:  # the servo model keeps both privately; read them consistently
        return int(round(servo._turn_offset + servo._get("Homing Offset")))


def _default_boards() -> dict:
    from vision import boards as vb

    out = {"tip_board": vb.MarkerBoard(), "length_bar": vb.LengthBar(), "cross": vb.CalibrationCross()}
    out["axis_pattern"] = vb.large_axis_pattern()
    return out


class VirtualRig:
    """The whole simulated rig, built from the YAML (see ``virtual_rig.yaml``).

    Parameters
    ----------
    config : the parsed YAML mapping.
    boards : {"tip_board", "length_bar", "cross", "axis_pattern": board} to override the defaults.
    frame_rate_hz : override of ``camera_defaults.frame_rate_hz``.
    """

    def __init__(self, config: dict, *, boards: dict | None = None, frame_rate_hz: float | None = None,
                 where: str = "virtual_rig.yaml", clock=None) -> None:
        self.config = copy.deepcopy(config)
        #: the rig's clock [ns]: the real monotonic clock, or a :class:`hardware.sim.sim_clock.SimClock`
        #: for lock-step runs (every servo, camera and the crane read it)
        self.clock = clock if clock is not None else time.monotonic_ns
        #: monotonic() and sleep() on that clock (waits of the operator, homing)
        self.timebase = clock if clock is not None else time
        self.where = where
        cfg = self.config
        seed = int(cfg.get("seed", 0))
        self.rng = np.random.default_rng(seed)
        self.name = str(cfg.get("name", "virtual-rig"))

        # cameras (true intrinsics)
        cams = cfg.get("cameras") or {}
        if not cams:
            raise InputError(f"{where}: cameras: missing or empty")
        cam_defaults = dict(cfg.get("camera_defaults") or {})
        prism = bool(cam_defaults.get("thin_prism", True))
        self.true_cameras = {str(k): camera_from_config(v, f"{where}: cameras.{k}", thin_prism=prism)
                             for k, v in cams.items()}
        if frame_rate_hz is not None:
            cam_defaults["frame_rate_hz"] = float(frame_rate_hz)
        self.camera_settings = SimCameraSettings.from_dict({**cam_defaults, "timestamp_offset_ms": 0.0})
        # per-camera imaging overrides (cameras.camN.imaging: {noise_sigma_dn: ..., ...}); the
        # timestamp offset is drawn per camera when given as [low, high]
        self.camera_settings_of = {}
        for i, (k, v) in enumerate(cams.items()):
            d = {**cam_defaults, **(v.get("imaging") or {}), "lighting_seed": seed}
            d["pixel_pitch_um"] = float(v.get("pixel_pitch_um", 4.4))
            d["timestamp_offset_ms"] = draw(d.get("timestamp_offset_ms", 0.0), np.random.default_rng([seed, i, 7]),
                                            f"{where}: camera_defaults.timestamp_offset_ms")
            self.camera_settings_of[str(k)] = SimCameraSettings.from_dict(d)

        # servos and gimbals
        from hardware.sim.dxl_bus import SimulatedBus
        from hardware.sim.servo_model import SimServo

        sd = cfg.get("servo_defaults") or {}
        gear = float(sd.get("gear_ratio", 3.0))
        history_s = float(sd.get("truth_history_s", 30.0))
        self.servo_profile = {"profile_velocity": int(sd.get("profile_velocity", 300)),
                              "profile_acceleration": int(sd.get("profile_acceleration", 80))}
        self.servos: dict[int, SimServo] = {}
        self.powerup_truth: dict[int, dict] = {}
        self.gimbals: dict[str, TrueGimbal] = {}
        for gname, g in (cfg.get("gimbals") or {}).items():
            w = f"{where}: gimbals.{gname}"
            cam = g.get("camera")
            if cam not in self.true_cameras:
                raise InputError(f"{w}.camera: {cam!r} is not one of {sorted(self.true_cameras)}")
            axes, servos = {}, {}
            M = pose_from_spec(g.get("camera_home") or {}, f"{w}.camera_home")
            M[:3, :3] = R_GIMBAL_CAM_NOMINAL @ M[:3, :3]
            T_world_gimbal = pose_from_spec(g.get("base") or {}, f"{w}.base")
            for ax in ("pan", "tilt"):
                a = g.get(ax) or {}
                for key in ("servo_id", "omega", "q_m"):
                    if key not in a:
                        raise InputError(f"{w}.{ax}.{key}: missing")
                sid = int(a["servo_id"])
                sign = int(a.get("sign", 1))
                limits_rad = tuple(float(v) for v in np.deg2rad(a.get("limits_deg", [-180.0, 180.0])))
                if sid in self.servos:
                    raise InputError(f"{w}.{ax}.servo_id: {sid} is used twice")
                grav = None
                if ax == "tilt":
                    grav = tilt_gravity(sd, a, np.asarray(a["omega"], float), np.asarray(a["q_m"], float), M,
                                        T_world_gimbal[:3, :3])
                # the hidden zero: the same draws as before issue 10 (a reading within the first turn
                # and a few degrees off home), so that rig files calibrated earlier keep their zeros
                init0 = float(self.rng.uniform(0.0, TICKS_PER_MOTOR_TURN))
                zero0 = init0 - sign * float(self.rng.uniform(-1.0, 1.0)) * np.deg2rad(3.0) * TICKS_PER_MOTOR_TURN * gear / (2 * np.pi)
                mech = axis_mechanics(sd, a, seed=seed, servo_id=sid, gear_ratio=gear, sign=sign,
                                      limits_rad=limits_rad, gravity_AB=grav, where=f"{w}.{ax}", zero_ticks=zero0)
                axes[ax] = AxisModel(
                    servo_id=sid, omega=np.asarray(a["omega"], float), q_m=np.asarray(a["q_m"], float),
                    zero_ticks=mech.zero_ticks, sign=sign, gear_ratio=gear, limits_rad=limits_rad,
                    backlash_rad=mech.gear.backlash_rad,
                )
                servos[ax] = SimServo(sid, str(a.get("model", "mx-64")), gear=mech.gear, encoder=mech.encoder,
                                      rest=mech.rest, initial_flank=mech.initial_flank,
                                      initial_position_ticks=mech.initial_position_ticks, history_s=history_s,
                                      clock=self.clock)
                servos[ax].power_up()
                self.servos[sid] = servos[ax]
                self.powerup_truth[sid] = mech.truth()
            model = GimbalModel(camera=str(cam), pan=axes["pan"], tilt=axes["tilt"], M_gimbal_cam=M,
                                T_world_gimbal=T_world_gimbal)
            self.gimbals[str(gname)] = TrueGimbal(str(gname), model, servos["pan"], servos["tilt"])
        if len(self.gimbals) < 1:
            raise InputError(f"{where}: gimbals: missing or empty")
        bcfg = cfg.get("bus") or {}
        self.bus = SimulatedBus([self.servos[k] for k in sorted(self.servos)], baudrate=int(bcfg.get("baudrate", 1_000_000)),
                                seed=seed)
        self.reply_latency_ms = float(bcfg.get("reply_latency_ms", 0.0))

        # scene
        self.boards = boards if boards is not None else _default_boards()
        ccfg = cfg.get("crane") or {}
        self.crane_geometry = CraneGeometry.from_dict(ccfg)
        self.T_world_crane = pose_from_spec(ccfg.get("base") or {}, f"{where}: crane.base")
        self.crane = Crane(self.crane_geometry, self.T_world_crane, self.boards.get("tip_board"), clock=self.clock)
        init = ccfg.get("initial") or {}
        self.crane.set_state(np.deg2rad(init.get("slew_deg", 0.0)), np.deg2rad(init.get("boom_deg", 77.0)))
        self._motion_cfg = ccfg.get("motion") or {"kind": "still"}
        self.scene = Scene(clock=self.clock)
        scfg = cfg.get("scene") or {}
        present = set(scfg.get("present", ["tip_board"]))
        unknown = present - set(SCENE_OBJECTS)
        if unknown:
            raise InputError(f"{where}: scene.present: unknown objects {sorted(unknown)}; known: {list(SCENE_OBJECTS)}")
        self._scene_cfg = scfg
        if "tip_board" in self.boards:
            self.scene.add("tip_board", self.boards["tip_board"], lambda t: self.crane.T_world_board(t),
                           present="tip_board" in present, px_per_m=3000.0)
        if "length_bar" in self.boards:
            self.place_length_bar((scfg.get("length_bar") or {}).get("observation_angle_deg", 0.0),
                                  present="length_bar" in present)
        if "cross" in self.boards:
            # the world frame IS the cross's frame
            self.scene.add("cross", self.boards["cross"], np.eye(4), present="cross" in present, px_per_m=1500.0)
        if "axis_pattern" in self.boards:
            d = float((scfg.get("axis_pattern") or {}).get("distance_m", 2.0))
            for gname in self.gimbals:
                self.place_axis_pattern(gname, distance_m=d, present=f"axis_pattern_{gname}" in present)

        # cameras and truth
        self.truth = TruthRecorder()
        self.cameras: dict[str, SimCameraSource] = {}
        for tg in self.gimbals.values():
            cam = tg.model.camera
            self.cameras[cam] = SimCameraSource(
                cam, self.true_cameras[cam], tg.T_world_cam, self.scene.items_world_over, self.camera_settings_of[cam],
                on_frame=self._make_recorder(tg), seed=seed + 101 + len(self.cameras), clock=self.clock,
            )
        self._gimbal_of_camera = {tg.model.camera: g for g, tg in self.gimbals.items()}
        #: if set, :meth:`stop` writes the run's truth there (npz + json), beside the run's outputs
        self.truth_path: Path | None = None
        self._started = False
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_yaml(cls, path: str | Path = DEFAULT, **kw) -> VirtualRig:
        """The virtual rig with the imperfections of a YAML file (default: the shipped one)."""
        return cls(load_config(path), where=str(path), **kw)

    def place_length_bar(self, observation_angle_deg: float, *, orientation: str | None = None, radius_m: float | None = None,
                         height_m: float | None = None, present: bool = True) -> np.ndarray:
        """Put the length bar at an observation angle around the midpoint between the gimbals (seed Table 1).

        Unset options come from the YAML ``scene.length_bar``. Returns T_world_bar.
        """
        lb = self._scene_cfg.get("length_bar") or {}
        orientation = orientation or lb.get("orientation", "horizontal")
        radius_m = lb.get("radius_m", 5.5) if radius_m is None else radius_m
        height_m = lb.get("height_m", 1.5) if height_m is None else height_m
        mid = np.mean([g.model.T_world_gimbal[:3, 3] for g in self.gimbals.values()], axis=0)
        T = length_bar_pose(self.boards["length_bar"], mid, np.deg2rad(float(observation_angle_deg)), radius_m=float(radius_m),
                            height_m=float(height_m), orientation=orientation)
        self.scene.add("length_bar", self.boards["length_bar"], T, present=present, px_per_m=3000.0)
        return T

    def place_axis_pattern(self, gimbal: str, *, distance_m: float = 2.0, azimuth_deg: float = 0.0,
                           elevation_deg: float = 0.0, name: str | None = None, present: bool = True,
                           board=None) -> np.ndarray:
        """Put the large step-2 calibration pattern ``distance_m`` from a gimbal's camera height,
        facing it, at (azimuth, elevation) in the gimbal frame (0, 0 = straight ahead; azimuth
        positive left like a positive pan, elevation positive up). Several patterns around a
        gimbal: give each a ``name`` (default ``axis_pattern_<gimbal>``) and its ``board`` (default
        the rig's axis pattern). Returns T_world_board."""
        tg = self.gimbals[gimbal]
        board = self.boards["axis_pattern"] if board is None else board
        cam_height = float(tg.model.M_gimbal_cam[2, 3])
        T = pattern_in_front_of(board, tg.model.T_world_gimbal, distance_m=distance_m,
                                height_m=cam_height, azimuth_rad=np.deg2rad(azimuth_deg),
                                elevation_rad=np.deg2rad(elevation_deg))
        self.scene.add(name or f"axis_pattern_{gimbal}", board, T, present=present, px_per_m=2500.0)
        return T

    def _make_recorder(self, tg: TrueGimbal):
        def on_frame(frame, t_true_ns: int, delivered: bool) -> None:
            st = self.crane.state(t_true_ns)
            pan, tilt = tg.angles_rad(t_true_ns)
            play, enc = tg.error_rad(t_true_ns)
            self.truth.record_frame(FrameTruth(
                camera=frame.camera, seq=frame.seq, t_true_ns=int(t_true_ns), t_stamp_ns=int(frame.t_exposure_ns),
                T_world_cam=tg.model.T_world_cam(pan, tilt), pan_rad=pan, tilt_rad=tilt,
                motor_ticks=tg.motor_ticks(t_true_ns), tip_world_m=self.crane.tip_world_m(state=st),
                T_world_board=self.crane.T_world_board(state=st), slew_rad=st.slew_rad, boom_rad=st.boom_rad,
                delivered=delivered, play_rad=play, encoder_error_rad=enc,
            ))
        return on_frame

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, cameras: bool = True, motion: bool = True) -> VirtualRig:
        """Start the bus (``port``), the scripted crane motion of the YAML, and the cameras."""
        with self._lock:
            if self._started:
                return self
            self.bus.start()
            if self.reply_latency_ms > 0:
                self.bus.faults.delay(self.reply_latency_ms)
            if motion:
                self.crane.set_motion(motion_from_dict(self._motion_cfg))
            self._started = True
        if cameras:
            self.start_cameras()
        return self

    def start_cameras(self) -> None:
        # build every renderer first (~2 s each) so the cameras start together
        for c in self.cameras.values():
            _ = c.renderer
        if self.camera_settings.synchronized:
            t0 = self.clock() + int(0.05e9)
            for c in self.cameras.values():
                c.first_exposure_ns = t0
        for c in self.cameras.values():
            c.start()

    def prerender(self, n_frames: int, *, replay_rate_hz: float | None = None) -> None:
        """Benchmark mode: every camera renders ``n_frames`` now (gimbals where they are, crane
        moving as scripted) and then replays them at ``replay_rate_hz`` once started. Replayed
        frames carry fresh timestamps; their truth is not recorded (throughput only)."""
        for c in self.cameras.values():
            c.prerender(n_frames, replay_rate_hz=replay_rate_hz)

    def stop(self) -> None:
        """Stop the cameras and the bus; save the truth if :attr:`truth_path` is set."""
        for c in self.cameras.values():
            try:
                c.stop()
            except Exception:  # pragma: no cover - best effort at shutdown
                log.exception("stopping camera %s", c.name)
        with self._lock:
            if self._started:
                self.bus.stop()
                self._started = False
        if self.truth_path is not None:
            self.save_truth(self.truth_path)

    def __enter__(self) -> VirtualRig:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> str:
        """Device path of the simulated bus (after :meth:`start`)."""
        p = getattr(self.bus, "port", None)
        if not p:
            raise RuntimeError("the virtual rig's bus is not started; call start() first")
        return p

    # ------------------------------------------------------------------ truth
    def aim_open_loop(self, bus, target_world_m: np.ndarray, *, rig: Rig, tol_ticks: int = 2,
                      timeout_s: float = 10.0) -> tuple[dict, dict[int, int], bool]:
        """Point both gimbals' optical axes at a world point open loop through ``rig``'s gimbal
        models (the rig file an operator has, or the truth rig for test staging:
        ``hardware.sim.operator``). The servos must be configured. Returns ({gimbal: (pan, tilt)}
        [rad], {servo id: goal ticks}, whether every goal was reached within ``tol_ticks``)."""
        ids = sorted(self.servos)
        targets = {g: aim_angles(m, target_world_m) for g, m in rig.gimbals.items()}
        goals = GimbalPair(bus, rig.gimbals).command(targets)
        tb = self.timebase
        deadline = tb.monotonic() + timeout_s
        reached = False
        while tb.monotonic() < deadline:
            s = bus.sync_read_state(ids)
            if all(i in s.positions and abs(s.positions[i] - goals[i]) <= tol_ticks for i in ids):
                reached = True
                break
            tb.sleep(0.02)
        tb.sleep(0.1)  # let the servo lag settle
        return targets, goals, reached

    def truth_rig(self) -> Rig:
        """The rig file of simulator truth (provenance "simulator-truth"): scoring/bootstrapping only."""
        gimbals = {}
        for name, tg in self.gimbals.items():
            m = copy.deepcopy(tg.model)
            m.pan.zero_ticks = tg.model.pan.zero_ticks + _encoder_offset_ticks(tg.pan_servo)
            m.tilt.zero_ticks = tg.model.tilt.zero_ticks + _encoder_offset_ticks(tg.tilt_servo)
            gimbals[name] = m
        boards = {}
        for k, b in self.boards.items():
            if hasattr(b, "to_dict"):
                try:
                    boards[k] = b.to_dict()
                except Exception as exc:  # a board without serialisation must not block the export
                    log.warning("board %s: to_dict failed: %s", k, exc)
        return Rig(
            name=f"{self.name}-truth", provenance="simulator-truth", cameras=copy.deepcopy(self.true_cameras),
            gimbals=gimbals, bus={"port": getattr(self.bus, "port", None), "baudrate": self.bus_baudrate, "protocol": 2.0},
            T_world_crane=self.T_world_crane.copy(), boards=boards, crane_arm=self.crane_arm_data_sheet(),
        )

    def crane_arm_data_sheet(self) -> CraneArm:
        """The crane arm as its data sheet gives it (the crane's geometry, no calibration needed)."""
        g = self.crane_geometry
        return CraneArm(pivot_radius_m=g.pivot_radius_m, pivot_height_m=g.pivot_height_m, arm_length_m=g.arm_length_m,
                        arm_angle_offset_rad=g.arm_angle_offset_rad, source="data sheet (virtual rig crane)")

    @property
    def bus_baudrate(self) -> int:
        return int((self.config.get("bus") or {}).get("baudrate", 1_000_000))

    def truth_tip_world_m(self, t_ns: int | None = None) -> np.ndarray:
        """True crane tip (tracked marker centre) in the world at ``t_ns`` (default now), (3,) [m]."""
        return self.crane.tip_world_m(t_ns)

    def sim_camera_pose(self, cam: str, t_ns: int | None = None) -> np.ndarray:
        """True T_world_cam of camera ``cam`` at ``t_ns`` (default now)."""
        if cam not in self._gimbal_of_camera:
            raise KeyError(f"no camera {cam!r}; cameras: {sorted(self._gimbal_of_camera)}")
        return self.gimbals[self._gimbal_of_camera[cam]].T_world_cam(self.clock() if t_ns is None else int(t_ns))

    def true_angles(self, gimbal: str, t_ns: int | None = None) -> tuple[float, float]:
        return self.gimbals[gimbal].angles_rad(self.clock() if t_ns is None else int(t_ns))

    def truth_meta(self) -> dict:
        return {
            "rig": self.truth_rig().to_dict(),
            "config": self.config,
            "crane": {"geometry": self.crane_geometry.to_dict(), "T_world_crane": self.T_world_crane.tolist(),
                      "motion_history": self.crane.motion_history()},
            "scene": {"present": self.scene.present(),
                      "poses_now": {n: self.scene.pose(n, self.clock()).tolist() for n in self.scene.names}},
            "cameras": {k: c.stats.to_dict() for k, c in self.cameras.items()},
            "imperfections": self.imperfections_truth(),
        }

    def imperfections_truth(self) -> dict:
        """Every drawn imperfection of this rig (scoring only): per servo and per camera."""
        from dataclasses import asdict

        servos = {}
        for sid, s in self.servos.items():
            servos[str(sid)] = {**s.truth_params(), **self.powerup_truth.get(sid, {})}
        cams = {k: {"settings": asdict(self.camera_settings_of[k]), "dist": self.true_cameras[k].dist.tolist()}
                for k in self.cameras}
        return {"servos": servos, "cameras": cams}

    def save_truth(self, path: str | Path) -> tuple[Path, Path]:
        """Write the truth of this run (npz + json) at ``path`` (a stem or directory)."""
        return self.truth.save(path, extra_meta=self.truth_meta())
