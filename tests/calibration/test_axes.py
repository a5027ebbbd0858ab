"""Step 2: gimbal axes from synthetic pattern views of a known gimbal."""

import calib_synth as cs
import numpy as np
import pytest

from calibration.axes import PatternView, estimate_axes, fit_axis_from_poses
from calibration.bundle import canonical_base, rebase_gimbal, to_camera_home_base
from calibration.scoring import axis_errors, camera_pose_errors
from vision.errors import EstimationError
from vision.transforms import exp_so3, make_T

TICKS = np.array([[dp, dt] for dp in (-900, 0, 900) for dt in (-600, 0, 600)], float)


def _grid(truth):
    return TICKS + [truth.pan.zero_ticks, truth.tilt.zero_ticks]


@pytest.fixture(scope="module")
def setup():
    cam, truth, geo = cs.camera(), cs.true_gimbal(), cs.big_pattern()
    return cam, truth, geo, cs.pattern_in_front(truth)


def test_recovers_axes_and_backlash(setup):
    cam, truth, geo, T = setup
    back = np.radians([0.04, 0.03])
    views = cs.axis_views(cam, truth, geo, T, backlash_rad=back, rng=np.random.default_rng(1))
    res = estimate_axes(cam, views, [geo], servo_ids=(1, 2))
    e = axis_errors(res.model, truth, _grid(truth))
    assert e["pan_direction_deg"] < 0.02 and e["tilt_direction_deg"] < 0.02
    assert e["pan_point_mm"] < 0.5 and e["tilt_point_mm"] < 0.5
    p = camera_pose_errors(res.model, truth, _grid(truth), world=False)
    assert p["position_mm"] < 0.5 and p["rotation_deg"] < 0.01
    np.testing.assert_allclose(res.backlash_rad, back, atol=np.radians(0.005))
    assert abs(res.gear_check["pan"] - 1) < 0.01 and abs(res.gear_check["tilt"] - 1) < 0.01
    assert res.rms_px < 0.35  # 0.2 px per coordinate noise -> 0.28 px per point


def test_closed_form_alone_is_close(setup):
    cam, truth, geo, T = setup
    views = cs.axis_views(cam, truth, geo, T, rng=np.random.default_rng(2), grid=0)
    res = estimate_axes(cam, views, [geo], refine=False)
    e = axis_errors(res.model, truth, _grid(truth))
    assert e["pan_direction_deg"] < 0.2 and e["tilt_direction_deg"] < 0.2
    assert e["pan_point_mm"] < 10 and e["tilt_point_mm"] < 10


def test_sign_and_zero_convention(setup):
    cam, truth, geo, T = setup
    views = cs.axis_views(cam, truth, geo, T, rng=np.random.default_rng(3), grid=0, both_directions=False)
    zero = (truth.pan.zero_ticks + 300, truth.tilt.zero_ticks - 150)
    res = estimate_axes(cam, views, [geo], zero_ticks=zero)
    assert (res.model.pan.zero_ticks, res.model.tilt.zero_ticks) == zero
    # conventions: pan up (against camera y at home), tilt along camera +x
    assert res.model.pan.omega[1] < 0 and res.model.tilt.omega[0] > 0
    # the truth's tilt sign is -1 with its tilt omega along base +x = camera +x
    assert res.model.tilt.sign == -1 and res.model.pan.sign == 1
    np.testing.assert_allclose(res.backlash_rad, 0.0)
    p = camera_pose_errors(res.model, truth, _grid(truth), world=False)
    assert p["rotation_deg"] < 0.01


def test_rebase_keeps_physics(setup):
    _, truth, _, _ = setup
    G = make_T(exp_so3([0.3, -0.2, 1.0]), [0.1, -0.4, 0.2])
    for m in (rebase_gimbal(truth, G), to_camera_home_base(truth), canonical_base(truth)):
        for tp, tt in _grid(truth):
            th = truth.angles_from_ticks(tp, tt)
            np.testing.assert_allclose(m.T_world_cam(*th), truth.T_world_cam(*th), atol=1e-12)
    c = canonical_base(truth)
    np.testing.assert_allclose(c.pan.omega, [0, 0, 1], atol=1e-12)
    assert abs(c.tilt.omega[1]) < 1e-12 and abs(c.tilt.omega[2] - truth.pan.omega @ truth.tilt.omega) < 1e-9


def test_small_rotation_range_is_an_error(setup):
    cam, truth, geo, T = setup
    views = cs.axis_views(cam, truth, geo, T, pan_deg=(-1, 1), grid=0)
    with pytest.raises(EstimationError, match="pan sweep.*covers only"):
        estimate_axes(cam, views, [geo])


def test_pattern_not_seen_is_an_error(setup):
    cam, _, geo, _ = setup
    empty = [PatternView(0, 0, np.zeros(0, int), np.zeros((0, 4, 2)), "pan", "large")] * 5
    with pytest.raises(EstimationError, match="not seen"):
        estimate_axes(cam, empty, [geo])


def test_fit_axis_needs_views():
    with pytest.raises(EstimationError, match="only 2 views"):
        fit_axis_from_poses([np.eye(4)] * 2, np.array([0.0, 10.0]))
