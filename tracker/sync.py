"""Time synchronisation: the encoder history (angles at any exposure time) and stereo pairing.

The cameras and the servos are sampled by different clocks-of-events on the one monotonic clock
(README, Conventions): a frame carries its mid-exposure timestamp, an encoder sample the time the servo
read its position (the loop stamps the midpoint of the sync read's request and reply).
A camera pose for a frame is computed from the encoder angles *interpolated to that frame's
exposure time* (linear between the two bracketing samples: at >= 200 Hz the gimbal moves a few
milliradians between samples, and its acceleration is bounded, so the linear error is far below
a tick).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from tracker.types import EncoderSample


class EncoderHistory:
    """Thread-safe ring buffer of encoder samples with interpolation to a time.

    Parameters
    ----------
    gimbals : list of gimbal names, the keys of ``EncoderSample.angles_rad``.
    capacity : number of samples kept (2048 at 250 Hz is about 8 s).
    max_extrapolation_ns : how far past the newest sample :meth:`angles_at` may extrapolate
        (linear, with the last two samples' rate). Frames normally arrive *after* the encoder
        samples that bracket their exposure, so extrapolation is only a fallback.

    Notes
    -----
    Samples are stored twice (at ``i`` and ``i + capacity``) so the newest ``n`` samples are
    always one contiguous slice and ``np.searchsorted`` needs no copy.
    """

    def __init__(
        self,
        gimbals: list[str],
        capacity: int = 2048,
        max_extrapolation_ns: int = 30_000_000,
        max_gap_ns: int = 100_000_000,
        smoothing_window_ns: int = 0,
    ):
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2, got {capacity}")
        self.gimbals = list(gimbals)
        self.capacity = int(capacity)
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self.max_gap_ns = int(max_gap_ns)
        self.smoothing_window_ns = int(smoothing_window_ns)
        self._t = np.zeros(2 * capacity, dtype=np.int64)
        self._a = np.zeros((2 * capacity, len(self.gimbals), 2), dtype=float)
        self._head = 0  # next write index in [0, capacity)
        self._n = 0
        self._latest: EncoderSample | None = None
        self._lock = threading.Lock()
        self.out_of_order = 0

    def __len__(self) -> int:
        return self._n

    def append(self, sample: EncoderSample) -> None:
        """Add a sample; samples not newer than the newest are counted and ignored."""
        a = np.array([sample.angles_rad[g] for g in self.gimbals], dtype=float)
        with self._lock:
            if self._n and sample.t_ns <= self._t[(self._head - 1) % self.capacity]:
                self.out_of_order += 1
                return
            i = self._head
            self._t[i] = self._t[i + self.capacity] = sample.t_ns
            self._a[i] = self._a[i + self.capacity] = a
            self._head = (i + 1) % self.capacity
            self._n = min(self._n + 1, self.capacity)
            self._latest = sample

    def latest(self) -> EncoderSample | None:
        return self._latest

    def _window(self) -> tuple[np.ndarray, np.ndarray]:
        s = (self._head - self._n) % self.capacity
        return self._t[s : s + self._n], self._a[s : s + self._n]

    def span_ns(self) -> tuple[int, int] | None:
        """(oldest, newest) sample time [ns], or None when empty."""
        with self._lock:
            if not self._n:
                return None
            t, _ = self._window()
            return int(t[0]), int(t[-1])

    def angles_at(self, t_ns: int) -> dict[str, tuple[float, float]] | None:
        """Joint angles of every gimbal at time ``t_ns`` [ns] (interpolated or locally fitted).

        Returns None when ``t_ns`` is older than the history, or newer than the newest sample by
        more than ``max_extrapolation_ns``, or falls in a gap longer than ``max_gap_ns``, or the
        history has fewer than two samples.
        """
        with self._lock:
            if self._n < 2:
                return None
            t, a = self._window()
            k = int(np.searchsorted(t, t_ns, side="right"))
            if k == 0:
                if t_ns < t[0]:
                    return None
                k = 1
            if k >= self._n:
                if t_ns - t[-1] > self.max_extrapolation_ns:
                    return None
                k = self._n - 1
            t0, t1 = int(t[k - 1]), int(t[k])
            if t1 - t0 > self.max_gap_ns:
                return None
            ang = None
            if self.smoothing_window_ns > 0:
                ang = self._smoothed(t, a, k, t_ns)
            if ang is None:
                s = (t_ns - t0) / (t1 - t0)
                ang = a[k - 1] + s * (a[k] - a[k - 1])
        return {g: (float(ang[j, 0]), float(ang[j, 1])) for j, g in enumerate(self.gimbals)}

    def _smoothed(self, t: np.ndarray, a: np.ndarray, k: int, t_ns: int) -> np.ndarray | None:
        """Local quadratic least-squares fit of the samples within ``smoothing_window_ns`` of
        ``t_ns`` (both sides needed), evaluated at ``t_ns``; None if too few samples.

        The encoders are quantised (4096 ticks per motor turn: 0.5 mrad at the gimbal axis
        behind a 1:3 gear); while the axis moves the quantisation error changes from sample to
        sample, so a fit over a few samples recovers the angle to a fraction of a tick. A
        quadratic follows the servo's accelerations over the short window without bias.
        """
        w = self.smoothing_window_ns
        lo = int(np.searchsorted(t, t_ns - w, side="left"))
        hi = int(np.searchsorted(t, t_ns + w, side="right"))
        if k - lo < 2 or hi - k < 2 or hi - lo < 5:
            return None
        tt = t[lo:hi]
        if np.any(np.diff(tt) > self.max_gap_ns):
            return None
        x = (tt - t_ns) * 1e-9 / (w * 1e-9)  # scaled to [-1, 1]: a well-conditioned fit
        V = np.stack([np.ones_like(x), x, x * x], 1)
        y = a[lo:hi].reshape(hi - lo, -1)
        coef, *_ = np.linalg.lstsq(V, y, rcond=None)
        return coef[0].reshape(a.shape[1:])

    def velocity_at(self, t_ns: int, half_window_ns: int = 8_000_000) -> dict[str, tuple[float, float]] | None:
        """Joint angular velocities [rad/s] at ``t_ns``: central difference of the interpolated
        angles over ±``half_window_ns`` (None where the angles are unknown)."""
        a0 = self.angles_at(t_ns - half_window_ns)
        a1 = self.angles_at(t_ns + half_window_ns)
        if a0 is None or a1 is None:
            return None
        k = 1.0 / (2 * half_window_ns * 1e-9)
        return {g: ((a1[g][0] - a0[g][0]) * k, (a1[g][1] - a0[g][1]) * k) for g in self.gimbals}

    def rate_hz(self, window_s: float = 1.0) -> float:
        """Sample rate over the newest ``window_s`` seconds of history [Hz] (0 if unknown)."""
        with self._lock:
            if self._n < 2:
                return 0.0
            t, _ = self._window()
            t_lo = t[-1] - int(window_s * 1e9)
            k = int(np.searchsorted(t, t_lo, side="left"))
            n = self._n - k
            if n < 2:
                return 0.0
            return (n - 1) / ((t[-1] - t[k]) * 1e-9)

    def largest_gap_ns(self) -> int:
        """Largest interval between consecutive samples in the history [ns]."""
        with self._lock:
            if self._n < 2:
                return 0
            t, _ = self._window()
            return int(np.diff(t).max())


def group_tolerance_ns(frame_period_s: float, n_cameras: int) -> int:
    """Largest exposure spread of a group of free-running cameras: the nearest frames of N
    cameras at one rate span at most (N - 1) / N of a period (half a period for a pair); the
    exposures are motion-compensated to the group's time."""
    return int(frame_period_s * 1e9 * (n_cameras - 1) / n_cameras)


@dataclass(frozen=True)
class PairingStats:
    paired: int
    unpaired: int


class FramePairer:
    """Pair the frames of two (or group those of N) cameras by exposure timestamp.

    Frames of each camera arrive in time order. The oldest pending frames of the cameras are
    compared: all within ``tolerance_ns`` of the newest of them, they form a pair (group);
    otherwise the older ones can never be matched (a partner would have to be older than a frame
    already received) and are dropped.

    Parameters
    ----------
    cameras : the camera names (two or more).
    tolerance_ns : largest exposure-time difference of a pair; half a frame period is natural.
    max_pending : frames kept per camera while waiting for a partner (oldest dropped first).
    """

    def __init__(self, cameras: list[str], tolerance_ns: int, max_pending: int = 4):
        if len(cameras) < 2:
            raise ValueError(f"FramePairer groups two or more cameras, got {cameras}")
        if tolerance_ns <= 0:
            raise ValueError(f"tolerance_ns must be positive, got {tolerance_ns}")
        self.cameras = list(cameras)
        self.tolerance_ns = int(tolerance_ns)
        self._pending = {c: deque() for c in self.cameras}
        self.max_pending = int(max_pending)
        self.paired = 0
        self.unpaired = 0

    def push(self, frame) -> list[tuple]:
        """Add one frame (anything with ``.camera`` and ``.t_exposure_ns``).

        Returns the completed pairs, each a tuple ordered like ``cameras``.
        """
        q = self._pending.get(frame.camera)
        if q is None:
            raise ValueError(f"frame from unknown camera {frame.camera!r}; expected one of {self.cameras}")
        if q and frame.t_exposure_ns <= q[-1].t_exposure_ns:
            self.unpaired += 1  # out of order or duplicate: cannot be paired consistently
            return []
        q.append(frame)
        while len(q) > self.max_pending:
            q.popleft()
            self.unpaired += 1
        out = []
        qs = [self._pending[c] for c in self.cameras]
        while all(qs):
            newest = max(q[0].t_exposure_ns for q in qs)
            # a head older than the newest head by more than the tolerance can never be matched
            # (its partner would have to be older than a frame already received): drop it
            late = [q for q in qs if newest - q[0].t_exposure_ns > self.tolerance_ns]
            if not late:
                # with tolerance <= half a period at most one frame per camera qualifies: group now
                out.append(tuple(q.popleft() for q in qs))
                self.paired += 1
                continue
            for q in late:
                q.popleft()
                self.unpaired += 1
        return out

    @property
    def stats(self) -> PairingStats:
        return PairingStats(self.paired, self.unpaired)


def stamp_offsets_ns(rig, cameras) -> dict[str, int]:
    """{camera: stamp minus true mid-exposure [ns]} from the rig file's ``camera_time_offsets``
    (calibration's estimate from motion, :mod:`calibration.time_offset`); 0 for cameras without one."""
    offs = getattr(rig, "camera_time_offsets", None) or {}
    return {c: int(round(float(offs[c]["offset_s"]) * 1e9)) for c in cameras if c in offs}
