"""The play model from commanded moves: a start move sets a known flank; a preloaded axis keeps its flank."""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from hardware.sim.drivetrain import GearStage
from tracker.config import PlayConfig
from tracker.play import PlayModel, flank_setting_moves
from vision.gimbal import AxisModel, GimbalModel

B = math.radians(0.15)


def _rig(gravity_flank=0):
    pan = AxisModel(1, [0, 0, 1], [0, 0, 0], 0.0, 1, 3.0, backlash_rad=B)
    tilt = AxisModel(2, [1, 0, 0], [0, 0, 0], 0.0, 1, 3.0, backlash_rad=B, gravity_flank=gravity_flank)
    return SimpleNamespace(gimbals={"g": GimbalModel("cam0", pan, tilt)})


@pytest.mark.parametrize("direction", [1, -1])
def test_start_move_fixes_the_flank_and_the_replay_follows_the_gear(direction):
    rig = _rig()
    pan = rig.gimbals["g"].pan
    rpt = pan.rad_per_tick
    gear = GearStage(3.0, backlash_rad=B)
    p = 5000
    out = gear.step(p * rpt + 0.3 * B, p * rpt, 0.0)  # powered up somewhere inside the band
    moves = flank_setting_moves(rig, {1: p, 2: 7000}, direction=direction)
    assert set(moves) == {1, 2} and abs(moves[1] - p) * rpt > B
    out = gear.step(out, moves[1] * rpt, 0.0)
    pm = PlayModel(rig, PlayConfig(last_move_ticks={1: moves[1] - p}))
    rng = np.random.default_rng(0)
    ticks = moves[1]
    for step in [0] + rng.integers(-20, 21, 40).tolist():
        ticks += int(step)
        out = gear.step(out, ticks * rpt, 0.0)
        assert pm.output_rad(1, pan.ticks_to_rad(ticks)) == pytest.approx(out, abs=1e-12)


def test_preloaded_axis_keeps_its_flank():
    rig = _rig(gravity_flank=-1)
    tilt = rig.gimbals["g"].tilt
    rpt = tilt.rad_per_tick
    gear = GearStage(3.0, backlash_rad=B, gravity_accel_fn=lambda th: 5.0)  # gravity pushes +
    assert 2 not in flank_setting_moves(rig, {1: 0, 2: 1000})
    pm = PlayModel(rig, PlayConfig())
    assert pm.backlash_rad[2] == 0.0
    out, ticks = 1000 * rpt, 1000
    offsets = []
    for step in [30, -30, 5, -60, 2, 80]:  # reversals at rest: the load keeps the same flank
        ticks += step
        out = gear.step(out, ticks * rpt, 0.0)
        offsets.append(out - ticks * rpt)
        assert pm.output_rad(2, tilt.ticks_to_rad(ticks)) == tilt.ticks_to_rad(ticks)
    assert np.ptp(offsets) < 1e-12  # constant: the calibrated zero holds it


def test_gravity_torque_sign_from_two_coefficients_matches_the_rotated_lever():
    """The closed form (A cos th + B sin th) against gravity's torque on the lever turned by the
    full rotation about a skewed tilt axis, on a tilted base: the same sign everywhere."""
    from tracker.play import gravity_torque_coefficients, gravity_torque_sign
    from vision.gimbal import rotation_about
    from vision.transforms import exp_so3, make_T

    rng = np.random.default_rng(5)
    pan = AxisModel(1, [0.001, -0.002, 1.0], [0.003, 0, 0], 0.0, 1, 3.0)
    tilt = AxisModel(2, [1.0, 0.004, 0.005], [0.0, 0.016, 0.135], 0.0, 1, 3.0, backlash_rad=B, gravity_flank=1)
    m = GimbalModel("cam0", pan, tilt, M_gimbal_cam=make_T(np.eye(3), [0.006, 0.056, 0.178]),
                    T_world_gimbal=make_T(exp_so3(np.radians([0.4, -0.3, -6.0])), np.zeros(3)))
    up = np.array([0.004, -0.003, 1.0])
    g_base = -(m.T_world_gimbal[:3, :3].T @ up)
    ab = gravity_torque_coefficients(m, up)
    w = np.asarray(tilt.omega) / np.linalg.norm(tilt.omega)
    changes = 0
    prev = None
    for th in np.sort(rng.uniform(-1.2, 1.4, 2000)):
        c = rotation_about(w, th) @ (m.M_gimbal_cam[:3, 3] - tilt.q_m)
        ref = int(np.sign(w @ np.cross(c, g_base)))
        assert gravity_torque_sign(m, th, up, ab) == gravity_torque_sign(m, th, up) == ref
        changes += prev is not None and ref != prev
        prev = ref
    assert changes == 1  # one balance angle in the travel
