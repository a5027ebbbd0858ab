"""The bundle's Jacobian with the richer lens models (rational + thin prism: 8 / 12 coefficients)."""

import calib_synth as cs
import numpy as np
import pytest

from calibration.bundle import FREE, Bundle, GimbalState, Observations
from vision.camera import CameraModel


@pytest.mark.parametrize("dist", [
    [-0.08, 0.06, 3e-4, -2e-4, 0.0],
    [-2.5, -78.0, -4e-4, -2.5e-4, -0.57, -2.47, -78.4, -6.26],  # a rational fit as step 1 finds it
    [-0.1, 0.12, 4e-4, -3e-4, 0.0, 0.0, 0.0, 0.0, -8e-4, 0.018, 6e-4, -0.014],  # thin prism
])
def test_jacobian_matches_differences_of_the_residuals(dist):
    base = cs.camera()
    cam = CameraModel(base.K.copy(), np.array(dist, float), base.image_size)
    rng = np.random.default_rng(1)
    views = cs.board_views(cam, n=3, rng=rng)
    obs = Observations.empty()
    for k, v in enumerate(views):
        obs.add_frame(cam=0, gimbal=-1, obj=k, kind=FREE, P_obj_m=v.P_board_m, uv_px=v.uv_px)
    g = GimbalState(cs.true_gimbal(), 0)
    from calibration.bundle import to_camera_home_base

    g = GimbalState(to_camera_home_base(g.model), 0)
    b = Bundle([cam], [g], [v.T_cam_board for v in views], obs, refine_intrinsics=True, refine_axes=False)
    x = rng.normal(0, 1e-4, b.n)
    J = b.jacobian(x).toarray()
    N = np.zeros_like(J)
    for k in range(b.n):
        h = 1e-6 if k >= 4 else 1e-4
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        N[:, k] = (b.residuals(xp) - b.residuals(xm)) / (2 * h)
    scale = np.abs(N).max(0) + 1e-9
    assert np.max(np.abs(J - N) / scale) < 1e-3


@pytest.mark.parametrize("n", [4, 5, 8, 12])
def test_every_coefficient_of_the_lens_model_is_refined(n):
    """With s1/s3 held, the principal point could not move along its trade with the orientation."""
    from calibration.bundle import intrinsic_names

    base = cs.camera()
    names = intrinsic_names(CameraModel(base.K, np.zeros(n), base.image_size))
    assert names[:4] == ("fx", "fy", "cx", "cy")
    assert len(names) == 4 + max(n, 5) and len(set(names)) == len(names)
    if n == 12:
        assert names[-4:] == ("s1", "s2", "s3", "s4")
