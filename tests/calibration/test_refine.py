"""Joint refinement over steps 1-3 and the propagated 3D uncertainty (synthetic two-gimbal rig)."""

import calib_synth as cs
import numpy as np
import pytest

from calibration.axes import estimate_axes
from calibration.bundle import to_camera_home_base
from calibration.extrinsics import estimate_extrinsics
from calibration.refine import GimbalData, joint_refine, point_uncertainty, workspace_grid
from calibration.scoring import axis_errors, camera_pose_errors, ray_errors
from vision.gimbal import AxisModel, GimbalModel

TARGETS = [(0.0, 0.0, 0.4), (0.6, 0.0, 0.2), (-0.6, 0.3, 0.5), (0.3, -0.3, 0.8), (-0.3, 0.4, 0.1)]


def _ticks(truth):
    return np.array([[truth.pan.zero_ticks + dp, truth.tilt.zero_ticks + dt]
                     for dp in (-900, 0, 900) for dt in (-600, 0, 600)])


@pytest.fixture(scope="module")
def rig():
    rng = np.random.default_rng(11)
    cams = [cs.camera(), cs.camera(2733.0, (-0.09, 0.1, -2e-4, 4e-4, 0.0))]
    truths = [cs.gimbal_in_world([-2.0, -4.0, 1.0], -25.0),
              cs.gimbal_in_world([2.0, -4.0, 1.0], 25.0, servo_ids=(3, 4), sign=(-1, 1))]
    geo, cross = cs.big_pattern(), cs.cross_geometry()
    data, step1 = [], []
    for c, (cam, g) in enumerate(zip(cams, truths, strict=True)):
        cam0 = cs.perturbed_camera(cam, df=0.003 * (1 if c == 0 else -1))
        views = cs.axis_views(cam, g, geo, cs.pattern_in_front(g), backlash_rad=np.radians([0.03, 0.03]), rng=rng,
                              n_stops=13, grid=2)
        ax = estimate_axes(cam0, views, [geo], servo_ids=(g.pan.servo_id, g.tilt.servo_id))
        cv = cs.cross_views(cam, g, cross, TARGETS, rng=rng)
        ex = estimate_extrinsics(cam0, ax.model, cv, cross, backlash_rad=ax.backlash_rad)
        data.append(GimbalData(c, ex.model, ax.backlash_rad, views, [geo], ax.pattern_poses, cv, True))
        step1.append(cs.board_views(cam, n=8, rng=rng))
    c0 = [cs.perturbed_camera(c, df=0.003 * (1 if i == 0 else -1)) for i, c in enumerate(cams)]
    res = joint_refine(c0, data, cross, step1)
    return cams, truths, res


def test_joint_refinement_recovers_everything(rig):
    cams, truths, res = rig
    for c, cam in enumerate(cams):
        assert abs(res.cameras[c].fx / cam.fx - 1) < 1e-3
        assert abs(res.cameras[c].fy / cam.fy - 1) < 1e-3
    for c, (g, truth) in enumerate(zip(res.gimbals, truths, strict=True)):
        e = axis_errors(g, truth, _ticks(truth))
        assert max(e["pan_direction_deg"], e["tilt_direction_deg"]) < 0.02
        assert max(e["pan_point_mm"], e["tilt_point_mm"]) < 0.5
        p = camera_pose_errors(g, truth, _ticks(truth))
        assert p["position_mm"] < 1.0
        # pointing of the same pixels in the world (camera-frame orientation alone trades against cx, cy)
        assert ray_errors(g, res.cameras[c], truth, cams[c], _ticks(truth))["ray_deg"] < 0.01
    assert res.solution.rms_px < 0.35
    for bk in res.backlash_rad:
        np.testing.assert_allclose(bk, np.radians([0.03, 0.03]), atol=np.radians(0.005))


def test_uncertainty_map_is_sane(rig):
    _, _, res = rig
    pts, xs, mask = workspace_grid(None, step_m=1.3, height_m=1.5)
    pts = pts + [0, 1.0, 0]
    u = point_uncertainty(res, pts)
    assert u.valid.sum() >= 3
    s = u.sigma_mm[u.valid]
    assert np.all(np.isfinite(s)) and np.all(s > 0) and np.all(s < 20)
    # the calibration's own part is smaller than the total (pixel + encoder noise included)
    assert np.all(u.sigma_params_mm[u.valid] <= s + 1e-9)
    # farther points are less certain
    d = np.linalg.norm(pts[u.valid] - [0, -4, 1], axis=1)
    assert np.corrcoef(d, s)[0, 1] > 0


def test_wrong_initial_guess_still_converges():
    """Axis points 50 mm off and encoder zeros 20 deg off: the step-2 bundle still converges."""
    cam, truth, geo = cs.camera(), cs.true_gimbal(), cs.big_pattern()
    views = cs.axis_views(cam, truth, geo, cs.pattern_in_front(truth), rng=np.random.default_rng(7), grid=3)
    home = to_camera_home_base(truth)
    d20 = np.radians(20) / home.pan.rad_per_tick

    def bad(a: AxisModel, n):
        return AxisModel(a.servo_id, a.omega, a.q_m + 0.05 * n, a.zero_ticks + d20, a.sign, a.gear_ratio)

    init = GimbalModel("cam", bad(home.pan, np.array([1.0, 0, 0])), bad(home.tilt, np.array([0, 0.7, 0.7])))
    res = estimate_axes(cam, views, [geo], initial=init)
    e = axis_errors(res.model, truth, _ticks(truth))
    assert max(e["pan_direction_deg"], e["tilt_direction_deg"]) < 0.02
    assert max(e["pan_point_mm"], e["tilt_point_mm"]) < 0.5
    assert camera_pose_errors(res.model, truth, _ticks(truth), world=False)["rotation_deg"] < 0.01
