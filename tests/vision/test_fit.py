import cv2
import numpy as np
import pytest
import scipy.linalg
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vision.errors import EstimationError, InputError
from vision.fit import (
    fit_circle_2d,
    fit_circle_3d,
    fit_line,
    fit_plane,
    fit_sphere,
    ransac,
    rigid_transform,
    similarity_transform,
)
from vision.transforms import make_T

METHODS = ["hyper", "kasa", "pratt", "taubin", "geometric"]


def arc(rng, n, center, radius, span=np.pi, noise=0.0):
    t = rng.uniform(0, span, n)
    return np.c_[center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)] + rng.normal(0, noise, (n, 2))


def circle_3d_points(rng, n, center, R, radius, span=2 * np.pi, noise=0.0):
    t = rng.uniform(0, span, n)
    local = np.c_[radius * np.cos(t), radius * np.sin(t), np.zeros(n)]
    return local @ R.T + center + rng.normal(0, noise, (n, 3))


# ============================================================================ 2D circles
@pytest.mark.parametrize("method", METHODS)
def test_circle_2d_exact(method):
    rng = np.random.default_rng(0)
    xy = arc(rng, 50, (0.31, -0.72), 0.45, span=1.0)  # a short arc is the hard case
    c = fit_circle_2d(xy, method)
    assert np.abs(c.center - [0.31, -0.72]).max() < 1e-9
    assert c.radius == pytest.approx(0.45, abs=1e-9)
    assert c.rms < 1e-9 and c.inliers.all()


def test_circle_2d_algebraic_fits_solve_the_papers_eigenproblems():
    # Independent check: the generalised eigenproblem M A = η N A with the constraint matrices
    # of Al-Sharadqah & Chernov (2009) for centred data, solved by scipy.linalg.eig.
    rng = np.random.default_rng(1)
    xy = arc(rng, 80, (2.0, 1.0), 1.5, span=2.0, noise=0.03)
    c = xy.mean(0)
    X = xy - c
    z = (X**2).sum(1)
    zm = z.mean()
    Z = np.c_[z, X, np.ones(len(X))]
    M = Z.T @ Z / len(X)
    N = {
        "pratt": np.array([[0, 0, 0, -2], [0, 1, 0, 0], [0, 0, 1, 0], [-2, 0, 0, 0.0]]),
        "taubin": np.array([[4 * zm, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0.0]]),
        "hyper": np.array([[8 * zm, 0, 0, 2], [0, 1, 0, 0], [0, 0, 1, 0], [2, 0, 0, 0.0]]),
    }
    for name, Nm in N.items():
        w, V = scipy.linalg.eig(M, Nm)
        w = w.real
        ok = np.isfinite(w) & (w > 0)
        a, b, cc, d = V[:, np.flatnonzero(ok)[np.argmin(w[ok])]].real
        center = -np.array([b, cc]) / (2 * a) + c
        radius = np.sqrt(b * b + cc * cc - 4 * a * d) / (2 * abs(a))
        fit = fit_circle_2d(xy, name)
        assert np.abs(fit.center - center).max() < 1e-9, name
        assert fit.radius == pytest.approx(radius, abs=1e-9), name
    # Kasa is the linear least squares of z = b x + c y + d.
    sol = np.linalg.lstsq(np.c_[xy, np.ones(len(xy))], (xy**2).sum(1), rcond=None)[0]
    kasa = fit_circle_2d(xy, "kasa")
    assert np.allclose(kasa.center, sol[:2] / 2, atol=1e-9)
    assert kasa.radius == pytest.approx(np.sqrt(sol[2] + sol[:2] @ sol[:2] / 4), abs=1e-9)


def test_circle_2d_geometric_minimises_orthogonal_distances():
    rng = np.random.default_rng(2)
    xy = arc(rng, 60, (0.0, 0.0), 1.0, span=2.5, noise=0.05)
    geo = fit_circle_2d(xy, "geometric")
    for m in ("hyper", "kasa", "pratt", "taubin"):
        assert geo.rms <= fit_circle_2d(xy, m).rms + 1e-15
    # Perturbing the geometric optimum never lowers the RMS.
    for d in ([1e-3, 0, 0], [0, -1e-3, 0], [0, 0, 1e-3]):
        r = np.linalg.norm(xy - geo.center - d[:2], axis=1) - (geo.radius + d[2])
        assert np.sqrt(np.mean(r**2)) >= geo.rms


def test_hyper_is_less_biased_than_kasa_on_short_noisy_arcs():
    # The statistical claim of the paper: on a short arc, Kasa shrinks the radius heavily,
    # Hyper (essential bias removed) does not.
    rng = np.random.default_rng(3)
    est = {"hyper": [], "kasa": []}
    for _ in range(300):
        xy = arc(rng, 30, (0, 0), 1.0, span=np.pi / 2, noise=0.05)
        for m in est:
            est[m].append(fit_circle_2d(xy, m).radius)
    bias = {m: np.mean(v) - 1.0 for m, v in est.items()}
    assert bias["kasa"] < -0.05
    assert abs(bias["hyper"]) < abs(bias["kasa"]) / 3


def test_circle_2d_errors():
    with pytest.raises(EstimationError, match="at least 3 points"):
        fit_circle_2d(np.zeros((2, 2)))
    with pytest.raises(EstimationError, match="collinear"):
        fit_circle_2d(np.c_[np.arange(10.0), 2 * np.arange(10.0) + 1])
    with pytest.raises(EstimationError, match="coincide"):
        fit_circle_2d(np.ones((5, 2)))
    with pytest.raises(InputError, match=r"xy must have shape \(N, 2\)"):
        fit_circle_2d(np.zeros((5, 3)))
    with pytest.raises(InputError, match="NaN"):
        fit_circle_2d(np.array([[0, 1], [1, 0], [np.nan, 0.0]]))
    with pytest.raises(InputError, match="unknown circle fit method"):
        fit_circle_2d(arc(np.random.default_rng(0), 10, (0, 0), 1, noise=0.01), "best")


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(-100, 100), cy=st.floats(-100, 100), r=st.floats(1e-3, 50),
    start=st.floats(0, 2 * np.pi), span=st.floats(0.5, 2 * np.pi), seed=st.integers(0, 2**31),
    method=st.sampled_from(METHODS),
)
def test_circle_2d_recovers_random_circles(cx, cy, r, start, span, seed, method):
    t = start + np.random.default_rng(seed).uniform(0, span, 12)
    xy = np.c_[cx + r * np.cos(t), cy + r * np.sin(t)]
    assume(np.ptp(t) > 0.3)
    c = fit_circle_2d(xy, method)
    tol = 1e-7 * (r + abs(cx) + abs(cy))
    assert np.abs(c.center - [cx, cy]).max() < tol
    assert abs(c.radius - r) < tol


@settings(max_examples=30, deadline=None)
@given(angle=st.floats(-np.pi, np.pi), tx=st.floats(-10, 10), ty=st.floats(-10, 10),
       seed=st.integers(0, 2**31), method=st.sampled_from(METHODS))
def test_circle_2d_is_invariant_under_rigid_motion(angle, tx, ty, seed, method):
    # All five fits are invariant under translations and rotations of the data (Chernov).
    rng = np.random.default_rng(seed)
    xy = arc(rng, 25, (0.4, 0.2), 0.8, span=2.0, noise=0.02)
    Rm = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    a = fit_circle_2d(xy, method)
    b = fit_circle_2d(xy @ Rm.T + [tx, ty], method)
    assert np.abs(b.center - (Rm @ a.center + [tx, ty])).max() < 1e-8
    assert b.radius == pytest.approx(a.radius, abs=1e-9)


# ============================================================================ planes, lines, spheres
def test_plane_exact_noisy_and_agrees_with_opencv_pca():
    rng = np.random.default_rng(4)
    n_true = np.array([0.2, -0.3, 0.9])
    n_true /= np.linalg.norm(n_true)
    u = np.cross(n_true, [1, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n_true, u)
    ab = rng.uniform(-1, 1, (200, 2))
    p = [0.5, 1.0, 2.0] + ab[:, :1] * u + ab[:, 1:] * v
    pl = fit_plane(p)
    assert abs(abs(pl.normal @ n_true) - 1) < 1e-14 and pl.rms < 1e-12 and pl.max_abs < 1e-12
    noisy = p + rng.normal(0, 0.01, (200, 1)) * n_true
    pl = fit_plane(noisy)
    assert pl.rms == pytest.approx(0.01, rel=0.15)
    assert np.allclose(pl.residuals, pl.distance(noisy)) and pl.max_abs == np.abs(pl.residuals).max()
    # OpenCV's PCA: the plane normal is the eigenvector of the smallest eigenvalue.
    mean, vecs, _ = cv2.PCACompute2(noisy, mean=None)
    assert np.allclose(mean.ravel(), pl.point, atol=1e-12)
    assert abs(abs(vecs[2] @ pl.normal) - 1) < 1e-12
    bu, bv = pl.basis()
    assert np.allclose(np.cross(bu, bv), pl.normal)


def test_line_agrees_with_opencv_fitline():
    rng = np.random.default_rng(5)
    d_true = np.array([0.3, 0.9, -0.2]) / np.linalg.norm([0.3, 0.9, -0.2])
    p = [1, 2, 3] + rng.uniform(-2, 2, (100, 1)) * d_true + rng.normal(0, 0.01, (100, 3))
    ln = fit_line(p)
    ref = cv2.fitLine(p.astype(np.float32), cv2.DIST_L2, 0, 0.01, 0.01).ravel()
    assert abs(abs(ref[:3] @ ln.direction) - 1) < 1e-6  # float32 inside OpenCV
    assert np.allclose(ref[3:], ln.point, atol=1e-5)
    assert ln.rms == pytest.approx(0.01 * np.sqrt(2), rel=0.2)
    exact = fit_line([1, 2, 3] + np.linspace(-1, 1, 5)[:, None] * d_true)
    assert exact.rms < 1e-14 and abs(exact.direction @ d_true - 1) < 1e-14


def test_sphere_exact_and_noisy():
    rng = np.random.default_rng(6)
    dirs = rng.normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs = dirs[dirs[:, 2] > 0.3]  # a cap, not the whole sphere
    c, r = np.array([0.1, -0.2, 1.5]), 0.0254
    s = fit_sphere(c + r * dirs)
    assert np.abs(s.center - c).max() < 1e-12 and abs(s.radius - r) < 1e-12
    s = fit_sphere(c + (r + rng.normal(0, 1e-5, (len(dirs), 1))) * dirs)
    assert np.abs(s.center - c).max() < 2e-5 and abs(s.radius - r) < 2e-5
    assert s.rms == pytest.approx(1e-5, rel=0.2)


def test_plane_line_sphere_errors():
    with pytest.raises(EstimationError, match="collinear"):
        fit_plane(np.outer(np.arange(5.0), [1, 2, 3]))
    with pytest.raises(EstimationError, match="at least 3 points"):
        fit_plane(np.zeros((2, 3)))
    with pytest.raises(EstimationError, match="coincide"):
        fit_line(np.ones((4, 3)))
    with pytest.raises(EstimationError, match="coplanar"):
        fit_sphere(np.c_[np.random.default_rng(0).normal(size=(10, 2)), np.zeros(10)])
    with pytest.raises(InputError, match=r"p must have shape \(N, 3\)"):
        fit_plane(np.zeros((5, 2)))


@settings(max_examples=30, deadline=None)
@given(rv=st.lists(st.floats(-3, 3), min_size=3, max_size=3), t=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
       seed=st.integers(0, 2**31))
def test_plane_line_sphere_are_invariant_under_rigid_motion(rv, t, seed):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rv).as_matrix()
    p = rng.normal(size=(30, 3)) * [1.0, 0.5, 0.05]
    q = p @ R.T + t
    a, b = fit_plane(p), fit_plane(q)
    assert abs(abs(b.normal @ (R @ a.normal)) - 1) < 1e-9 and b.rms == pytest.approx(a.rms, rel=1e-8)
    a, b = fit_line(p), fit_line(q)
    assert abs(abs(b.direction @ (R @ a.direction)) - 1) < 1e-9
    cap = p / np.linalg.norm(p, axis=1, keepdims=True) + rng.normal(0, 0.01, p.shape)
    a, b = fit_sphere(cap), fit_sphere(cap @ R.T + t)
    assert np.abs(b.center - (R @ a.center + t)).max() < 1e-9 and b.radius == pytest.approx(a.radius, rel=1e-9)


# ============================================================================ 3D circles
def test_circle_3d_exact_with_refinement_on_and_off():
    rng = np.random.default_rng(7)
    R = Rotation.from_rotvec([0.4, -0.8, 0.3]).as_matrix()
    c = np.array([1.0, 2.0, 0.5])
    p = circle_3d_points(rng, 100, c, R, 3.2, span=np.pi)
    for refine in (False, True):
        f = fit_circle_3d(p, refine_3d=refine)
        assert np.abs(f.center - c).max() < 1e-9
        assert abs(abs(f.normal @ R[:, 2]) - 1) < 1e-12
        assert f.radius == pytest.approx(3.2, abs=1e-9)
        assert f.flatness_m < 1e-9 and f.rms_m < 1e-9 and f.inliers.all()
    on = f.point_at(np.linspace(0, 6, 7))
    assert np.abs(np.linalg.norm(on - c, axis=1) - 3.2).max() < 1e-9


def test_circle_3d_flatness_is_peak_to_valley_and_3d_refinement_helps():
    rng = np.random.default_rng(8)
    R = Rotation.from_rotvec([1.0, 0.2, -0.5]).as_matrix()
    c = np.array([0.0, 0.0, 1.0])
    p = circle_3d_points(rng, 350, c, R, 3.0, span=np.pi * 0.8)
    local = (p - c) @ R
    wobble = 0.004 * np.sin(5 * np.arctan2(local[:, 1], local[:, 0]))  # 8 mm peak to valley
    p = p + wobble[:, None] * R[:, 2] + rng.normal(0, 0.002, p.shape)
    f = fit_circle_3d(p)
    h = (p - f.center) @ f.normal
    assert f.flatness_m == pytest.approx(h.max() - h.min(), abs=1e-15)
    assert 0.008 < f.flatness_m < 0.03
    assert abs(f.radius - 3.0) < 2e-3 and np.abs(f.center - c).max() < 5e-3
    # The 3D refinement minimises the summed squared 3D distances, never worse than plane+2D.
    f0 = fit_circle_3d(p, refine_3d=False)
    assert f.rms_m <= f0.rms_m + 1e-15
    assert np.allclose(f.residuals, np.hypot(h, np.linalg.norm(p - f.center - np.outer(h, f.normal), axis=1) - f.radius))


@pytest.mark.parametrize("robust", [True, "huber", "soft_l1"])
def test_circle_3d_robust_against_outliers(robust):
    rng = np.random.default_rng(9)
    R = Rotation.from_rotvec([0.3, 0.3, 0.3]).as_matrix()
    c = np.array([0.5, -1.0, 2.0])
    p = circle_3d_points(rng, 300, c, R, 2.7, noise=0.002)
    out = rng.choice(300, 30, replace=False)
    p[out] += rng.uniform(0.1, 0.5, (30, 1)) * rng.choice([-1, 1], (30, 3))
    plain = fit_circle_3d(p)
    f = fit_circle_3d(p, robust=robust)
    assert np.abs(f.center - c).max() < 2e-3 and abs(f.radius - 2.7) < 2e-3
    assert np.abs(f.center - c).max() < np.abs(plain.center - c).max() / 3
    # Outliers are the moved points that ended up far (> 10 σ) from the true circle.
    local = (p - c) @ R
    d_true = np.hypot(local[:, 2], np.hypot(local[:, 0], local[:, 1]) - 2.7)
    truth_in = np.ones(300, bool)
    truth_in[out] = False
    assert f.inliers[truth_in].mean() > 0.97 and not f.inliers[d_true > 0.02].any()
    assert f.flatness_m < 0.03  # from inliers only


def test_circle_3d_errors():
    with pytest.raises(EstimationError, match="collinear"):
        fit_circle_3d(np.outer(np.linspace(0, 1, 10), [1, 1, 0]))
    with pytest.raises(EstimationError, match="at least 3 points"):
        fit_circle_3d(np.zeros((2, 3)))
    with pytest.raises(InputError, match="robust must be"):
        fit_circle_3d(circle_3d_points(np.random.default_rng(0), 10, np.zeros(3), np.eye(3), 1.0), robust="l1")


@settings(max_examples=25, deadline=None)
@given(rv=st.lists(st.floats(-3, 3), min_size=3, max_size=3), c=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
       r=st.floats(0.05, 5), span=st.floats(1.0, 2 * np.pi), seed=st.integers(0, 2**31))
def test_circle_3d_recovers_random_circles(rv, c, r, span, seed):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rv).as_matrix()
    p = circle_3d_points(rng, 20, np.array(c), R, r, span=span)
    assume(np.linalg.svd(p - p.mean(0), compute_uv=False)[1] > 0.05 * r)
    f = fit_circle_3d(p)
    assert np.abs(f.center - c).max() < 1e-7 * (1 + r)
    assert abs(f.radius - r) < 1e-7 * (1 + r)
    assert abs(abs(f.normal @ R[:, 2]) - 1) < 1e-9


# ============================================================================ transforms
def test_kabsch_exact_and_agrees_with_scipy_align_vectors():
    rng = np.random.default_rng(10)
    R = Rotation.from_rotvec([0.5, -1.2, 2.0]).as_matrix()
    t = np.array([0.3, -2.0, 1.0])
    A = rng.normal(size=(40, 3))
    B = A @ R.T + t
    rt = rigid_transform(A, B)
    assert np.abs(rt.T - make_T(R, t)).max() < 1e-12 and rt.rms < 1e-12
    w = rng.uniform(0.1, 2, 40)
    Bn = B + rng.normal(0, 0.01, B.shape)
    rt = rigid_transform(A, Bn, w)
    # scipy solves the same weighted Wahba problem on centred vectors.
    ca, cb = w @ A / w.sum(), w @ Bn / w.sum()
    ref, _ = Rotation.align_vectors(Bn - cb, A - ca, weights=w)
    assert np.abs(rt.T[:3, :3] - ref.as_matrix()).max() < 1e-10
    assert np.allclose(rt.T[:3, 3], cb - ref.as_matrix() @ ca, atol=1e-10)
    assert np.allclose(rt.apply(A), A @ rt.T[:3, :3].T + rt.T[:3, 3])


def test_kabsch_never_returns_a_reflection():
    rng = np.random.default_rng(11)
    A = rng.normal(size=(20, 3))
    B = A * [1, 1, -1]  # a mirror image: the best proper rotation, not the reflection
    T = rigid_transform(A, B).T
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    # Coplanar points are fine (3 is the minimum).
    P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    assert np.abs(rigid_transform(P, P @ R.T).T[:3, :3] - R).max() < 1e-12


def test_umeyama_similarity():
    rng = np.random.default_rng(12)
    R = Rotation.from_rotvec([-0.7, 0.1, 0.4]).as_matrix()
    A = rng.normal(size=(30, 3))
    B = 2.5 * A @ R.T + [1, 2, 3]
    s = similarity_transform(A, B)
    assert s.scale == pytest.approx(2.5, abs=1e-12)
    assert np.abs(s.T - make_T(R, [1, 2, 3])).max() < 1e-12
    assert np.abs(s.apply(A) - B).max() < 1e-12
    # Scale from noisy data is close to the truth.
    s = similarity_transform(A, B + rng.normal(0, 0.01, B.shape))
    assert abs(s.scale - 2.5) < 5e-3


@pytest.mark.parametrize("robust", ["huber", "ransac"])
def test_rigid_transform_robust(robust):
    rng = np.random.default_rng(13)
    R = Rotation.from_rotvec([0.2, 0.9, -0.4]).as_matrix()
    t = np.array([1.0, 0.0, -1.0])
    A = rng.uniform(-1, 1, (100, 3))
    B = A @ R.T + t + rng.normal(0, 1e-3, (100, 3))
    out = rng.choice(100, 15, replace=False)
    B[out] += rng.uniform(0.2, 1.0, (15, 3))
    plain = rigid_transform(A, B)
    rt = rigid_transform(A, B, robust=robust)
    err = np.abs(rt.T - make_T(R, t)).max()
    assert err < 2e-3 and err < np.abs(plain.T - make_T(R, t)).max() / 5
    assert not rt.inliers[out].any() and rt.inliers.sum() >= 80


def test_transform_errors():
    A = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.raises(InputError, match="same shape"):
        rigid_transform(A, A[:4])
    with pytest.raises(EstimationError, match="at least 3"):
        rigid_transform(A[:2], A[:2])
    with pytest.raises(EstimationError, match="collinear"):
        rigid_transform(np.outer(np.arange(4.0), [1, 0, 0]), np.outer(np.arange(4.0), [0, 1, 0]))
    with pytest.raises(InputError, match="weights must be"):
        rigid_transform(A, A, weights=-np.ones(5))
    with pytest.raises(InputError, match="robust must be"):
        rigid_transform(A, A, robust="tukey")


@settings(max_examples=40, deadline=None)
@given(q=st.lists(st.floats(-1, 1), min_size=4, max_size=4), t=st.lists(st.floats(-10, 10), min_size=3, max_size=3),
       scale=st.floats(0.01, 100), seed=st.integers(0, 2**31))
def test_kabsch_and_umeyama_recover_random_transforms(q, t, scale, seed):
    assume(np.linalg.norm(q) > 0.1)
    R = Rotation.from_quat(q).as_matrix()
    A = np.random.default_rng(seed).normal(size=(10, 3))
    rt = rigid_transform(A, A @ R.T + t)
    assert np.abs(rt.T - make_T(R, t)).max() < 1e-9
    st_ = similarity_transform(A, scale * A @ R.T + t)
    assert st_.scale == pytest.approx(scale, rel=1e-9)
    assert np.abs(st_.T - make_T(R, t)).max() < 1e-8 * (1 + max(abs(v) for v in t))


# ============================================================================ RANSAC
def test_generic_ransac_fits_a_2d_line_with_outliers():
    rng = np.random.default_rng(14)
    x = rng.uniform(-1, 1, 200)
    y = 0.5 * x - 0.2 + rng.normal(0, 0.01, 200)
    y[:60] = rng.uniform(-2, 2, 60)
    data = np.c_[x, y]

    def fit(d):
        if np.ptp(d[:, 0]) < 1e-12:
            raise EstimationError("vertical sample")
        return np.polyfit(d[:, 0], d[:, 1], 1)

    def res(m, d):
        return d[:, 1] - np.polyval(m, d[:, 0])

    for thr in (0.03, None):  # RANSAC with a threshold, LMedS without
        r = ransac(fit, res, data, 2, thr)
        assert np.allclose(r.model, [0.5, -0.2], atol=0.01)
        assert r.inliers[60:].mean() > 0.95 and r.inliers[:60].mean() < 0.1
        assert r.n_trials >= 1 and r.threshold > 0
    with pytest.raises(EstimationError, match="min_samples"):
        ransac(fit, res, data, 0)


def test_docstring_examples():
    import doctest

    import vision.fit

    assert doctest.testmod(vision.fit).failed == 0
