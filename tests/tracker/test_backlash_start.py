"""The loop's backlash (play) model must start where the move before the loop left the gears.

Regression: the length-bar experiment aims the gimbals before each measurement, then starts a
new loop; its play model started centred, so every still axis was off by half its backlash
(0.015 deg), which at +-80 deg observation angle is -2.4 to -5 mm of bar length.
"""

from __future__ import annotations

import math
import struct
import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # loop_fakes, whatever the import mode

from loop_fakes import FakeDetector, build  # noqa: E402

from hardware.sim.servo_model import SimServo  # noqa: E402
from tracker.loop import Tracker, TrackerConfig  # noqa: E402

BACKLASH_RAD = math.radians(0.03)


def _moved_servo(servo_id: int, start_ticks: int, goal_ticks: int) -> tuple[SimServo, int]:
    """A simulated servo (with backlash) after a profile move start -> goal; returns it and 'now'."""
    now = [0]
    s = SimServo(servo_id, backlash_rad=BACKLASH_RAD, initial_position_ticks=start_ticks, clock=lambda: now[0])
    f = s._fields
    assert s.write(f["Operating Mode"].address, bytes([4])) == 0
    assert s.write(f["Torque Enable"].address, bytes([1])) == 0
    assert s.write(f["Goal Position"].address, struct.pack("<i", goal_ticks)) == 0
    now[0] += int(5e9)
    assert s.present_position() == goal_ticks
    return s, now[0]


@pytest.mark.parametrize("axis_sign", [1, -1])
@pytest.mark.parametrize("move_ticks", [40, -40])
def test_play_model_starts_at_the_edge_the_aiming_move_left(axis_sign, move_ticks):
    rig, board, _scene, _servos, bus, cams = build(seed=0)
    g = next(iter(rig.gimbals))
    axis = replace(rig.gimbals[g].pan, sign=axis_sign)
    rig.gimbals[g] = replace(rig.gimbals[g], pan=axis)
    sid = axis.servo_id
    servo, now = _moved_servo(sid, 2000, 2000 + move_ticks)
    theta = float(axis.ticks_to_rad(servo.present_position()))  # what the loop reads
    truth = axis_sign * (servo.output_angle_rad(now) - axis.zero_ticks * axis.rad_per_tick)
    assert abs(abs(theta - truth) - BACKLASH_RAD / 2) < 1e-9  # the output trails the encoder

    def estimate(moves):
        cfg = TrackerConfig(backlash_rad=BACKLASH_RAD, backlash_last_move_ticks=moves)
        tr = Tracker(rig, cams, bus, board=board, detector_factory=FakeDetector, config=cfg)
        return tr._play(sid, theta)

    assert abs(estimate({sid: move_ticks}) - truth) < 1e-9
    # unknown side (no move given, or one shorter than the backlash): centred, half a band off
    assert abs(abs(estimate(None) - truth) - BACKLASH_RAD / 2) < 1e-9
    assert estimate({sid: int(math.copysign(1, move_ticks))}) == pytest.approx(theta)
