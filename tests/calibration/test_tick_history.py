"""Effective encoder readings of a view: the play operator of a free axis against the hunting of
a position controller at rest (synthetic histories)."""

import numpy as np

from calibration.axes import PatternView
from calibration.tick_history import TickHistory, with_effective_ticks


def _play(horn, half):
    """The gear output (in horn ticks) of a dead band 2 * half driven by ``horn`` (a free axis)."""
    out = horn[0] - half
    res = []
    for h in horn:
        out = min(max(out, h - half), h + half)
        res.append(out)
    return np.array(res)


def test_free_axis_angle_is_the_extreme_reading_not_the_last_one():
    rng = np.random.default_rng(3)
    half = 2.5
    for approach in (1, -1):
        for _ in range(20):
            goal = 1000
            move = np.linspace(goal - approach * 40, goal, 30)  # final approach
            settle = rng.integers(-2, 3)
            rest = goal + settle + rng.integers(-1, 2, size=25)  # hunting at rest
            horn = np.concatenate([move, rest]).astype(float)
            out = _play(np.concatenate([[goal - approach * 60.0], horn]), half)[1:]
            t = np.arange(len(horn)) * 5_000_000
            h = TickHistory(t, np.stack([horn, np.zeros_like(horn)], 1))
            t_exp = t[-3]
            true_out = out[-3]
            eff = h.effective(t_exp, (approach, 0), (True, False))[0]
            # the output sits half the dead band behind the extreme, whatever the hunting did
            assert abs((eff - approach * half) - true_out) < 1e-9
    # the last reading would be wrong by the settle + hunting often enough to matter
    errs = []
    for _ in range(50):
        rest = 1000 + rng.integers(-2, 3) + rng.integers(-1, 2, size=10)
        horn = np.concatenate([np.linspace(960, 1000, 10), rest]).astype(float)
        out = _play(np.concatenate([[900.0], horn]), half)[1:]
        errs.append(horn[-1] - half - out[-1])
    assert np.std(errs) > 0.5


def test_preloaded_axis_uses_the_reading_at_the_exposure():
    t = np.array([0, 10, 20, 30, 40]) * 1_000_000
    tk = np.array([[5, 100], [6, 101], [6, 102], [6, 101], [6, 100]], float)
    h = TickHistory(t, tk)
    assert h.at(25_000_000).tolist() == [6, 102]
    assert h.effective(25_000_000, (1, 1), (True, False)).tolist() == [6, 102]
    assert h.effective(35_000_000, (1, 1), (False, True)).tolist() == [6, 102]
    assert h.effective(35_000_000, (1, -1), (True, True)).tolist() == [6, 100]
    v = PatternView(0.0, 0.0, np.zeros(0), np.zeros((0, 4, 2)), approach=(1, 1), t_ns=45_000_000, history=h)
    # the stamp is 10 ms late on the exposure: the reading then was 102, not the last 100
    w = with_effective_ticks(v, (False, False), offset_ns=10_000_000)
    assert (w.pan_ticks, w.tilt_ticks) == (6.0, 101.0)
    w = with_effective_ticks(v, (False, False), offset_ns=20_000_000)
    assert (w.pan_ticks, w.tilt_ticks) == (6.0, 102.0)


def test_goal_counts_once_the_reading_came_within_a_tick_of_it():
    """The profile ends on the Goal Position before the static error sets in; a sparse poll may
    miss those few ms. A servo that stopped short by more than a tick never was on the goal."""
    t = np.arange(6) * 40_000_000
    missed = TickHistory(t, np.array([[960, 5], [990, 5], [999, 5], [999, 5], [999, 5], [999, 5]], float), goal=(1000, 5))
    assert missed.extreme(t[-1], (1, 0), missed.goal)[0] == 1000
    assert missed.extreme(t[-1], (1, 0))[0] == 999  # without the goal
    short = TickHistory(t, np.array([[960, 5], [990, 5], [997, 5], [998, 5], [998, 5], [998, 5]], float), goal=(1000, 5))
    assert short.extreme(t[-1], (1, 0), short.goal)[0] == 998
    back = TickHistory(t, np.array([[1040, 5], [1010, 5], [1001, 5], [1001, 5], [1001, 5], [1001, 5]], float), goal=(1000, 5))
    assert back.extreme(t[-1], (-1, 0), back.goal)[0] == 1000
    v = PatternView(0.0, 0.0, np.zeros(0), np.zeros((0, 4, 2)), approach=(-1, 1), t_ns=int(t[-1]), history=back)
    assert with_effective_ticks(v, (True, False)).pan_ticks == 1000.0


def test_reversal_after_the_extreme_and_the_views_it_leaves_out():
    import dataclasses

    from calibration.axes import PatternView, drop_reversed

    t = np.arange(6, dtype=np.int64) * 5_000_000
    # pan arrived from above (approach -1) and rests at -4343, the re-sent goal -4340 carries it
    # back up by 5 ticks; the tilt hunts by one tick
    h = TickHistory(t, [[-4343, 1190], [-4343, 1210], [-4341, 1224], [-4338, 1225], [-4338, 1224], [-4339, 1225]])
    r = h.reversal(int(t[-1]), (-1, 1))
    assert r.tolist() == [5.0, 1.0]
    assert h.reversal(int(t[2]), (-1, 1)).tolist() == [2.0, 0.0]  # only the reads up to then
    assert h.reversal(int(t[-1]), (0, 1)).tolist() == [0.0, 1.0]
    v = PatternView(-4338.0, 1225.0, np.zeros(0, int), np.zeros((0, 4, 2)), "pan", "p", (-1, 1), int(t[-1]), h)
    ok = dataclasses.replace(v, approach=(1, 1))  # the same readings approached from below: no reversal
    assert drop_reversed([v, ok], (True, False)) == [ok]
    assert drop_reversed([v, ok], (False, False)) == [v, ok]  # a preloaded axis's output follows the horn


def test_reversal_counts_from_each_axis_own_approach():
    """An axis that came back from a detour (pan: down to -100, then up to its stop) has not
    reversed; only its reads since its own move began (``since_ns``) count, as for the extreme."""
    t = np.arange(6, dtype=np.int64) * 5_000_000
    ticks = [[0, 500], [-100, 502], [-60, 503], [-20, 503], [-3, 503], [-3, 503]]
    h = TickHistory(t, ticks, since_ns=(int(t[1]), int(t[0])))
    assert h.reversal(int(t[-1]), (1, 1)).tolist() == [0.0, 0.0]
    assert TickHistory(t, ticks).reversal(int(t[-1]), (1, 1)).tolist() == [100.0, 0.0]  # from the first read
    assert h.extreme(int(t[-1]), (1, 1)).tolist() == [-3.0, 503.0]
