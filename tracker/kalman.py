"""Kalman filter of the crane-tip position (filterpy), with an innovation gate and bridging.

State, world frame, SI units: constant velocity ``[p (3), v (3)]`` or constant acceleration
``[p (3), v (3), a (3)]``. Process noise is the discrete piecewise white-noise model
(filterpy's ``Q_discrete_white_noise``) with the assumed maximum acceleration of the tip as its
standard deviation (CV: white acceleration; CA: piecewise-constant acceleration increments of
that size per step): the crane's boom is
hydraulic and heavy, so its accelerations are bounded, and a filter tuned to that bound lags
little while still smoothing the millimetre noise of triangulation.

Measurements are gated on the squared Mahalanobis distance of the innovation
(``y^T S^-1 y``, chi-square with 3 degrees of freedom): a mismatched marker or a bad
triangulation is rejected instead of dragging the estimate. When no measurement arrives (board
occluded, one camera lost) the filter only predicts; its covariance grows, so the gate widens
and the regions of interest grow with it, until ``max_bridge_s`` without a measurement declares
the track lost and the next measurement starts a new one.

The published estimate must not be worse than the raw triangulation it filters. A filter tuned
to an acceleration bound lags whenever the crane accelerates harder (a hydraulic valve opened
fast, a stop): its innovations then grow beyond what its covariance predicts. With
``adaptive`` the process noise is scaled by a running mean of the normalised innovation
squared (NIS / 3, expected 1 for a consistent filter; exponential forgetting, never below 1),
so a manoeuvre widens the filter at once and quiet motion keeps the smoothing (the
innovation-based adaptive estimation of Mehra 1972, in its simplest scalar form). Both the raw
and the filtered tip are published (``StereoResult.tip_world_m`` / ``tip_filtered_world_m``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

MODELS = ("cv", "ca")


@dataclass(frozen=True)
class FilterOutput:
    """Result of one :meth:`TipKalman.step`.

    Attributes
    ----------
    t_ns : time of the estimate [ns].
    position_m, velocity_m_s : (3,) filtered state, world frame; None if the filter has no track.
    cov_position_m2 : (3, 3) covariance of the position [m^2]; None without a track.
    accepted : the measurement was used.
    gated : a measurement was given and rejected by the innovation gate.
    mahalanobis2 : squared Mahalanobis distance of the innovation (NaN without measurement).
    initialised : this step started a new track from the measurement.
    """

    t_ns: int
    position_m: np.ndarray | None
    velocity_m_s: np.ndarray | None
    cov_position_m2: np.ndarray | None
    accepted: bool = False
    gated: bool = False
    mahalanobis2: float = float("nan")
    initialised: bool = False


def _per_axis(blk, order: int) -> np.ndarray:
    """The (3 order, 3 order) matrix with the (order, order) block ``blk`` (row-major values) on
    every axis: ``np.kron(blk, np.eye(3))`` for the state [x y z x' y' z' ...]."""
    M = np.zeros((3 * order, 3 * order))
    r, c = _AXIS_INDEX[order]
    M[r, c] = np.repeat(np.asarray(blk, float), 3)
    return M


#: row and column indices of each block entry on each axis, block entries in row-major order
_AXIS_INDEX = {k: (np.array([3 * a + i for a in range(k) for b in range(k) for i in range(3)]),
                   np.array([3 * b + i for a in range(k) for b in range(k) for i in range(3)])) for k in (2, 3)}


class TipKalman:
    """Tip tracker on :class:`filterpy.kalman.KalmanFilter` with variable time steps.

    Parameters
    ----------
    model : "cv" (constant velocity, 6 states) or "ca" (constant acceleration, 9 states).
    max_accel_m_s2 : assumed maximum acceleration of the tip [m/s^2] (process noise scale).
    meas_sigma_m : standard deviation of one tip measurement per axis [m].
    gate_probability : the gate keeps this fraction of good measurements (chi-square, 3 dof).
    max_bridge_s : longest prediction-only interval before the track is dropped [s].
    reinit_after_gated : this many consecutive gated measurements restart the track at the
        newest one (the target really moved, e.g. re-acquired after a long occlusion).
    init_velocity_sigma_m_s : prior standard deviation of the velocity of a new track [m/s].
    """

    def __init__(
        self,
        model: str = "cv",
        *,
        max_accel_m_s2: float = 3.0,
        meas_sigma_m: float = 0.002,
        gate_probability: float = 0.9999,
        max_bridge_s: float = 1.5,
        reinit_after_gated: int = 5,
        init_velocity_sigma_m_s: float = 2.0,
        adaptive: bool = True,
        nis_forgetting: float = 0.3,
        max_q_scale: float = 400.0,
    ):
        if model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {model!r}")
        if not max_accel_m_s2 > 0 or not meas_sigma_m > 0:
            raise ValueError("max_accel_m_s2 and meas_sigma_m must be positive")
        if not 0 < gate_probability < 1:
            raise ValueError(f"gate_probability must be in (0, 1), got {gate_probability}")
        self.model = model
        self.order = 2 if model == "cv" else 3
        self.n = 3 * self.order
        self.max_accel_m_s2 = float(max_accel_m_s2)
        self.meas_sigma_m = float(meas_sigma_m)
        self.gate_chi2 = float(chi2.ppf(gate_probability, 3))
        self.max_bridge_ns = int(max_bridge_s * 1e9)
        self.reinit_after_gated = int(reinit_after_gated)
        self.init_velocity_sigma_m_s = float(init_velocity_sigma_m_s)
        self.adaptive = bool(adaptive)
        self.nis_forgetting = float(nis_forgetting)
        self.max_q_scale = float(max_q_scale)
        self.q_scale = 1.0  # process-noise scale from the innovations (adaptive)
        self.kf = KalmanFilter(dim_x=self.n, dim_z=3)
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, self.n - 3))])
        self.kf.R = np.eye(3) * self.meas_sigma_m**2
        self.t_ns: int | None = None
        self.t_last_measurement_ns: int | None = None
        self.consecutive_gated = 0
        self.n_gated = 0
        self.n_tracks = 0

    # ------------------------------------------------------------------ model
    def _F(self, dt: float) -> np.ndarray:
        if self.order == 2:
            blk = (1.0, dt, 0.0, 1.0)
        else:
            blk = (1.0, dt, 0.5 * dt * dt, 0.0, 1.0, dt, 0.0, 0.0, 1.0)
        return _per_axis(blk, self.order)  # np.kron(blk, np.eye(3)), without kron's ~40 us

    def _Q(self, dt: float) -> np.ndarray:
        # filterpy's Q_discrete_white_noise(order, dt, var, block_size=3, order_by_dim=False), the
        # same terms, without its per-entry block assembly (called for every prediction)
        var = self.max_accel_m_s2**2 * self.q_scale
        if self.order == 2:
            q = (.25 * dt**4, .5 * dt**3, .5 * dt**3, dt**2)
        else:
            q = (.25 * dt**4, .5 * dt**3, .5 * dt**2, .5 * dt**3, dt**2, dt, .5 * dt**2, dt, 1)
        return _per_axis(np.array(q, float) * var, self.order)

    @property
    def has_track(self) -> bool:
        return self.t_ns is not None

    def reset(self) -> None:
        self.t_ns = None
        self.t_last_measurement_ns = None
        self.consecutive_gated = 0

    def _init(self, t_ns: int, z: np.ndarray, R: np.ndarray) -> None:
        x = np.zeros((self.n, 1))
        x[:3, 0] = z
        P = np.zeros((self.n, self.n))
        P[:3, :3] = R
        P[3:6, 3:6] = np.eye(3) * self.init_velocity_sigma_m_s**2
        if self.order == 3:
            P[6:9, 6:9] = np.eye(3) * (3 * self.max_accel_m_s2) ** 2
        self.kf.x = x
        self.kf.P = P
        self.t_ns = int(t_ns)
        self.t_last_measurement_ns = int(t_ns)
        self.consecutive_gated = 0
        self.q_scale = 1.0
        self.n_tracks += 1

    def _output(self, **kw) -> FilterOutput:
        if self.t_ns is None:
            return FilterOutput(t_ns=kw.pop("t_ns"), position_m=None, velocity_m_s=None, cov_position_m2=None, **kw)
        x = self.kf.x[:, 0]
        return FilterOutput(
            t_ns=self.t_ns,
            position_m=x[:3].copy(),
            velocity_m_s=x[3:6].copy(),
            cov_position_m2=self.kf.P[:3, :3].copy(),
            **{k: v for k, v in kw.items() if k != "t_ns"},
        )

    def _adapt(self, d2: float) -> None:
        if self.adaptive:
            a = self.nis_forgetting
            self.q_scale = float(np.clip((1 - a) * self.q_scale + a * d2 / 3.0, 1.0, self.max_q_scale))

    # ------------------------------------------------------------------ use
    def predict(self, t_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Predicted (position_m (3,), velocity_m_s (3,), cov_position_m2 (3, 3)) at ``t_ns``.

        Does not change the filter (used for regions of interest and control at any time, also
        slightly in the past). None without a track or beyond ``max_bridge_s``.
        """
        if self.t_ns is None or self.t_last_measurement_ns is None:
            return None
        if t_ns - self.t_last_measurement_ns > self.max_bridge_ns:
            return None
        dt = (t_ns - self.t_ns) * 1e-9
        F = self._F(dt)
        x = F @ self.kf.x[:, 0]
        P = F @ self.kf.P @ F.T + (self._Q(abs(dt)) if dt != 0 else 0.0)
        return x[:3], x[3:6], P[:3, :3]

    def step(self, t_ns: int, z_m: np.ndarray | None = None, R_m2: np.ndarray | None = None) -> FilterOutput:
        """Advance the filter to ``t_ns`` and fuse the measurement ``z_m`` (3,) if given.

        ``R_m2`` (3, 3) overrides the measurement covariance for this step. Measurements older
        than the filter's time are ignored (the loop processes pairs in time order).
        """
        t_ns = int(t_ns)
        R = self.kf.R if R_m2 is None else np.asarray(R_m2, dtype=float).reshape(3, 3)
        z = None if z_m is None else np.asarray(z_m, dtype=float).reshape(3)
        if z is not None and not np.all(np.isfinite(z)):
            z = None
        if self.t_ns is not None and self.t_last_measurement_ns is not None:
            if t_ns - self.t_last_measurement_ns > self.max_bridge_ns:
                self.reset()  # lost for too long: the prediction means nothing any more
        if self.t_ns is None:
            if z is None:
                return self._output(t_ns=t_ns)
            self._init(t_ns, z, R)
            return self._output(accepted=True, initialised=True)
        if t_ns < self.t_ns:
            return self._output(gated=z is not None)
        dt = (t_ns - self.t_ns) * 1e-9
        if dt > 0:
            self.kf.predict(F=self._F(dt), Q=self._Q(dt))
            self.t_ns = t_ns
        if z is None:
            return self._output()
        H = self.kf.H
        y = z - (H @ self.kf.x)[:, 0]
        S = H @ self.kf.P @ H.T + R
        d2 = float(y @ np.linalg.solve(S, y))
        if d2 > self.gate_chi2:
            # a manoeuvre beyond the bound also fails the gate: widen for the next one (an outlier's
            # influence is bounded by the cap); only accepted measurements move the state
            self._adapt(min(d2, 10 * self.gate_chi2))
            self.n_gated += 1
            self.consecutive_gated += 1
            if self.consecutive_gated >= self.reinit_after_gated:
                self._init(t_ns, z, R)
                return self._output(accepted=True, initialised=True, mahalanobis2=d2)
            return self._output(gated=True, mahalanobis2=d2)
        self.kf.update(z, R=R)
        self._adapt(d2)
        self.t_last_measurement_ns = t_ns
        self.consecutive_gated = 0
        return self._output(accepted=True, mahalanobis2=d2)


class TipTrack:
    """The loop's track of the tip, shared by its threads: the filter and the last board pose it
    accepted (the capture threads predict regions of interest from it while the processing
    thread fuses measurements). Thread-safe.

    Parameters
    ----------
    config : :class:`tracker.config.FilterConfig`.
    """

    def __init__(self, config) -> None:
        self.kalman = TipKalman(config.model, max_accel_m_s2=config.max_accel_m_s2, meas_sigma_m=config.meas_sigma_m,
                                gate_probability=config.gate_probability, max_bridge_s=config.max_bridge_s)
        self._lock = threading.RLock()
        self._T_world_board: np.ndarray | None = None
        self._tip_m: np.ndarray | None = None

    def predict(self, t_ns: int):
        """:meth:`TipKalman.predict` at ``t_ns``."""
        with self._lock:
            return self.kalman.predict(t_ns)

    def board_reference(self, t_ns: int):
        """(prediction at ``t_ns``, last accepted T_world_board, its tip) for a region of interest."""
        with self._lock:
            return self.kalman.predict(t_ns), self._T_world_board, self._tip_m

    def fuse(self, t_ns: int, tip_m, T_world_board, mono=None, mono_sigma_m: float | None = None) -> FilterOutput:
        """One filter step: the stereo tip (with its board pose), else the single-camera
        ``mono`` = (tip, T_world_board) with ``mono_sigma_m`` noise, else a prediction."""
        with self._lock:
            if tip_m is not None:
                out = self.kalman.step(t_ns, tip_m)
            elif mono is not None:
                out = self.kalman.step(t_ns, mono[0], R_m2=np.eye(3) * mono_sigma_m**2)
            else:
                out = self.kalman.step(t_ns, None)
            if tip_m is not None and out.accepted:
                self._T_world_board, self._tip_m = T_world_board, tip_m
            elif mono is not None and out.accepted:
                self._T_world_board, self._tip_m = mono[1], mono[0]
        return out
