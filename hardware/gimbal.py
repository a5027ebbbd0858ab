"""Two-axis gimbals on a DYNAMIXEL bus: command target angles, read angles with timestamps, aim.

The hardware side of a gimbal: two servos (pan, tilt) on a bus, driven through the pure
product-of-exponentials model of :mod:`vision.gimbal` (:class:`vision.gimbal.GimbalModel`,
which also computes the camera pose from the angles; nothing here repeats it). Angles convert to ticks through zero, sign and gear ratio
(``θ = sign · (ticks − zero) · 2π / (4096 · gear_ratio)``); commanded angles are clipped to the
axis' soft limits first. :class:`GimbalPair` reads all four servos with ONE sync read so both
gimbals' angles share one timestamp, and writes all goals with one sync write.

The bus is anything with the :class:`hardware.dynamixel.DynamixelBus` interface
(``sync_read_state(ids) -> BusSample``, ``sync_write_goal_positions({id: ticks})``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vision.gimbal import GimbalModel
from vision.transforms import apply_T, invert_T

# Present Velocity unit of MX(2.0)/X series: 0.229 rev/min at the motor.
RAD_S_PER_VELOCITY_UNIT = 0.229 * 2.0 * np.pi / 60.0


@dataclass(frozen=True)
class GimbalState:
    """Angles of one gimbal at one sync read.

    ``t_ns`` is the host's monotonic time at the reply; angles are NaN when a servo's reading is
    missing (its fault is in ``faults``). Velocities are at the gimbal axis [rad/s].
    """

    gimbal: str
    t_ns: int
    pan_rad: float
    tilt_rad: float
    pan_ticks: int | None
    tilt_ticks: int | None
    pan_velocity_rad_s: float = float("nan")
    tilt_velocity_rad_s: float = float("nan")
    faults: tuple = ()

    @property
    def ok(self) -> bool:
        return math.isfinite(self.pan_rad) and math.isfinite(self.tilt_rad)  # 250 Hz: np.isfinite costs 10x


def _axis_velocity(axis, units) -> float:
    if units is None:
        return float("nan")
    return float(axis.sign * units * RAD_S_PER_VELOCITY_UNIT / axis.gear_ratio)


def state_from_sample(name: str, model: GimbalModel, sample) -> GimbalState:
    """Convert one ``BusSample`` into a gimbal's angles (NaN for a servo not in the sample)."""
    pid, tid = model.pan.servo_id, model.tilt.servo_id
    pt, tt = sample.positions.get(pid), sample.positions.get(tid)
    vel = getattr(sample, "velocities", {}) or {}
    faults = tuple(f for f in getattr(sample, "faults", ()) if getattr(f, "servo_id", None) in (pid, tid))
    return GimbalState(
        gimbal=name,
        t_ns=int(sample.t_ns),
        pan_rad=float(model.pan.ticks_to_rad(pt)) if pt is not None else float("nan"),
        tilt_rad=float(model.tilt.ticks_to_rad(tt)) if tt is not None else float("nan"),
        pan_ticks=None if pt is None else int(pt),
        tilt_ticks=None if tt is None else int(tt),
        pan_velocity_rad_s=_axis_velocity(model.pan, vel.get(pid)),
        tilt_velocity_rad_s=_axis_velocity(model.tilt, vel.get(tid)),
        faults=faults,
    )


class Gimbal:
    """One gimbal on a bus.

    Parameters
    ----------
    bus : an open DYNAMIXEL bus (shared; it serialises access itself).
    model : the gimbal's model (servo ids, zero/sign/gear, limits, kinematics).
    name : used in states and messages.
    """

    def __init__(self, bus, model: GimbalModel, name: str = "gimbal") -> None:
        self.bus = bus
        self.model = model
        self.name = name

    @property
    def ids(self) -> tuple[int, int]:
        return (self.model.pan.servo_id, self.model.tilt.servo_id)

    def goal_ticks(self, pan_rad: float, tilt_rad: float) -> dict[int, int]:
        """Goal positions {id: ticks} for target angles, clipped to the soft limits."""
        p, t = self.model.pan, self.model.tilt
        return {
            p.servo_id: int(p.rad_to_ticks(p.clip(float(pan_rad)))),
            t.servo_id: int(t.rad_to_ticks(t.clip(float(tilt_rad)))),
        }

    def command(self, pan_rad: float, tilt_rad: float) -> dict[int, int]:
        """Send target angles [rad] (clipped to the soft limits); returns the ticks written."""
        goals = self.goal_ticks(pan_rad, tilt_rad)
        self.bus.sync_write_goal_positions(goals)
        return goals

    def read(self) -> GimbalState:
        """One sync read of both servos -> angles with the reply timestamp."""
        return state_from_sample(self.name, self.model, self.bus.sync_read_state(list(self.ids)))

    def T_world_cam(self, state: GimbalState) -> np.ndarray:
        return self.model.T_world_cam(state.pan_rad, state.tilt_rad)


class GimbalPair:
    """Several gimbals on ONE bus: one sync read of all servos, one sync write of all goals.

    Parameters
    ----------
    bus : the open bus.
    models : {gimbal name: GimbalModel}, e.g. ``rig.gimbals``.
    """

    def __init__(self, bus, models: dict[str, GimbalModel]) -> None:
        self.bus = bus
        self.gimbals = {name: Gimbal(bus, m, name) for name, m in models.items()}
        ids = [i for g in self.gimbals.values() for i in g.ids]
        if len(set(ids)) != len(ids):
            raise ValueError(f"servo ids must be unique across the gimbals, got {ids}")
        self.ids = ids

    def __getitem__(self, name: str) -> Gimbal:
        return self.gimbals[name]

    def read(self) -> dict[str, GimbalState]:
        """One sync read of every servo -> {gimbal name: GimbalState} sharing one timestamp."""
        sample = self.bus.sync_read_state(self.ids)
        return {name: state_from_sample(name, g.model, sample) for name, g in self.gimbals.items()}

    def goal_ticks(self, targets: dict[str, tuple[float, float]]) -> dict[int, int]:
        goals: dict[int, int] = {}
        for name, (pan, tilt) in targets.items():
            goals.update(self.gimbals[name].goal_ticks(pan, tilt))
        return goals

    def command(self, targets: dict[str, tuple[float, float]]) -> dict[int, int]:
        """{gimbal: (pan_rad, tilt_rad)} -> one sync write of all goals (clipped); returns the ticks."""
        goals = self.goal_ticks(targets)
        self.bus.sync_write_goal_positions(goals)
        return goals


def aim_angles(model: GimbalModel, p_world_m: np.ndarray, *, initial_rad: tuple[float, float] = (0.0, 0.0),
               iterations: int = 30, tol_rad: float = 1e-10) -> tuple[float, float]:
    """Pan and tilt angles [rad] that put the world point on the camera's optical axis.

    Gauss-Newton on the point's normalised image coordinates (x/z, y/z) -> 0 through the full
    product-of-exponentials model (axis offsets and camera offset included). The result is clipped
    to the soft limits.

    Parameters
    ----------
    model : the gimbal model (calibrated or true).
    p_world_m : (3,) target in the world frame [m].
    initial_rad : start (pan, tilt); the default home pose works for targets in front.
    """
    p = np.asarray(p_world_m, float).reshape(3)
    th = np.array(initial_rad, float)

    def resid(t):
        q = apply_T(invert_T(model.T_world_cam(t[0], t[1])), p)
        if q[2] <= 1e-9:
            # behind the camera: push towards the front through a large residual
            return np.array([1e3 * np.sign(q[0] or 1.0), 1e3 * np.sign(q[1] or 1.0)])
        return q[:2] / q[2]

    for _ in range(iterations):
        r = resid(th)
        J = np.empty((2, 2))
        h = 1e-7
        for j in range(2):
            d = np.zeros(2)
            d[j] = h
            J[:, j] = (resid(th + d) - r) / h
        try:
            step = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(J, r, rcond=None)[0]
        # keep steps moderate so the first iterations from far away stay on the front branch
        n = np.linalg.norm(step)
        if n > 0.5:
            step *= 0.5 / n
        th = th - step
        if n < tol_rad:
            break
    return float(model.pan.clip(th[0])), float(model.tilt.clip(th[1]))
