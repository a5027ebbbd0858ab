import cv2
import numpy as np
import pytest

from vision.camera import CameraModel

K = np.array([[2727.0, 0.0, 812.3], [0, 2727.5, 617.8], [0, 0, 1]])
DISTS = [
    [-0.12, 0.08, 4e-4, -3e-4, 0.01],
    [-0.1, 0.05, 1e-3, -1e-3, 0.01, 0.02, 0.01, 0.003],
    [-0.1, 0.05, 1e-3, -1e-3, 0.01, 0.02, 0.01, 0.003, 1e-3, -1e-3, 2e-3, 1e-4],
]


@pytest.mark.parametrize("dist", DISTS)
def test_project_agrees_with_opencv(dist):
    cam = CameraModel(K, dist, (1626, 1236))
    p = np.random.default_rng(1).uniform([-1, -0.8, 3], [1, 0.8, 6], (500, 3))
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, np.array(dist))
    assert np.abs(cam.project(p) - ref.reshape(-1, 2)).max() < 1e-9


@pytest.mark.parametrize("dist", DISTS)
def test_project_opencv_is_project_in_front_of_the_camera(dist):
    cam = CameraModel(K, dist, (1626, 1236))
    p = np.random.default_rng(2).uniform([-1, -0.8, 0.3], [1, 0.8, 6], (200, 3))
    assert np.abs(cam.project_opencv(p) - cam.project(p)).max() < 1e-9
    assert cam.project_opencv(p[:1]).shape == (1, 2)


@pytest.mark.parametrize("dist", DISTS)
def test_unproject_inverts_project_to_the_corners(dist):
    cam = CameraModel(K, dist, (1626, 1236))
    w, h = cam.image_size
    uv = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [812, 617], [100, 900]], float)
    rays = cam.unproject(uv)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1)
    assert np.abs(cam.project(rays) - uv).max() < 1e-8


def test_points_behind_camera_are_nan():
    cam = CameraModel(K, DISTS[0], (1626, 1236))
    assert np.isnan(cam.project(np.array([[0.0, 0.0, -1.0]]))).all()


def test_yaml_round_trip_and_bad_field():
    cam = CameraModel(K, DISTS[1], (1626, 1236))
    back = CameraModel.from_yaml(cam.to_yaml())
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.dist, cam.dist)
    assert back.image_size == cam.image_size
    with pytest.raises(ValueError, match=r"cam0.K: expected a 3x3"):
        CameraModel.from_dict({"K": [1, 2], "dist": [0] * 5, "image_size": [10, 10]}, "cam0")


def test_skew_is_rejected_because_opencv_ignores_it():
    with pytest.raises(ValueError, match="no skew"):
        CameraModel([[1000, 0.5, 10], [0, 1000, 10], [0, 0, 1]], np.zeros(5), (20, 20))


def _grid_error_px(model: CameraModel, reference: CameraModel) -> float:
    """Largest pixel distance between ``model`` and ``reference`` over the reference's image."""
    w, h = reference.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, 30), np.linspace(0, h - 1, 20))
    uv = np.stack([u.ravel(), v.ravel()], -1)
    rays = np.c_[reference.undistort_normalized(uv), np.ones(len(uv))]
    return float(np.nanmax(np.linalg.norm(model.project(rays) - uv, axis=1)))


def test_five_coefficient_equivalent_is_exact_for_a_plain_lens_and_close_for_a_rational_one():
    K = np.array([[1400.0, 0, 812.5], [0, 1400.0, 617.5], [0, 0, 1]])
    d5 = np.array([-0.101, 0.118, 0.00042, -0.00031, 0.0])
    plain = CameraModel(K, np.r_[d5, 0, 0, 0], (1626, 1236))  # the rational form of a plain lens
    np.testing.assert_allclose(plain.five_coefficient_equivalent().dist, d5, atol=1e-9)
    # a rational lens whose k1 is balanced by k4: its first five terms alone are no lens
    rational = CameraModel(K, np.r_[d5[0] + 20.0, d5[1:], 20.0, 0, 0], (1626, 1236))
    cut = CameraModel(K, rational.dist[:5], rational.image_size)
    fitted = rational.five_coefficient_equivalent()
    assert len(fitted.dist) == 5
    assert _grid_error_px(fitted, rational) < 1.5
    assert _grid_error_px(cut, rational) > 100.0
