"""Two-axis gimbal kinematics: encoder ticks -> joint angles -> camera pose (pure computation).

The model of a gimbal, without any bus: ``hardware.gimbal`` drives real (or simulated) servos
with it (commands, sync reads, aiming), this module only computes.

``T_gimbal_cam(θ_pan, θ_tilt) = exp([S_pan] θ_pan) · exp([S_tilt] θ_tilt) · M`` with both screw
axes given by a unit direction ω and a point q in the gimbal base frame at home (the product of
exponentials). Each revolute factor has the closed form ``[[R, (I − R) q], [0, 1]]`` with R the
Rodrigues rotation about ω: that is what the scalar pose uses (the tracker evaluates poses a
dozen times per stereo frame); arrays of angles go through the general batched ``exp_se3``.
Encoder to angle: ``θ = sign · (ticks − E(ticks) − zero) · 2π / (4096 · gear_ratio)`` with
``E`` the calibrated periodic error of one horn turn (encoder non-linearity plus the pinion's
eccentricity, both once per 4096 ticks): ``E(p) = Σ_n c_n cos(n w) + s_n sin(n w)``,
``w = 2π p / 4096`` (Present Position ticks; the power-up homing keeps them modulo 4096).
The gear play is not in the ticks: ``θ_engaged = θ − flank · backlash / 2`` (flank +1/-1 the
tick direction of the last move: :mod:`tracker.play`); an axis whose load holds one flank
(``gravity_flank``) has its zero on that flank and shows no play at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vision.transforms import gimbal_pose, screw_axis

TICKS_PER_MOTOR_TURN = 4096


@dataclass
class AxisModel:
    """One revolute gimbal axis driven by one servo behind a reduction gear."""

    servo_id: int
    omega: np.ndarray  # (3,) unit direction, gimbal base frame
    q_m: np.ndarray  # (3,) a point on the axis, gimbal base frame [m]
    zero_ticks: float = 0.0
    sign: int = 1
    gear_ratio: float = 3.0
    limits_rad: tuple[float, float] = (-np.pi, np.pi)
    backlash_rad: float = 0.0  # total play of the gear at the axis (dead band width)
    backlash_sigma_rad: float = 0.0  # its 1-sigma uncertainty (0: not estimated)
    # +-1: a load (gravity) holds the gear on the flank reached by moving in that tick direction,
    # so the play shows only under acceleration; 0: the flank follows the last reversal
    gravity_flank: int = 0
    # periodic error of one horn turn [ticks]: [[c_1, s_1], [c_2, s_2], ...] (see module doc)
    encoder_fourier_ticks: list = field(default_factory=list)
    encoder_fourier_sigma_ticks: list = field(default_factory=list)
    # eccentricity of the gimbal gear, once per OUTPUT turn, as the same kind of error [ticks]:
    # [c, s] of cos/sin(2 pi ticks / (4096 gear_ratio)); empty: none
    gear_fourier_ticks: list = field(default_factory=list)
    gear_fourier_sigma_ticks: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self.omega = np.asarray(self.omega, dtype=float).reshape(3)
        n = np.linalg.norm(self.omega)
        if n < 1e-9:
            raise ValueError("axis direction omega must be non-zero")
        self.omega = self.omega / n
        self.q_m = np.asarray(self.q_m, dtype=float).reshape(3)
        if self.sign not in (1, -1):
            raise ValueError(f"sign must be +1 or -1, got {self.sign}")
        if not self.gear_ratio > 0:
            raise ValueError(f"gear_ratio must be positive, got {self.gear_ratio}")
        lo, hi = (float(v) for v in self.limits_rad)
        if not lo < hi:
            raise ValueError(f"limits_rad must be (low, high) with low < high, got {self.limits_rad}")
        self.limits_rad = (lo, hi)
        self.backlash_rad = float(self.backlash_rad)
        if not self.backlash_rad >= 0:
            raise ValueError(f"backlash_rad must be >= 0, got {self.backlash_rad}")
        self.backlash_sigma_rad = float(self.backlash_sigma_rad)
        self.gravity_flank = int(self.gravity_flank)
        if self.gravity_flank not in (-1, 0, 1):
            raise ValueError(f"gravity_flank must be -1, 0 or +1, got {self.gravity_flank}")
        fc = np.asarray(self.encoder_fourier_ticks, dtype=float).reshape(-1, 2)
        self.encoder_fourier_ticks = fc.tolist()
        self.encoder_fourier_sigma_ticks = np.asarray(self.encoder_fourier_sigma_ticks, float).reshape(-1, 2).tolist()
        for name in ("gear_fourier_ticks", "gear_fourier_sigma_ticks"):
            v = np.asarray(getattr(self, name), float).ravel()
            if len(v) not in (0, 2):
                raise ValueError(f"{name} must be [c, s] or empty, got {getattr(self, name)}")
            setattr(self, name, v.tolist())

    @property
    def _fc(self) -> np.ndarray:
        return np.asarray(self.encoder_fourier_ticks, dtype=float).reshape(-1, 2)

    @property
    def rad_per_tick(self) -> float:
        return 2.0 * np.pi / (TICKS_PER_MOTOR_TURN * self.gear_ratio)

    @property
    def screw(self) -> np.ndarray:
        return screw_axis(self.omega, self.q_m)

    def encoder_error_ticks(self, ticks):
        """Calibrated periodic error ``E`` at Present Position ``ticks`` (0 without a model): the
        horn's harmonics and the gimbal gear's once-per-output-turn term."""
        p = np.asarray(ticks, dtype=float)
        out = np.zeros_like(p)
        w = (2.0 * np.pi / TICKS_PER_MOTOR_TURN) * p
        if len(self._fc):
            n = np.arange(1, len(self._fc) + 1).reshape((-1,) + (1,) * p.ndim)
            out = out + np.sum(self._fc[:, 0].reshape(n.shape) * np.cos(n * w)
                               + self._fc[:, 1].reshape(n.shape) * np.sin(n * w), 0)
        if self.gear_fourier_ticks:
            c, s_ = self.gear_fourier_ticks
            out = out + c * np.cos(w / self.gear_ratio) + s_ * np.sin(w / self.gear_ratio)
        return out

    @property
    def _has_error(self) -> bool:
        return bool(len(self._fc) or self.gear_fourier_ticks)

    def ticks_to_rad(self, ticks):
        if isinstance(ticks, (int, float, np.integer, np.floating)):
            return self._ticks_to_rad_scalar(float(ticks))
        p = np.asarray(ticks, dtype=float)
        if self._has_error:
            p = p - self.encoder_error_ticks(p)
        return self.sign * (p - self.zero_ticks) * self.rad_per_tick

    def _error_scalar(self, p: float) -> float:
        """:meth:`encoder_error_ticks` of one reading in plain floats, the same terms in the same
        order (the servo thread converts four readings per cycle at 250 Hz; the array path costs
        ~10x); 0.0 without a model."""
        w = (2.0 * math.pi / TICKS_PER_MOTOR_TURN) * p
        err = 0.0
        for n, (c, s_) in enumerate(self.encoder_fourier_ticks, 1):
            err += float(c) * math.cos(n * w) + float(s_) * math.sin(n * w)
        if self.gear_fourier_ticks:
            c, s_ = self.gear_fourier_ticks
            err = err + float(c) * math.cos(w / self.gear_ratio) + float(s_) * math.sin(w / self.gear_ratio)
        return err

    def _ticks_to_rad_scalar(self, p: float) -> np.float64:
        return np.float64(self.sign * (p - self._error_scalar(p) - self.zero_ticks) * self.rad_per_tick)

    def rad_to_ticks(self, angle_rad):
        """Inverse of :meth:`ticks_to_rad`, rounded to whole ticks (what a servo accepts)."""
        if isinstance(angle_rad, (int, float, np.integer, np.floating)):
            h = float(angle_rad) / (self.sign * self.rad_per_tick) + self.zero_ticks
            p = h
            if len(self.encoder_fourier_ticks) or len(self.gear_fourier_ticks):
                for _ in range(3):  # p - E(p) = h: fixed point, |E'| << 1
                    p = h + self._error_scalar(p)
            return np.int64(round(p))  # half to even, as np.rint
        h = np.asarray(angle_rad, dtype=float) / (self.sign * self.rad_per_tick) + self.zero_ticks
        p = h
        for _ in range(3 if self._has_error else 0):  # p - E(p) = h: fixed point, |E'| << 1
            p = h + self.encoder_error_ticks(p)
        return np.rint(p).astype(np.int64)

    def clip(self, angle_rad):
        return np.clip(angle_rad, *self.limits_rad)

    def to_dict(self) -> dict:
        return {
            "servo_id": int(self.servo_id),
            "omega": self.omega.tolist(),
            "q_m": self.q_m.tolist(),
            "zero_ticks": float(self.zero_ticks),
            "sign": int(self.sign),
            "gear_ratio": float(self.gear_ratio),
            "limits_rad": list(self.limits_rad),
            "backlash_rad": float(self.backlash_rad),
            "backlash_sigma_rad": float(self.backlash_sigma_rad),
            "gravity_flank": int(self.gravity_flank),
            "encoder_fourier_ticks": [list(map(float, r)) for r in self.encoder_fourier_ticks],
            "encoder_fourier_sigma_ticks": [list(map(float, r)) for r in self.encoder_fourier_sigma_ticks],
            "gear_fourier_ticks": [float(v) for v in self.gear_fourier_ticks],
            "gear_fourier_sigma_ticks": [float(v) for v in self.gear_fourier_sigma_ticks],
        }


@dataclass
class GimbalModel:
    """A calibrated gimbal: two axes, the home camera pose and the base pose in the world."""

    camera: str
    pan: AxisModel
    tilt: AxisModel
    M_gimbal_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_world_gimbal: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        self.M_gimbal_cam = np.asarray(self.M_gimbal_cam, dtype=float).reshape(4, 4)
        self.T_world_gimbal = np.asarray(self.T_world_gimbal, dtype=float).reshape(4, 4)

    def T_gimbal_cam(self, pan_rad, tilt_rad) -> np.ndarray:
        """(4, 4) camera pose in the gimbal base; (..., 4, 4) for arrays of angles."""
        if np.ndim(pan_rad) or np.ndim(tilt_rad):
            return gimbal_pose(self.M_gimbal_cam, self.pan.screw, self.tilt.screw, pan_rad, tilt_rad)
        return (_trig_outer(pan_rad, tilt_rad) @ self._basis()[0]).reshape(4, 4)

    def T_world_cam(self, pan_rad, tilt_rad) -> np.ndarray:
        if np.ndim(pan_rad) or np.ndim(tilt_rad):
            return self.T_world_gimbal @ self.T_gimbal_cam(pan_rad, tilt_rad)
        return (_trig_outer(pan_rad, tilt_rad) @ self._basis()[1]).reshape(4, 4)

    def pose_and_axes(self, pan_rad: float, tilt_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`T_world_cam` (scalar angles) and both axes in the world at that pose: directions
        ω (2, 3) and points q (2, 3), pan first, the tilt axis carried by the pan rotation (the
        product of exponentials' space Jacobian: a point turns by ω × (p - q) per radian about
        each axis)."""
        trig = _trig_outer(pan_rad, tilt_rad)
        _, Cw, B = self._basis()
        T = (trig @ Cw).reshape(4, 4)
        om_q = (trig[_PAN_TERMS] @ B).reshape(2, 2, 3)
        return T, om_q[0], om_q[1]

    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The scalar pose as a bilinear form, cached while the model's numbers stay the same.

        Each revolute factor ``exp([S] θ) = E0 + cos θ Ec + sin θ Es`` (Rodrigues: R = I + s K +
        (1 - c) K², translation (I - R) q), so the pose is ``(1, c1, s1) ⊗ (1, c2, s2)`` times nine
        fixed 4x4 matrices: one small product per pose instead of two Rodrigues matrices and
        their composition (the tracker evaluates poses a dozen times per stereo frame). Returns
        the (9, 16) bases of T_gimbal_cam and T_world_cam and the (3, 12) basis of the
        axes of :meth:`pose_and_axes` in (1, c1, s1)."""
        pan, tilt = self.pan, self.tilt
        key = tuple(np.asarray(v, float).tobytes() for v in (pan.omega, pan.q_m, tilt.omega, tilt.q_m,
                                                               self.M_gimbal_cam, self.T_world_gimbal))
        cached = self.__dict__.get("_pose_basis")
        if cached is not None and cached[0] == key:
            return cached[1]
        E1, E2 = _revolute_terms(pan.omega, pan.q_m), _revolute_terms(tilt.omega, tilt.q_m)
        Cg = np.stack([a @ b @ self.M_gimbal_cam for a in E1 for b in E2]).reshape(9, 16)
        Cw = np.stack([self.T_world_gimbal @ a @ b @ self.M_gimbal_cam for a in E1 for b in E2]).reshape(9, 16)
        R_wg, t_wg = self.T_world_gimbal[:3, :3], self.T_world_gimbal[:3, 3]
        w1, q1 = R_wg @ _unit(pan.omega), R_wg @ pan.q_m + t_wg
        q2h = np.r_[tilt.q_m, 1.0]
        rows = []
        for k, a in enumerate(E1):  # the constant term carries the pan axis and the world offset
            w2, q2 = R_wg @ (a[:3, :3] @ _unit(tilt.omega)), (self.T_world_gimbal @ a @ q2h)[:3]
            rows.append(np.r_[w1 if k == 0 else np.zeros(3), w2, q1 if k == 0 else np.zeros(3), q2])
        basis = (Cg, Cw, np.stack(rows))
        self.__dict__["_pose_basis"] = (key, basis)
        return basis

    def angles_from_ticks(self, pan_ticks, tilt_ticks) -> tuple[np.ndarray, np.ndarray]:
        return self.pan.ticks_to_rad(pan_ticks), self.tilt.ticks_to_rad(tilt_ticks)


def rotation_about(omega: np.ndarray, theta_rad: float) -> np.ndarray:
    """(3, 3) Rodrigues rotation about the axis ``omega`` (normalised here) by a scalar angle [rad]."""
    x, y, z = (float(v) for v in omega)
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    C = 1.0 - c
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _revolute_terms(omega: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E0, Ec, Es), (4, 4) each, with ``exp([S] θ) = E0 + cos θ Ec + sin θ Es`` for the revolute
    axis through ``q`` along ``omega`` (normalised here)."""
    x, y, z = _unit(omega)
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    K2 = K @ K
    q = np.asarray(q, float)
    E0, Ec, Es = np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4))
    E0[:3, :3], E0[:3, 3], E0[3, 3] = np.eye(3) + K2, -K2 @ q, 1.0
    Ec[:3, :3], Ec[:3, 3] = -K2, K2 @ q
    Es[:3, :3], Es[:3, 3] = K, -K @ q
    return E0, Ec, Es


_PAN_TERMS = [0, 3, 6]  # (1, c1, s1) in :func:`_trig_outer`


def _trig_outer(pan_rad: float, tilt_rad: float) -> np.ndarray:
    """(1, c1, s1) ⊗ (1, c2, s2), (9,)."""
    c1, s1, c2, s2 = math.cos(pan_rad), math.sin(pan_rad), math.cos(tilt_rad), math.sin(tilt_rad)
    return np.array([1.0, c2, s2, c1, c1 * c2, c1 * s2, s1, s1 * c2, s1 * s2])
