"""Renderer geometry against CameraModel.project, occlusion, noise, motion blur."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vision.camera import CameraModel
from vision.errors import InputError
from vision.render import PlanarTarget, Renderer, _Level, _next_level, undistorted_grid
from vision.transforms import exp_so3, make_T


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    # The virtual rig's camera: 1626x1236, fx 2727 px, k1 -0.1, mild tangential distortion.
    K = np.array([[2727.0, 0, 812.5], [0, 2727.0, 617.5], [0, 0, 1]])
    return CameraModel(K, np.array([-0.1, 0.05, 0.0005, -0.0003, 0.0]), (1626, 1236))


@pytest.fixture(scope="module")
def renderer(camera) -> Renderer:
    return Renderer(camera)


def checker(n: int, texels: int) -> np.ndarray:
    return np.kron((np.indices((n, n)).sum(0) % 2 * 255).astype(np.uint8), np.ones((texels, texels), np.uint8))


def test_pixel_grid_equals_exact_undistortion(camera):
    a, b, _ = undistorted_grid(camera)
    rng = np.random.default_rng(3)
    w, h = camera.image_size
    uv = np.r_[np.c_[rng.integers(0, w, 3000), rng.integers(0, h, 3000)], [[0, 0], [w - 1, h - 1], [0, h - 1], [w - 1, 0]]]
    exact = camera.undistort_normalized(uv.astype(float))
    got = np.c_[a[uv[:, 1], uv[:, 0]], b[uv[:, 1], uv[:, 0]]]
    # float32 storage limits it to ~3e-8 in normalised units (1e-4 px).
    assert np.abs(got - exact).max() * camera.fx < 2e-4


def test_rendered_x_corners_agree_with_project(camera, renderer):
    """cornerSubPix on noise-free renders of a checkerboard lands on project() of the true corners."""
    sq, n = 0.05, 8
    target = PlanarTarget(checker(n, 200), (n * sq, n * sq))  # 4000 texels/m, like the boards
    rng = np.random.default_rng(11)
    grid = np.array([(i * sq, j * sq, 0.0) for j in range(1, n) for i in range(1, n)])
    errs, levels = [], set()
    for _ in range(6):
        R = exp_so3(rng.uniform(-0.5, 0.5, 3))
        T = make_T(R, [rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(2.5, 6.5)])
        T[:3, 3] -= R @ [n * sq / 2, n * sq / 2, 0]
        img = renderer.render([(target, T)], noise_sigma_dn=0.0, blur_sigma_px=0.7)
        levels |= set(renderer.last_info["levels"])
        truth = camera.project(grid @ R.T + T[:3, 3])
        ok = camera.in_image(truth, 12)
        start = (truth[ok] + rng.uniform(-1, 1, (ok.sum(), 2))).astype(np.float32).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
        found = cv2.cornerSubPix(img, start, (5, 5), (-1, -1), crit).reshape(-1, 2)
        errs.append(found - truth[ok])
    e = np.linalg.norm(np.concatenate(errs), axis=1)
    assert len(levels) >= 2  # several mip levels exercised
    assert np.sqrt(np.mean(e**2)) < 0.05
    assert e.max() < 0.12


def test_pyramid_level_keeps_step_edges_in_place():
    """A step edge's 50 % crossing after pyrDown + bicubic sampling stays within 0.012 texel."""
    for k in range(400, 416):
        row = np.full(1024, 255, np.uint8)
        row[:k] = 0
        lv = _Level(np.tile(row, (16, 1)), 1.0, 0.0, cv2.INTER_CUBIC)
        for _ in range(3):
            lv = _next_level(lv)
        true = (k - 0.5) * lv.scale + lv.offset
        xs = np.arange(true - 3, true + 3, 0.001, dtype=np.float32)[None, :].copy()
        prof = cv2.remap(lv.texture.astype(np.float32), xs, np.full_like(xs, 1.0), lv.interp)[0]
        i = np.flatnonzero((prof[:-1] < 127.5) & (prof[1:] >= 127.5))[0]
        x = xs[0, i] + (127.5 - prof[i]) / (prof[i + 1] - prof[i]) * 0.001
        assert abs(x - true) < 0.012


def test_back_side_is_not_drawn(renderer):
    target = PlanarTarget(np.zeros((8, 8), np.uint8), (0.5, 0.5))
    front = make_T(np.eye(3), [-0.25, -0.25, 5.0])
    back = make_T(exp_so3([0, np.pi, 0]), [0.25, -0.25, 5.0])  # same square, turned around
    img_f = renderer.render([(target, front)], noise_sigma_dn=0, blur_sigma_px=0)
    img_b = renderer.render([(target, back)], noise_sigma_dn=0, blur_sigma_px=0)
    assert img_f[618, 813] == 20  # black ink
    assert np.all(img_b == 60)  # background only


def _tex(value: int, plain: bool) -> np.ndarray:
    """A 64x64 texture of one value; not plain = one texel differs (takes the remap path)."""
    t = np.full((64, 64), value, np.uint8)
    if not plain:
        t[0, 0] = 128
    return t


@pytest.mark.parametrize("plain", [True, False])
@pytest.mark.parametrize("near_first", [True, False])
def test_nearer_target_occludes_farther(renderer, near_first, plain):
    black = PlanarTarget(_tex(0, plain), (0.4, 0.4))
    white = PlanarTarget(_tex(255, plain), (1.0, 1.0))
    near = (black, make_T(np.eye(3), [-0.2, -0.2, 4.0]))
    far = (white, make_T(np.eye(3), [-0.5, -0.5, 4.5]))
    items = [near, far] if near_first else [far, near]
    img = renderer.render(items, noise_sigma_dn=0, blur_sigma_px=0)
    cu, cv = 812, 617
    assert img[cv, cu] == 20  # the near black square covers the centre
    assert img[cv, cu + 150] == 230  # the far white sheet is visible beside it
    assert img[10, 10] == 60


@pytest.mark.parametrize("plain", [True, False])
def test_target_crossing_the_camera_plane(renderer, camera, plain):
    """A floor seen from just above: part of it is behind the camera; the rest is drawn."""
    target = PlanarTarget(_tex(255, plain), (10.0, 10.0))
    R = exp_so3([-np.pi / 2, 0, 0])  # target y -> camera -z, target z (into the floor) -> camera +y (down)
    T = make_T(R, [-5.0, 0.5, 5.0])  # the floor 0.5 m below the camera, from 5 m ahead to 5 m behind
    img = renderer.render([(target, T)], noise_sigma_dn=0, blur_sigma_px=0)
    assert (img == 230).mean() > 0.2 and (img == 60).mean() > 0.2


def test_noise_statistics(renderer):
    rng = np.random.default_rng(5)
    for exact in (False, True):
        img = renderer.render([], noise_sigma_dn=2.0, rng=rng, exact_noise=exact).astype(float)
        assert abs(img.mean() - 60.0) < 0.05
        # Rounding to whole DN adds 1/12 DN^2 of variance.
        assert abs(img.std() - np.sqrt(4 + 1 / 12)) < 0.05
    a = renderer.render([], rng=np.random.default_rng(1))
    b = renderer.render([], rng=np.random.default_rng(2))
    assert np.mean(a != b) > 0.5


def test_motion_blur_is_the_mean_of_the_samples(renderer):
    target = PlanarTarget(np.full((4, 4), 255, np.uint8), (0.2, 0.2))
    T0 = make_T(np.eye(3), [-0.1, -0.1, 5.0])
    T1 = make_T(np.eye(3), [0.1, -0.1, 5.0])
    i0 = renderer.render([(target, T0)], noise_sigma_dn=0, blur_sigma_px=0).astype(float)
    i1 = renderer.render([(target, T1)], noise_sigma_dn=0, blur_sigma_px=0).astype(float)
    im = renderer.render([(target, T0)], noise_sigma_dn=0, blur_sigma_px=0, motion=[[T0, T1]]).astype(float)
    assert np.abs(im - (i0 + i1) / 2).max() <= 0.5 + 1e-9
    # And nothing of the earlier frames is left behind in the renderer's buffers.
    again = renderer.render([(target, T0)], noise_sigma_dn=0, blur_sigma_px=0).astype(float)
    assert np.array_equal(again, i0)


def test_bad_inputs(renderer):
    with pytest.raises(InputError, match="uint8"):
        PlanarTarget(np.zeros((4, 4)), (1.0, 1.0))
    with pytest.raises(InputError, match="size_m"):
        PlanarTarget(np.zeros((4, 4), np.uint8), (0.0, 1.0))
    t = PlanarTarget(np.zeros((4, 4), np.uint8), (1.0, 1.0))
    with pytest.raises(InputError, match="4x4"):
        renderer.render([(t, np.eye(3))])
    with pytest.raises(InputError, match="motion"):
        renderer.render([(t, np.eye(4))], motion=[])
