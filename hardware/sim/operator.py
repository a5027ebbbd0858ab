"""The operator on the virtual rig: what a person does by hand on a real rig, done through the
simulator (and through simulator truth where a person would use their eyes).

- :func:`aim_as_operator`: what an operator has before a measurement: the rig file and a rough
  idea where the target is (:func:`rough_guess`: truth plus a stated error); homes the servos
  (power-up ambiguity) and points both cameras there through the rig file's gimbal models;
- :func:`point_gimbals`: configure the servos and point both cameras at a world point open
  loop from the TRUE gimbal models (test and benchmark staging only, never a measurement);
- :class:`SimStage`: the calibration technician: puts each step's calibration object into the
  scene (the large pattern in front of a gimbal, a board in front of a camera, the cross) and
  drives the crane to the requested joint angles; it never hands truth to the estimators (the
  real-rig counterpart is ``calibration.procedure.PromptStage``);
- :func:`open_for_calibration`: the virtual rig started, its servos configured and its cameras
  running, for a calibration session.

Only the CLI, ``experiments/`` and tests use this module: the pipeline (``tracker/``,
``calibration/``) never imports ``hardware.sim``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Aimed:
    """What :func:`point_gimbals` did."""

    targets_rad: dict[str, tuple[float, float]]  # {gimbal: (pan, tilt)}
    goals_ticks: dict[int, int]  # {servo id: goal position}
    moved_ticks: dict[int, int]  # {servo id: signed move}; 0 where the start was not read
    reached: bool  # every goal within the tolerance before the timeout


def configure_servos(vr, bus, *, attempts: int = 4) -> None:
    """Extended position mode with the virtual rig's profile on every servo (a loaded machine can
    starve the simulated bus for a moment: retried ``attempts`` times)."""
    ids = sorted(vr.servos)
    for attempt in range(attempts):
        try:
            bus.configure_extended_position(ids, **vr.servo_profile)
            return
        except Exception as exc:
            if attempt == attempts - 1:
                raise
            log.warning("configuring the servos failed (%s); retrying", exc)
            vr.timebase.sleep(0.5)


def point_gimbals(vr, bus, target_world_m: np.ndarray, *, tol_ticks: int = 2, timeout_s: float = 10.0,
                  truth=None) -> Aimed:
    """Configure the servos and point both gimbals at a world point, open loop from the TRUE
    gimbal models (``truth``: the truth rig, default ``vr.truth_rig()``; e.g. the one a servo
    child process reported).

    ``moved_ticks`` is each axis's signed aiming move: the tracker does not see it, yet it decides
    which edge of its backlash dead band each gear output rests against
    (``tracker.config.PlayConfig.last_move_ticks``)."""
    configure_servos(vr, bus)
    return _aim(vr, bus, target_world_m, truth if truth is not None else vr.truth_rig(), tol_ticks, timeout_s)


def _aim(vr, bus, target_world_m: np.ndarray, rig, tol_ticks: int, timeout_s: float) -> Aimed:
    """Point both gimbals at a world point through ``rig``'s models; note each axis's move."""
    ids = sorted(vr.servos)
    try:
        start = dict(bus.sync_read_state(ids).positions)
    except Exception as exc:  # the side stays unknown; the loop then assumes a centred play
        log.warning("reading the servos before aiming failed (%s)", exc)
        start = {}
    targets, goals, reached = vr.aim_open_loop(bus, target_world_m, tol_ticks=tol_ticks, timeout_s=timeout_s, rig=rig)
    if not reached:
        log.warning("gimbals did not reach their aiming goals within %.0f s", timeout_s)
    moved = {i: int(goals[i] - start[i]) if i in start else 0 for i in ids}
    return Aimed(targets, goals, moved, reached)


def rough_guess(vr, p_true_m: np.ndarray, rng: np.random.Generator, *, error_m: float = 0.2,
                error_deg: float = 5.0) -> np.ndarray:
    """An operator's rough idea of where a target is: the true point turned by ``error_deg``
    (random sign) about the vertical through the midpoint between the gimbals, then moved by
    ``error_m`` in a random horizontal direction. The stated error is the test: the tracker's
    acquisition must find the target from there."""
    p = np.asarray(p_true_m, float).reshape(3)
    mid = np.mean([g.model.T_world_gimbal[:3, 3] for g in vr.gimbals.values()], axis=0)
    a = np.radians(error_deg) * rng.choice([-1.0, 1.0])
    c, s_ = np.cos(a), np.sin(a)
    d = p - mid
    q = mid + np.array([c * d[0] - s_ * d[1], s_ * d[0] + c * d[1], d[2]])
    b = rng.uniform(0.0, 2 * np.pi)
    return q + error_m * np.array([np.cos(b), np.sin(b), 0.0])


def aim_as_operator(vr, bus, rig, target_guess_m: np.ndarray, *, tol_ticks: int = 2, timeout_s: float = 10.0,
                    home: bool = True) -> Aimed:
    """Configure the servos, resolve the power-up ambiguity (``home``; once per session:
    :func:`hardware.homing.resolve_power_up` with the rig file) and point both gimbals at
    ``target_guess_m`` through the RIG FILE's gimbal models, as an operator would. Uses nothing
    of the simulator's truth."""
    from hardware.homing import resolve_power_up

    configure_servos(vr, bus)
    if home:
        resolve_power_up(bus, rig, timebase=vr.timebase)
    return _aim(vr, bus, target_guess_m, rig, tol_ticks, timeout_s)


class SimStage:
    """Stages the virtual rig's scene for each calibration step (what a technician does on a real rig)."""

    def __init__(self, virtual_rig):
        self.virtual_rig = virtual_rig
        self._slew = 0.0
        self._boom = np.radians(77.0)

    def show(self, names: list[str]) -> None:
        for n in self.virtual_rig.scene.names:
            self.virtual_rig.scene.set_present(n, n in names)

    def place_board_around(self, gimbal: str, name: str, board, azimuth_deg: float, elevation_deg: float,
                           distance_m: float = 2.0) -> None:
        """Put up a step-2 board ``distance_m`` from a gimbal at (azimuth, elevation) of its base,
        facing it (hidden until shown); where it ends up is the simulator's, never told to the
        calibration (each board's pose is an unknown of the step-2 bundle)."""
        vr = self.virtual_rig
        if name in vr.scene:
            vr.scene.remove(name)
        vr.place_axis_pattern(gimbal, distance_m=distance_m, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg,
                              name=name, present=False, board=board)

    def hold_board_in_front(self, cam: str, board, T_cam_board: np.ndarray, name: str = "calib_board") -> None:
        """Hold a board at a pose relative to the camera (the technician looks at the live view)."""
        T_world_cam = self.virtual_rig.sim_camera_pose(cam)
        T = T_world_cam @ T_cam_board
        if name in self.virtual_rig.scene:
            self.virtual_rig.scene.remove(name)
        self.virtual_rig.scene.add(name, board, T, present=True, px_per_m=4000.0)

    def remove_board(self, name: str = "calib_board") -> None:
        self.virtual_rig.scene.remove(name)

    def crane_to(self, which: str, value_rad: float) -> None:
        if which == "slew":
            self._slew = float(value_rad)
        else:
            self._boom = float(value_rad)
        self.virtual_rig.crane.set_state(self._slew, self._boom)
        self.virtual_rig.timebase.sleep(0.02)


class LockstepCamera:
    """A simulated camera read in lock step (``--clock sim``): no thread; ``read(timeout_s)``
    moves the simulated clock to the next exposure's end (+ read-out) and renders it there, or
    by ``timeout_s`` if no frame is due before. Like the real source's bounded queue it keeps
    only the newest ``queue_size`` exposures: slots the reader let pass are not rendered."""

    def __init__(self, cam, clock, *, phase_s: float = 0.0, readout_s: float = 0.004, queue_size: int = 2):
        self.cam = cam
        self.name = cam.name
        self.clock = clock
        self.period_ns = int(round(1e9 / cam.settings.frame_rate_hz))
        self.exposure_ns = int(cam.settings.exposure_s * 1e9)
        self.readout_ns = int(readout_s * 1e9)
        self.t0_ns = clock() + int(phase_s * 1e9)
        self.queue_size = int(queue_size)
        self._k = 0
        self.running = False

    @property
    def stopped(self) -> bool:
        return not self.running

    def _avail_ns(self, k: int) -> int:
        return self.t0_ns + k * self.period_ns + self.exposure_ns + self.readout_ns

    def start(self):
        if not self.running:
            self.running = True
            # the first exposure that starts after now
            self._k = max(self._k, -(-(self.clock() - self.t0_ns) // self.period_ns))
        return self

    def stop(self, timeout_s: float = 0.0) -> None:
        self.running = False

    def read(self, timeout_s: float = 1.0):
        if not self.running:
            return None
        end = self.clock() + int(max(0.0, timeout_s) * 1e9)
        while True:
            latest = (self.clock() - self.t0_ns - self.exposure_ns - self.readout_ns) // self.period_ns
            self._k = max(self._k, latest - self.queue_size + 1)
            t_avail = self._avail_ns(self._k)
            if t_avail > end:
                self.clock.advance_to(end)
                return None
            self.clock.advance_to(t_avail)
            k = self._k
            self._k += 1
            f = self.cam.expose(self.t0_ns + k * self.period_ns)
            if f is not None:
                return f


@dataclass
class CalibrationRig:
    """A started virtual rig ready for calibration: its bus open, servos configured, cameras
    running (``cameras``: the sources the session reads: the rig's, or lock-step ones)."""

    virtual_rig: object
    bus: object
    stage: SimStage
    cameras: dict | None = None
    clock: object = None

    def close(self) -> None:
        try:
            self.bus.close()
        finally:
            self.virtual_rig.stop()


def open_for_calibration(rig_yaml=None, *, frame_rate_hz: float, profile: dict, servo_ids=(1, 2, 3, 4),
                         lockstep_phases=None) -> CalibrationRig:
    """Start the virtual rig (nothing in view, crane still), open the project's DYNAMIXEL driver on
    its bus, configure the servos with ``profile`` and start the cameras.

    ``lockstep_phases``: ``f(virtual_rig) -> {camera: first exposure [s]}`` (e.g.
    ``experiments.lockstep.camera_phases_s``) to run in lock step: the rig on a
    :class:`~hardware.sim.sim_clock.SimClock` that only the session moves (its waits, each bus
    read, each frame read: :class:`LockstepCamera`), so a calibration gives the same data on a
    quiet or a loaded machine."""
    from hardware.dynamixel import DynamixelBus
    from hardware.sim.virtual_rig import DEFAULT, VirtualRig

    clock = None
    if lockstep_phases is not None:
        from hardware.sim.sim_clock import SimClock

        clock = SimClock()
    vr = VirtualRig.from_yaml(rig_yaml or DEFAULT, frame_rate_hz=frame_rate_hz, clock=clock)
    vr.start(cameras=False, motion=False)
    stage = SimStage(vr)
    stage.show([])
    bus = DynamixelBus(vr.port, vr.bus_baudrate, **({"clock": clock} if clock is not None else {}))
    try:
        bus.open()
        bus.configure_extended_position(list(servo_ids), **profile)
        if clock is None:
            vr.start_cameras()
            cams = dict(vr.cameras)
        else:
            ph = lockstep_phases(vr)
            cams = {}
            for name, c in vr.cameras.items():
                _ = c.renderer  # built once, before the clock runs
                cams[name] = LockstepCamera(c, clock, phase_s=ph[name])
    except BaseException:
        vr.stop()
        raise
    return CalibrationRig(vr, bus, stage, cams, clock)
