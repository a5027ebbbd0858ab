"""Encoder readings polled from the start of a view's last move until its frame was exposed, and
the reading that gives the gimbal angle at the exposure.

At rest a DYNAMIXEL position controller does not sit still: it stops a tick or two off its goal
and hunts +-1 tick around that. Behind an external gear with play this matters twice:

- on a FREE axis (no load holding one flank) the output is pushed along by the horn and stays
  where the horn's farthest excursion in the direction of the last move left it (the play
  operator: moving back by less than the dead band does not move the output). Its angle is the
  EXTREME reading in the approach direction since the move began, not the present reading;
- on a PRELOADED axis (gravity holds the gear on one flank) the output follows the horn, so its
  angle is the reading AT the exposure, which may differ from the reading when the servo was
  judged still.

Neither can be seen from one reading; both follow from the readings polled over the move and
the rest before the exposure. Which axes are free is step 2's finding (``AxesResult.preloaded``).

An axis's extreme counts from the move that gave it its present goal (``since_ns``), not from
the view's last move: approached from one side, the axis whose stop needs no detour gets the
same goal again in the second move while the other axis comes back from its detour. A real
servo handed the same goal keeps holding, so its approach, the few ms on the goal and the rest
since then are all in the first move's reads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TickHistory:
    """Sync reads of a gimbal's two servos: ``t_ns`` (K,) read times, ``ticks`` (K, 2) pan, tilt."""

    t_ns: np.ndarray
    ticks: np.ndarray
    goal: tuple | None = None  # (pan, tilt) Goal Position of the move
    #: (pan, tilt) read time from which each axis's extreme counts: the start of the move that set
    #: its present goal (None: the first read, i.e. both goals set by the view's last move)
    since_ns: tuple | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_ns", np.asarray(self.t_ns, np.int64).reshape(-1))
        object.__setattr__(self, "ticks", np.asarray(self.ticks, float).reshape(-1, 2))
        if len(self.t_ns) != len(self.ticks):
            raise ValueError(f"{len(self.t_ns)} read times but {len(self.ticks)} readings")

    def _upto(self, t_ns: int) -> int:
        """Number of reads at or before ``t_ns`` (at least one: the first read is the move's)."""
        return max(1, int(np.searchsorted(self.t_ns, int(t_ns), side="right")))

    def _first(self, axis: int, k: int) -> int:
        """Index of the first of the ``k`` reads that count for ``axis`` (from its ``since_ns``)."""
        if self.since_ns is None:
            return 0
        return min(int(np.searchsorted(self.t_ns, int(self.since_ns[axis]), side="left")), k - 1)

    def at(self, t_ns: int) -> np.ndarray:
        """(pan, tilt) of the last read at or before ``t_ns``."""
        return self.ticks[self._upto(t_ns) - 1].copy()

    def extreme(self, t_ns: int, approach: tuple[int, int], goal=None) -> np.ndarray:
        """(pan, tilt): per axis the largest (approach +1) or smallest (-1) reading from
        ``since_ns`` up to ``t_ns``; the reading at ``t_ns`` where the approach is unknown (0).

        ``goal`` (pan, tilt): the move's Goal Position. The servo's profile ends on it and the
        static error of the controller follows, so a reading that came within a tick of the goal
        has been on it, if only for the few ms before the static error set in, which a poll
        on a loaded host can miss."""
        k = self._upto(t_ns)
        out = self.ticks[k - 1].copy()
        for a in range(2):
            if approach[a] == 0:
                continue
            col = self.ticks[self._first(a, k):k, a]
            cand = list(col)
            if goal is not None and np.min(np.abs(col - goal[a])) <= 1:
                cand.append(float(goal[a]))
            out[a] = max(cand) if approach[a] > 0 else min(cand)
        return out

    def reversal(self, t_ns: int, approach: tuple[int, int]) -> np.ndarray:
        """(pan, tilt): per axis how far [ticks] the reading went back against ``approach`` after its
        extreme in that direction, from ``since_ns`` (the axis's own approach, as :meth:`extreme`)
        up to ``t_ns`` (0 where the approach is unknown).

        Hunting at rest backs off a tick or two; a larger reversal (the move re-sent a goal the
        servo had overshot, and its new static error lies on the other side) may have carried a
        free axis's output back across its dead band, and then neither flank is known."""
        k = self._upto(t_ns)
        out = np.zeros(2)
        for a in range(2):
            if approach[a] == 0:
                continue
            col = self.ticks[self._first(a, k):k, a] * approach[a]  # the approach direction as +
            out[a] = float(np.max(np.maximum.accumulate(col) - col))
        return out

    def effective(self, t_ns: int, approach: tuple[int, int], free: tuple[bool, bool], goal=None) -> np.ndarray:
        """The readings that give each axis's angle at ``t_ns``: the extreme on a free axis, the
        present reading on a preloaded one."""
        ext, now = self.extreme(t_ns, approach, goal), self.at(t_ns)
        return np.where(np.asarray(free, bool), ext, now)


def with_effective_ticks(view, free: tuple[bool, bool], offset_ns: int = 0):
    """A copy of a view (any dataclass with ``pan_ticks``, ``tilt_ticks``, ``approach``, ``t_ns``
    and ``history``) whose readings are the effective ones at its exposure: ``t_ns`` (the frame's
    stamp) minus the camera's stamp offset ``offset_ns``. Views without a history are returned
    unchanged."""
    h = getattr(view, "history", None)
    if h is None or len(h.t_ns) == 0:
        return view
    p, t = h.effective(int(view.t_ns) - int(offset_ns), tuple(view.approach), free, h.goal)
    return dataclasses.replace(view, pan_ticks=float(p), tilt_ticks=float(t))
