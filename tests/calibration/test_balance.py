"""The flank-change search of a gravity-loaded tilt (its candidates and the flank of each view;
the search itself on synthetic views: test_wide_step2.py), and the capture's read timing on
simulated time."""

import numpy as np
from calib_synth import ManualClock

from calibration.axes import PatternView
from calibration.balance import candidates, remap
from calibration.capture import Capturer


def _view(tilt_ticks: float, board: str, approach=(1, 1)):
    return PatternView(0.0, tilt_ticks, np.zeros(0, int), np.zeros((0, 4, 2)), "tilt", board, approach)


def test_flank_change_candidates_need_a_board_on_both_sides():
    # board "a" sees 0..30, board "b" 40..70: between them no board sees both sides
    vs = [_view(t, "a") for t in (0, 10, 20, 30)] + [_view(t, "b") for t in (40, 50, 60, 70)]
    assert candidates(vs) == [15.0, 55.0]  # two views of one board on each side at least
    vs += [_view(40, "a"), _view(50, "a")]  # "a" seen further up: 25 and 35 are now seen from both sides
    assert candidates(vs) == [15.0, 25.0, 35.0, 55.0]
    assert candidates(vs, ["b"]) == [55.0]


def test_remap_puts_home_side_on_flank_0_and_the_far_side_on_2():
    vs = [_view(t, "a", (1, d)) for t in (0, 10, 20, 30) for d in (1, -1)]
    out = remap(vs, 15.0, home_below=True)
    assert [v.approach for v in out] == [(1, 0)] * 4 + [(1, 2)] * 4
    assert [v.approach for v in remap(vs, 15.0, home_below=False)] == [(1, 2)] * 4 + [(1, 0)] * 4


class _Bus:
    def __init__(self, clock):
        self.clock, self.read_at = clock, []

    def sync_read_state(self, ids):
        from types import SimpleNamespace

        self.read_at.append(self.clock.monotonic_ns())
        return SimpleNamespace(positions={i: 0 for i in ids}, velocities={i: 0 for i in ids})


def test_a_read_on_simulated_time_holds_its_positions_at_its_middle():
    clk = ManualClock()
    bus = _Bus(clk)
    cap = Capturer(bus, timebase=clk, poll_cost_s=1e-3)
    cap._poll([1, 2])
    assert cap._hist[0][-1] == bus.read_at[-1]  # the time kept for the reading is when it was latched


def test_step4_triangulation_applies_the_tilt_dead_band_past_the_flank_change():
    import calib_synth as cs

    from calibration.balance import FlankChange
    from calibration.crane import StereoTipObservation, triangulate_tip

    cam = cs.camera()
    gims = [cs.gimbal_in_world([-1.5, -5.0, 1.2], 15.0), cs.gimbal_in_world([1.5, -5.0, 1.2], -15.0)]
    X = np.array([0.3, 1.0, 4.0])  # high up: both cameras tilted well past home
    step = np.radians(0.15)
    obs_ticks, uv = [], []
    for g in gims:
        p, t = cs.aim_ticks(g, X)
        th_p, th_t = g.angles_from_ticks(p, t)
        T = g.T_world_cam(th_p, th_t - step)  # past the change: one dead band off the reading's angle
        pc = np.linalg.inv(T) @ np.append(X, 1.0)
        obs_ticks.append((p, t))
        uv.append(cam.project(pc[None, :3])[0])
    o = [StereoTipObservation(uv[0], uv[1], obs_ticks[0], obs_ticks[1])]
    # the change below the readings, home below it: these views are past
    fcs = [FlankChange(g.tilt.zero_ticks + 200 * g.tilt.sign, bool(g.tilt.sign > 0), step, 1e-5, 0.0, 1.0) for g in gims]
    assert all((t > fc.ticks) == fc.home_below for (_, t), fc in zip(obs_ticks, fcs, strict=True))
    with_flank, _ = triangulate_tip([cam, cam], gims, o, tilt_flank=fcs)
    without, _ = triangulate_tip([cam, cam], gims, o)
    assert np.linalg.norm(with_flank[0] - X) < 1e-6
    assert np.linalg.norm(without[0] - X) > 5e-3  # 0.15 deg at ~9 m: ~2 cm
