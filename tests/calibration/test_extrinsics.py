"""Step 3: gimbal base pose from synthetic views of the 3D cross."""

import calib_synth as cs
import numpy as np
import pytest

from calibration.bundle import canonical_base
from calibration.extrinsics import CrossView, estimate_extrinsics
from calibration.scoring import camera_pose_errors
from vision.errors import EstimationError
from vision.gimbal import GimbalModel

TARGETS = [(0.0, 0.0, 0.4), (0.6, 0.0, 0.2), (-0.6, 0.3, 0.5), (0.3, -0.3, 0.8), (-0.3, 0.4, 0.1)]


@pytest.fixture(scope="module")
def setup():
    cam = cs.camera()
    truth = cs.gimbal_in_world([-2.0, -4.0, 1.0], -25.0)
    return cam, truth, cs.cross_geometry()


def test_recovers_base_pose(setup):
    cam, truth, geo = setup
    views = cs.cross_views(cam, truth, geo, TARGETS, rng=np.random.default_rng(4))
    # the step-2 model in another base convention, with a wrong base pose
    model = canonical_base(GimbalModel(truth.camera, truth.pan, truth.tilt, truth.M_gimbal_cam, np.eye(4)))
    res = estimate_extrinsics(cam, model, views, geo)
    ticks = np.array([(v.pan_ticks, v.tilt_ticks) for v in views] + [(truth.pan.zero_ticks, truth.tilt.zero_ticks)])
    e = camera_pose_errors(res.model, truth, ticks)
    assert e["position_mm"] < 1.0 and e["rotation_deg"] < 0.01
    assert res.rms_px < 0.35 and res.n_views == 5
    assert np.allclose(res.model.M_gimbal_cam, model.M_gimbal_cam)


def test_cross_not_seen_is_an_error(setup):
    cam, truth, geo = setup
    views = [CrossView(0, 0, np.array([1, 2]), np.zeros((2, 4, 2)))]  # ids not on the cross
    with pytest.raises(EstimationError, match="cross was not seen"):
        estimate_extrinsics(cam, truth, views, geo)
