"""The grazing-incidence filter of the bearing reconstruction (per stereo pair, before fusion)."""

import numpy as np
import pytest

from inspection.bearing.reconstruct import incidence_deg
from vision.camera import CameraModel
from vision.dense_stereo import DenseResult, rectify_pair
from vision.transforms import make_T


def _plane_result(pair, tilt_deg: float) -> tuple[DenseResult, np.ndarray]:
    """A plane 0.1 m ahead, its normal turned ``tilt_deg`` about the rectified y axis, seen in
    every pixel; returns the points and each pixel's true incidence angle [deg]."""
    w, h = pair.size
    v, u = np.mgrid[0:h, 0:w]
    u, v = u.ravel().astype(float), v.ravel().astype(float)
    ray = np.c_[(u - pair.cx_px) / pair.f_px, (v - pair.cy_px) / pair.f_px, np.ones_like(u)]
    a = np.deg2rad(tilt_deg)
    n = np.array([np.sin(a), 0.0, -np.cos(a)])
    z = (n @ [0.0, 0.0, 0.1]) / (ray @ n)
    p = ray * z[:, None]
    cos_true = np.abs(ray @ n) / np.linalg.norm(ray, axis=1)
    res = DenseResult(p, np.zeros((len(u), 3), np.uint8), np.c_[u, v], pair.f_px * pair.baseline_m / z, z, 1.0)
    return res, np.degrees(np.arccos(cos_true))


@pytest.fixture(scope="module")
def pair():
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    cam = CameraModel(K, np.zeros(5), (160, 120))
    return rectify_pair(cam, np.eye(4), cam, make_T(np.eye(3), [0.02, 0.0, 0.0]))


@pytest.mark.parametrize("tilt_deg", [0.0, 40.0, 75.0])
def test_incidence_of_a_tilted_plane(pair, tilt_deg):
    res, true = _plane_result(pair, tilt_deg)
    inc = incidence_deg(pair, res, step_px=3)
    w, h = pair.size
    u, v = res.uv_rect_px.astype(int).T
    inner = (u >= 3) & (u < w - 3) & (v >= 3) & (v < h - 3)
    assert np.all(np.isnan(inc[~inner]))  # no neighbours 3 px away: unknown, not guessed
    assert np.abs(inc[inner] - true[inner]).max() < 0.1
    # The filter's decision at 70 deg follows the true angle.
    assert np.array_equal(inc[inner] > 70.0, true[inner] > 70.0) or np.abs(true[inner] - 70).min() < 0.1


def test_incidence_unknown_next_to_holes(pair):
    res, _ = _plane_result(pair, 30.0)
    w, _h = pair.size
    u, v = res.uv_rect_px.astype(int).T
    hole = (np.abs(u - w // 2) <= 1) & (np.abs(v - 60) <= 1)
    keep = ~hole
    sub = DenseResult(res.p_world_m[keep], res.colour[keep], res.uv_rect_px[keep], res.disparity_px[keep],
                      res.depth_m[keep], 1.0)
    inc = incidence_deg(pair, sub, step_px=3)
    us, vs = u[keep], v[keep]
    at = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(us, vs, strict=True))}
    c = w // 2
    # Pixels whose central differences reach into the hole have no normal; far from it they do.
    for px in ((c + 3, 60), (c - 3, 60), (c, 63), (c, 57)):
        assert np.isnan(inc[at[px]])
    for px in ((c + 20, 60), (c, 80), (10, 10)):
        assert np.isfinite(inc[at[px]])
