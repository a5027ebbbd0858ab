"""The dead band of a gravity-loaded tilt from the step where its load changes flank (synthetic
rotations), and the capture's read timing on simulated time."""

import numpy as np

from calibration.balance import find_flank_change
from calibration.capture import Capturer

TPD = 4096 * 3 / 360.0  # ticks per degree at the axis (3:1)


def _sweep(step_deg: float, change_deg: float | None, rng, noise_deg=0.003):
    """Rotations of a tilt sweep -48..+70 deg seen on three boards (unknown constant each), with
    the periodic error of the horn and a flank step past ``change_deg``."""
    deg = np.repeat(np.linspace(-48, 70, 31), 2)
    x = 1200 + deg * TPD
    boards = np.where(deg < -18, "low", np.where(deg < 45, "mid", "high"))
    const = {"low": 0.3, "mid": -0.1, "high": 0.7}
    w = 2 * np.pi * x / 4096
    ang = np.radians(deg + 0.03 * np.sin(w + 0.4) + 0.01 * np.cos(2 * w)) + np.array([np.radians(const[b]) for b in boards])
    if change_deg is not None:
        ang -= np.radians(step_deg) * (deg > change_deg)
    return ang + np.radians(rng.normal(0, noise_deg, len(ang))), x, boards


def test_flank_change_gives_the_dead_band_and_its_place():
    rng = np.random.default_rng(3)
    ang, x, boards = _sweep(0.15, 52.0, rng)
    fc = find_flank_change(ang, x, boards, home_ticks=1200.0, ticks_per_deg=TPD)
    assert fc is not None
    assert fc.home_below
    assert abs((fc.ticks - 1200) / TPD - 52.0) < 4.0  # between the stops around it
    assert abs(abs(np.degrees(fc.step_rad)) - 0.15) < 0.01  # the target for every backlash
    assert abs(abs(np.degrees(fc.step_rad)) - 0.15) < 4 * np.degrees(fc.sigma_rad)
    assert fc.rms_rad < 0.5 * fc.rms_without_rad


def test_no_flank_change_when_the_sweep_stays_on_one_side():
    rng = np.random.default_rng(5)
    ang, x, boards = _sweep(0.0, None, rng)
    assert find_flank_change(ang, x, boards, home_ticks=1200.0, ticks_per_deg=TPD) is None


class _Clock:
    def __init__(self):
        self.t = 0.0

    def monotonic(self):
        return self.t

    def monotonic_ns(self):
        return int(round(self.t * 1e9))

    def sleep(self, s):
        self.t += s


class _Bus:
    def __init__(self, clock):
        self.clock, self.read_at = clock, []

    def sync_read_state(self, ids):
        from types import SimpleNamespace

        self.read_at.append(self.clock.monotonic_ns())
        return SimpleNamespace(positions={i: 0 for i in ids}, velocities={i: 0 for i in ids})


def test_a_read_on_simulated_time_holds_its_positions_at_its_middle():
    clk = _Clock()
    bus = _Bus(clk)
    cap = Capturer(bus, timebase=clk, poll_cost_s=1e-3)
    cap._poll([1, 2])
    assert cap._hist[0][-1] == bus.read_at[-1]  # the time kept for the reading is when it was latched
