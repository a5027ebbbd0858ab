"""The capture's encoder history of a view approached from one side (synthetic servos): the
axis whose stop needs no detour is handed the goal it already holds while the other axis comes
back from its detour; a servo that keeps holding (as a real one does) left its approach in the
first move's reads, which the free axis's extreme must still see."""

from types import SimpleNamespace

import numpy as np
import pytest
from calib_synth import ManualClock

from calibration.capture import Capturer

HALF = 3.0  # half the dead band of the gear behind each horn [ticks]


class _HoldingBus:
    """Servos that run to a NEW goal in 4-tick steps (one per read), are on it for one read, then
    stop a static error off it (per move, from ``settles``); the same goal again changes nothing.
    Each horn drives a free gear output (play operator, dead band 2 * HALF)."""

    def __init__(self, start: dict, settles):
        self.horn = {i: float(t) for i, t in start.items()}
        self.goal = dict(start)
        self.target = {i: float(t) for i, t in start.items()}
        self.pending: dict[int, float] = {}
        self.out = {i: t - HALF for i, t in self.horn.items()}
        self.settles = iter(settles)

    def sync_read_state(self, ids):
        for i in self.horn:
            if self.horn[i] == self.target[i] and i in self.pending:
                self.target[i] += self.pending.pop(i)  # the static error sets in after the goal
            self.horn[i] += float(np.clip(self.target[i] - self.horn[i], -4, 4))
            self.out[i] = float(np.clip(self.out[i], self.horn[i] - HALF, self.horn[i] + HALF))
        moving = {i: int(self.horn[i] != self.target[i] or i in self.pending) for i in ids}
        return SimpleNamespace(positions={i: int(self.horn[i]) for i in ids}, velocities=moving)

    def sync_write_goal_positions(self, goals):
        for i, g in goals.items():
            if g != self.goal[i]:
                self.goal[i], self.target[i] = g, float(g)
                self.pending[i] = float(next(self.settles))


@pytest.mark.parametrize("approach", [1, -1])
def test_free_axis_extreme_keeps_the_approach_of_a_goal_handed_again(approach):
    pan, tilt = 1, 2
    # static errors against the approach by 2-3 ticks: readings that never come within a tick of
    # the goal again after the detour of the other axis
    settles = [-approach * s for s in (2, 0, 3, 1, 2, 3, 0, 2)] * 20
    bus = _HoldingBus({pan: 1000, tilt: 5000}, settles)
    cap = Capturer(bus, timebase=ManualClock(1.0), poll_cost_s=1e-3, approach_margin_deg=1.0)
    tpd = {pan: 30.0, tilt: 30.0}
    cap.move({pan: 1000 - approach * 200, tilt: 5000})
    errs = []
    for k in range(8):
        goals = {pan: 1000 - approach * 200 + approach * 50 * (k + 1), tilt: 5000}  # the pan sweep
        cap.move_from_side(goals, {pan: approach, tilt: approach}, tpd)
        h = cap.history(pan, tilt)
        eff = h.effective(cap.now_ns(), (approach, approach), (True, True), h.goal)
        errs.append([eff[0] - approach * HALF - bus.out[pan], eff[1] - approach * HALF - bus.out[tilt]])
    # the tilt came back from its detour every time, the pan's goal needed none
    assert np.abs(errs).max() < 1e-9, errs


def test_history_of_a_view_still_starts_where_every_goal_changed():
    bus = _HoldingBus({1: 0, 2: 0}, [0] * 50)
    cap = Capturer(bus, timebase=ManualClock(1.0), poll_cost_s=1e-3)
    cap.move({1: 100, 2: 40})
    cap.move({1: 100, 2: 80})  # the pan's reads of its approach stay, the tilt's start here
    h = cap.history(1, 2)
    assert h.ticks[0, 0] == 0 and h.since_ns[0] <= h.t_ns[0] < h.since_ns[1]
    assert h.extreme(int(h.t_ns[-1]), (1, -1))[1] == 40  # the tilt's extreme: from its own move only
    cap.move({1: 60, 2: 20})  # both new: the older reads go
    h = cap.history(1, 2)
    assert h.ticks[0].tolist() == [100, 80] and h.since_ns[0] == h.since_ns[1] <= h.t_ns[0]
