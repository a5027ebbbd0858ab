import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vision.camera import CameraModel
from vision.errors import InputError
from vision.transforms import exp_so3, invert_T, look_at, make_T
from vision.triangulation import (
    _essential,
    correct_matches,
    point_covariance,
    reprojection_errors,
    triangulate_dlt,
    triangulate_midpoint,
    triangulate_optimal_two_view,
    triangulate_pixels,
    triangulate_rays,
)

K = np.array([[2727.0, 0.0, 812.3], [0.0, 2727.5, 617.8], [0.0, 0.0, 1.0]])
DIST = [-0.12, 0.08, 4e-4, -3e-4, 0.01]
TARGET = np.array([2.0, 5.0, 0.5])


def rig(dist=DIST):
    """Three cameras of the virtual rig's kind looking at a crane-sized volume ~5 m away."""
    cam = CameraModel(K, dist, (1626, 1236))
    Ts = [look_at([0, 0, 0], TARGET), look_at([4, 0, 0], TARGET), look_at([2, -1, 2.5], TARGET)]
    return cam, Ts


def points(rng, n):
    return rng.uniform(TARGET - 0.6, TARGET + 0.6, (n, 3))


def observe(cam, Ts, p):
    return [cam.project_world(invert_T(T), p) for T in Ts]


# ----------------------------------------------------------------------------- midpoint
def test_midpoint_of_skew_rays_and_gap_are_exact():
    # Ray 1 along x at z = 0, ray 2 along y at z = h: the common perpendicular is the z axis.
    h = 0.37
    p, gap, g1, g2 = triangulate_midpoint(
        [[5.0, 0, 0]], [[2.0, 0, 0]], [[0, -3.0, h]], [[0, 0.5, 0]], return_scales=True
    )
    assert np.allclose(p, [[0, 0, h / 2]], atol=1e-15)
    assert gap[0] == pytest.approx(h, abs=1e-15)
    assert g1[0] == pytest.approx(-2.5) and g2[0] == pytest.approx(6.0)


def test_midpoint_noise_free_recovers_truth():
    rng = np.random.default_rng(1)
    cam, Ts = rig()
    p = points(rng, 500)
    uv = observe(cam, Ts[:2], p)
    d = [cam.unproject(u) @ T[:3, :3].T for u, T in zip(uv, Ts[:2], strict=True)]
    est, gap = triangulate_midpoint(Ts[0][:3, 3], d[0], Ts[1][:3, 3], d[1])
    assert np.abs(est - p).max() < 1e-9
    assert gap.max() < 1e-9


def test_midpoint_parallel_rays_give_nan_and_infinite_gap():
    p, gap = triangulate_midpoint([0, 0, 0], [[0, 0, 1], [0, 1, 1]], [1, 0, 0], [[0, 0, 2], [1, 0, 1]])
    assert np.isnan(p[0]).all() and gap[0] == np.inf
    assert np.isfinite(p[1]).all() and np.isfinite(gap[1])


def test_midpoint_rejects_bad_shapes():
    with pytest.raises(InputError, match="d1 must have shape"):
        triangulate_midpoint([0, 0, 0], [[0, 1]], [1, 0, 0], [[0, 0, 1]])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=12, max_size=12))
def test_midpoint_connects_the_rays_perpendicularly(v):
    c1, d1, c2, d2 = (np.array(v[i : i + 3]) for i in range(0, 12, 3))
    if np.linalg.norm(np.cross(d1, d2)) < 1e-2 * max(np.linalg.norm(d1) * np.linalg.norm(d2), 1e-9):
        return
    p, gap, g1, g2 = triangulate_midpoint(c1, d1, c2, d2, return_scales=True)
    p1, p2 = c1 + g1[0] * d1, c2 + g2[0] * d2
    scale = 1 + np.abs(v).max() ** 3
    # The connecting segment is perpendicular to both rays and p is its middle.
    assert abs(np.dot(p1 - p2, d1)) < 1e-9 * scale and abs(np.dot(p1 - p2, d2)) < 1e-9 * scale
    assert np.allclose(p[0], (p1 + p2) / 2) and gap[0] == pytest.approx(np.linalg.norm(p1 - p2))
    # ... and no other pair of points on the rays is closer.
    for s, t in ((0.1, 0), (0, -0.1), (0.05, 0.05)):
        q1, q2 = c1 + (g1[0] + s) * d1, c2 + (g2[0] + t) * d2
        assert np.linalg.norm(q1 - q2) >= gap[0] - 1e-9 * scale


# ----------------------------------------------------------------------------- N rays
def test_rays_two_views_equal_midpoint_and_many_views_exact():
    rng = np.random.default_rng(2)
    cam, Ts = rig()
    p = points(rng, 200)
    uv = observe(cam, Ts, p)
    dirs = np.stack([cam.unproject(u) @ T[:3, :3].T for u, T in zip(uv, Ts, strict=True)])
    centres = np.stack([T[:3, 3] for T in Ts])
    est, rms = triangulate_rays(centres, dirs)
    assert np.abs(est - p).max() < 1e-9 and rms.max() < 1e-9
    # With noise, two equal-weight rays give exactly the midpoint and rms = gap / 2.
    noisy = dirs + rng.normal(0, 1e-3, dirs.shape)
    a, rms2 = triangulate_rays(centres[:2], noisy[:2])
    b, gap = triangulate_midpoint(centres[0], noisy[0], centres[1], noisy[1])
    assert np.abs(a - b).max() < 1e-10
    assert np.allclose(rms2, gap / 2, rtol=1e-9)


def test_rays_drop_nan_views_and_need_two():
    rng = np.random.default_rng(3)
    cam, Ts = rig()
    p = points(rng, 3)
    uv = observe(cam, Ts, p)
    dirs = np.stack([cam.unproject(u) @ T[:3, :3].T for u, T in zip(uv, Ts, strict=True)])
    dirs[0, 1] = np.nan  # point 1 only in views 1, 2
    dirs[0, 2] = dirs[1, 2] = np.nan  # point 2 only in view 2
    est, _ = triangulate_rays(np.stack([T[:3, 3] for T in Ts]), dirs)
    assert np.abs(est[:2] - p[:2]).max() < 1e-9
    assert np.isnan(est[2]).all()


def test_weighted_rays_pull_towards_heavier_ray():
    c = np.array([[0.0, 0, 0], [0, 0, 1.0]])
    d = np.array([[[1.0, 0, 0]], [[0, 1.0, 0]]])
    p, _ = triangulate_rays(c, d, weights=[3.0, 1.0])
    assert np.allclose(p, [[0, 0, 0.25]])


# ----------------------------------------------------------------------------- DLT
def test_dlt_matches_opencv_triangulate_points():
    rng = np.random.default_rng(4)
    cam, Ts = rig()
    p = points(rng, 300)
    uv = observe(cam, Ts[:2], p)
    xy = np.stack([cam.undistort_normalized(u + rng.normal(0, 0.5, u.shape)) for u in uv])
    P = np.stack([invert_T(T)[:3] for T in Ts[:2]])
    est = triangulate_dlt(P, xy)
    X = cv2.triangulatePoints(P[0], P[1], xy[0].T.copy(), xy[1].T.copy())
    ref = (X[:3] / X[3]).T
    assert np.abs(est - ref).max() < 1e-9
    assert np.abs(est - p).max() < 0.05  # sanity: noisy but near the truth


def test_dlt_noise_free_many_views_and_missing():
    rng = np.random.default_rng(5)
    cam, Ts = rig()
    p = points(rng, 100)
    xy = np.stack([cam.undistort_normalized(u) for u in observe(cam, Ts, p)])
    xy[2, :10] = np.nan
    xy[1, :5] = np.nan  # points 0..4 seen once only
    est = triangulate_dlt(np.stack([invert_T(T)[:3] for T in Ts]), xy)
    assert np.isnan(est[:5]).all()
    assert np.abs(est[5:] - p[5:]).max() < 1e-9


# ----------------------------------------------------------------------------- optimal
def test_correct_matches_agrees_with_opencv_and_satisfies_epipolar_constraint():
    rng = np.random.default_rng(6)
    cam, Ts = rig(dist=np.zeros(5))
    p = points(rng, 300)
    uv = [u + rng.normal(0, 1.0, u.shape) for u in observe(cam, Ts[:2], p)]
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ _essential(Ts[0], Ts[1]) @ Kinv
    F /= np.linalg.norm(F)
    a, b = correct_matches(F, uv[0], uv[1], iterations=2)  # Lindstrom's niter2
    ra, rb = cv2.correctMatches(F, uv[0].reshape(1, -1, 2), uv[1].reshape(1, -1, 2))
    assert np.abs(a - ra.reshape(-1, 2)).max() < 1e-6
    assert np.abs(b - rb.reshape(-1, 2)).max() < 1e-6
    h1, h2 = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    # Distance of each corrected point to its epipolar line [px].
    line = h1 @ F.T
    dist = np.abs(np.einsum("ni,ni->n", h2, line)) / np.linalg.norm(line[:, :2], axis=1)
    assert dist.max() < 1e-9


def test_optimal_noise_free_and_never_worse_than_midpoint():
    rng = np.random.default_rng(7)
    cam, Ts = rig(dist=np.zeros(5))  # undistorted pixels = pixels: the optimum is exact
    p = points(rng, 400)
    exact = observe(cam, Ts[:2], p)
    r0 = triangulate_pixels([cam] * 2, Ts[:2], exact, "optimal")
    assert np.abs(r0.p_world_m - p).max() < 1e-9
    uv = [u + rng.normal(0, 0.7, u.shape) for u in exact]
    sse = {}
    for m in ("midpoint", "dlt", "optimal"):
        est = triangulate_pixels([cam] * 2, Ts[:2], uv, m).p_world_m
        sse[m] = (reprojection_errors([cam] * 2, Ts[:2], uv, est) ** 2).sum(0)
    assert np.all(sse["optimal"] <= sse["midpoint"] * (1 + 1e-9) + 1e-12)
    assert np.all(sse["optimal"] <= sse["dlt"] * (1 + 1e-9) + 1e-12)
    assert sse["optimal"].sum() < sse["midpoint"].sum()


def test_optimal_normalised_api_returns_corrected_pairs():
    rng = np.random.default_rng(8)
    cam, Ts = rig(dist=np.zeros(5))
    p = points(rng, 20)
    xy = [cam.undistort_normalized(u + rng.normal(0, 0.5, u.shape)) for u in observe(cam, Ts[:2], p)]
    est, c1, c2 = triangulate_optimal_two_view(Ts[0], Ts[1], xy[0], xy[1])
    # The corrected observations are exactly the projections of the returned point.
    for T, c in ((Ts[0], c1), (Ts[1], c2)):
        q = est @ invert_T(T)[:3, :3].T + invert_T(T)[:3, 3]
        assert np.abs(q[:, :2] / q[:, 2:] - c).max() < 1e-12


# ----------------------------------------------------------------------------- pixels API
@pytest.mark.parametrize("method", ["midpoint", "dlt", "reprojection"])
def test_triangulate_pixels_noise_free_three_views(method):
    rng = np.random.default_rng(9)
    cam, Ts = rig()
    p = points(rng, 200)
    r = triangulate_pixels([cam] * 3, Ts, observe(cam, Ts, p), method)
    assert np.abs(r.p_world_m - p).max() < 1e-9
    assert r.reproj_err_px.max() < 1e-6
    assert r.residual_kind == {"midpoint": "ray_rms_m"}.get(method, "reproj_rms_px")
    assert (r.n_views == 3).all()


def test_triangulate_pixels_nan_handling():
    rng = np.random.default_rng(10)
    cam, Ts = rig()
    p = points(rng, 6)
    uv = observe(cam, Ts, p)
    uv[0][1] = np.nan
    uv[0][2] = uv[1][2] = np.nan
    two = triangulate_pixels([cam] * 2, Ts[:2], uv[:2], "midpoint")
    assert two.residual_kind == "ray_gap_m"
    assert np.isnan(two.p_world_m[[1, 2]]).all() and np.isnan(two.residual[[1, 2]]).all()
    assert np.abs(two.p_world_m[[0, 3, 4, 5]] - p[[0, 3, 4, 5]]).max() < 1e-9
    for m in ("midpoint", "dlt", "reprojection"):
        three = triangulate_pixels([cam] * 3, Ts, uv, m)
        assert three.n_views.tolist() == [3, 2, 1, 3, 3, 3]
        assert np.isnan(three.p_world_m[2]).all()
        assert np.abs(three.p_world_m[[0, 1, 3]] - p[[0, 1, 3]]).max() < 1e-9


def test_point_behind_a_camera_is_flagged_with_infinite_reprojection_error():
    # Two cameras 1 m apart looking along +z; swapped observations make the rays meet behind them.
    cam = CameraModel.from_fov(1000, 800, 1000.0)
    Ts = [make_T(t=[0, 0, 0]), make_T(t=[1, 0, 0])]
    c = np.array([[(1000 - 1) / 2, (800 - 1) / 2]])
    uv = [c + [-100, 0], c + [100, 0]]
    for m in ("midpoint", "dlt", "optimal"):
        r = triangulate_pixels([cam] * 2, Ts, uv, m)
        assert r.p_world_m[0, 2] == pytest.approx(-5.0) and r.reproj_err_px[0] == np.inf, m


def test_noisy_triangulation_error_is_consistent_with_pixel_noise():
    rng = np.random.default_rng(11)
    cam, Ts = rig()
    p = points(rng, 2000)
    uv = [u + rng.normal(0, 0.3, u.shape) for u in observe(cam, Ts[:2], p)]
    r = triangulate_pixels([cam] * 2, Ts[:2], uv, "midpoint")
    cov = point_covariance([cam] * 2, Ts[:2], p, 0.3)
    # Mahalanobis distances of the errors: chi-square with 3 dof, mean 3.
    e = r.p_world_m - p
    m2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)
    assert 2.7 < m2.mean() < 3.3
    # Reprojection errors: only the epipolar component (1 dof per point) remains.
    assert np.median(r.reproj_err_px) < 0.3


def test_triangulate_pixels_bad_input():
    cam, Ts = rig()
    uv = [np.zeros((3, 2))] * 2
    with pytest.raises(InputError, match="one entry per view"):
        triangulate_pixels([cam] * 2, Ts[:1], uv)
    with pytest.raises(InputError, match="two-view only"):
        triangulate_pixels([cam] * 3, Ts, [np.zeros((3, 2))] * 3, "optimal")
    with pytest.raises(InputError, match=r"uv_px\[1\] must have shape"):
        triangulate_pixels([cam] * 2, Ts[:2], [np.zeros((3, 2)), np.zeros(3)])
    with pytest.raises(InputError, match="unknown triangulation method"):
        triangulate_pixels([cam] * 2, Ts[:2], uv, "magic")
    with pytest.raises(InputError, match=r"T_world_cams\[0\] must be a 4x4"):
        triangulate_pixels([cam] * 2, [np.eye(3), Ts[1]], uv)


# ----------------------------------------------------------------------------- covariance
@pytest.mark.parametrize("n_views, method", [(2, "optimal"), (3, "reprojection")])
def test_point_covariance_matches_monte_carlo(n_views, method):
    rng = np.random.default_rng(12)
    cam, Ts = rig()
    Ts = Ts[:n_views]
    p_true = TARGET + [0.3, -0.2, 0.1]
    sigma = 0.5
    n = 4000
    p = np.tile(p_true, (n, 1))
    uv = [u + rng.normal(0, sigma, u.shape) for u in observe(cam, Ts, p)]
    est = triangulate_pixels([cam] * n_views, Ts, uv, method).p_world_m
    emp = np.cov((est - p_true).T)
    pred = point_covariance([cam] * n_views, Ts, p_true[None], sigma)[0]
    # Compare along the predicted principal axes (the depth axis is ~10x the lateral ones).
    w, U = np.linalg.eigh(pred)
    emp_w = np.einsum("ik,ij,jk->k", U, emp, U)
    assert np.allclose(emp_w, w, rtol=0.15), (emp_w, w)
    assert np.abs((est - p_true).mean(0)).max() < 4 * np.sqrt(w.max() / n) + 1e-4


def test_point_covariance_scales_with_sigma_and_needs_two_views():
    cam, Ts = rig()
    p = TARGET[None]
    c1 = point_covariance([cam] * 2, Ts[:2], p, 0.5)
    c2 = point_covariance([cam] * 2, Ts[:2], p, 1.0)
    assert np.allclose(c2, 4 * c1)
    one = point_covariance([cam] * 2, Ts[:2], p, 0.5, visible=np.array([[True], [False]]))
    assert np.isnan(one).all()
    with pytest.raises(InputError, match="sigma_px must be positive"):
        point_covariance([cam] * 2, Ts[:2], p, 0.0)


def test_rotated_rig_gives_rotated_points():
    # Geometric methods are frame-independent: moving the whole rig moves the points with it.
    # (Homogeneous DLT is not: its algebraic error depends on where the world origin is.)
    rng = np.random.default_rng(13)
    cam, Ts = rig()
    p = points(rng, 50)
    G = make_T(exp_so3([0.3, -0.5, 1.1]), [1.0, -2.0, 0.5])
    uv = [u + rng.normal(0, 0.5, u.shape) for u in observe(cam, Ts, p)]
    for m in ("midpoint", "reprojection"):
        a = triangulate_pixels([cam] * 3, Ts, uv, m).p_world_m
        b = triangulate_pixels([cam] * 3, [G @ T for T in Ts], uv, m).p_world_m
        assert np.abs(b - (a @ G[:3, :3].T + G[:3, 3])).max() < 1e-9


def test_docstring_examples():
    import doctest

    import vision.triangulation

    assert doctest.testmod(vision.triangulation).failed == 0
