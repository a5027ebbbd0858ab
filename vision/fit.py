"""Geometric fits: 2D/3D circles, planes, lines, spheres, rigid and similarity transforms, RANSAC.

Every fit returns a small frozen dataclass and raises :class:`vision.errors.EstimationError`
with a message naming the problem when the data cannot determine the model (too few points,
collinear points for a circle, coincident points for a line, ...).

The algebraic circle fits follow Al-Sharadqah & Chernov (2009), "Error analysis for circle
fitting algorithms" (Kasa, Pratt, Taubin and Hyper; Hyper is the one seed 000 uses): the
circle ``A (x² + y²) + B x + C y + D = 0`` minimises ``Aᵀ M A`` subject to ``Aᵀ N A = 1``
where ``M`` is the moment matrix of ``[z, x, y, 1]`` and ``N`` the method's constraint;
Hyper's ``N`` (``2 N_Taubin - N_Pratt``) removes the essential bias up to second order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy.optimize import least_squares

from vision.errors import EstimationError, InputError
from vision.transforms import make_T


def _points(p: Any, dim: int, name: str, min_n: int, what: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != dim:
        raise InputError(f"{name} must have shape (N, {dim}), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name} contains NaN or infinite coordinates")
    if len(p) < min_n:
        raise EstimationError(f"{what} needs at least {min_n} points, got {len(p)}")
    return p


# ============================================================================ 2D circles
@dataclass(frozen=True)
class Circle2D:
    """A circle in a plane.

    Attributes
    ----------
    center : (2,) centre, in the units of the data.
    radius : radius.
    rms : RMS of the geometric residuals ``|p - center| - radius``.
    residuals : (N,) signed geometric residuals (positive = outside).
    inliers : (N,) bool, points used for the final fit (all ``True`` unless robust).
    """

    center: np.ndarray
    radius: float
    rms: float
    residuals: np.ndarray
    inliers: np.ndarray


CircleMethod = Literal["hyper", "kasa", "pratt", "taubin", "geometric"]


def _circle_from_algebraic(A: np.ndarray, centroid: np.ndarray, scale: float) -> tuple[np.ndarray, float]:
    a, b, c, d = A
    disc = b * b + c * c - 4 * a * d
    if abs(a) < 1e-12 * max(np.abs(A).max(), 1e-300) or disc <= 0:
        raise EstimationError("circle fit: the points are (nearly) collinear; no finite circle fits them")
    center = -np.array([b, c]) / (2 * a)
    radius = np.sqrt(disc) / (2 * abs(a))
    return center * scale + centroid, float(radius * scale)


def _algebraic_circle(xy: np.ndarray, method: str) -> tuple[np.ndarray, float]:
    centroid = xy.mean(0)
    X0 = xy - centroid
    # Scale to unit RMS radius too: z = x² + y² otherwise spans many decades (mm data in m).
    scale = np.sqrt((X0**2).sum(1).mean())
    if not scale > 0:
        raise EstimationError("circle fit: all points coincide")
    X = X0 / scale
    z = (X**2).sum(1)
    zm = z.mean()  # = 1 after scaling; kept for clarity
    if method == "kasa":
        # Least squares of z = b x + c y + d (Kasa 1976): A = [1, -b, -c, -d].
        sol, *_ = np.linalg.lstsq(np.c_[X, np.ones(len(X))], z, rcond=None)
        return _circle_from_algebraic(np.array([1.0, -sol[0], -sol[1], -sol[2]]), centroid, scale)
    if method == "taubin":
        # Chernov's TaubinSVD: with centred data Taubin's constraint reduces to
        # 4 zm A² + B² + C² = 1 after the substitution D = -zm A.
        z0 = (z - zm) / (2 * np.sqrt(zm))
        _, _, Vt = np.linalg.svd(np.c_[z0, X], full_matrices=False)
        a0, b, c = Vt[-1]
        a = a0 / (2 * np.sqrt(zm))
        return _circle_from_algebraic(np.array([a, b, c, -zm * a]), centroid, scale)
    Z = np.c_[z, X, np.ones(len(X))]
    _, s, Vt = np.linalg.svd(Z, full_matrices=False)
    if s[-1] / s[0] < 1e-12:
        # Exact data: the null vector of Z is the circle for every method.
        return _circle_from_algebraic(Vt[-1], centroid, scale)
    if method == "hyper":
        Ninv = np.array([[0, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0.5, 0, 0, -2 * zm]])
    elif method == "pratt":
        Ninv = np.array([[0, 0, 0, -0.5], [0, 1, 0, 0], [0, 0, 1, 0], [-0.5, 0, 0, 0]])
    else:
        raise InputError(f"unknown circle fit method {method!r}; use hyper, kasa, pratt, taubin or geometric")
    # Chernov's HyperSVD/PrattSVD: with Y = V S Vᵀ (the square root of Zᵀ Z), the solution is
    # Y⁻¹ times the eigenvector of Y N⁻¹ Y with the smallest positive eigenvalue.
    Y = Vt.T @ np.diag(s) @ Vt
    # Y N⁻¹ Y has the inertia of N (three positive, one negative eigenvalue), so the smallest
    # non-negative eigenvalue is always the second one in ascending order. Selecting it by
    # index rather than by sign stays right when rounding makes a ~0 eigenvalue negative.
    _, E = np.linalg.eigh(Y @ Ninv @ Y)  # symmetric, ascending
    A = np.linalg.solve(Y, E[:, 1])
    return _circle_from_algebraic(A, centroid, scale)


def _circle_residuals(xy: np.ndarray, center: np.ndarray, radius: float) -> np.ndarray:
    return np.linalg.norm(xy - center, axis=1) - radius


def _geometric_circle(xy, center, radius, loss="linear", f_scale=1.0):
    def fun(x):
        return _circle_residuals(xy, x[:2], x[2])

    def jac(x):
        d = xy - x[:2]
        r = np.linalg.norm(d, axis=1, keepdims=True)
        r = np.where(r > 0, r, 1.0)
        return np.c_[-d / r, -np.ones(len(xy))]

    sol = least_squares(fun, np.r_[center, radius], jac=jac, loss=loss, f_scale=f_scale, method="trf",
                        x_scale="jac")
    return sol.x[:2], float(abs(sol.x[2]))


def fit_circle_2d(xy: np.ndarray, method: CircleMethod = "hyper") -> Circle2D:
    """Fit a circle to 2D points.

    Parameters
    ----------
    xy : (N, 2) points, N >= 3, any unit.
    method : ``"hyper"`` (default; Al-Sharadqah & Chernov 2009, unbiased to second order),
        ``"kasa"``, ``"pratt"``, ``"taubin"`` (algebraic), or ``"geometric"`` (least squares of
        the orthogonal distances, started from Hyper).

    Returns
    -------
    Circle2D

    Examples
    --------
    >>> t = np.linspace(0, np.pi, 7)
    >>> c = fit_circle_2d(np.c_[1 + 2 * np.cos(t), -1 + 2 * np.sin(t)])
    >>> np.round(c.center, 12).tolist(), round(c.radius, 12)
    ([1.0, -1.0], 2.0)
    """
    xy = _points(xy, 2, "xy", 3, "a circle fit")
    if method == "geometric":
        center, radius = _algebraic_circle(xy, "hyper")
        center, radius = _geometric_circle(xy, center, radius)
    else:
        center, radius = _algebraic_circle(xy, method)
    res = _circle_residuals(xy, center, radius)
    return Circle2D(center=np.asarray(center), radius=float(radius), rms=float(np.sqrt(np.mean(res**2))),
                    residuals=res, inliers=np.ones(len(xy), bool))


# ============================================================================ planes, lines
@dataclass(frozen=True)
class Plane:
    """A plane ``n · (p - point) = 0``.

    Attributes
    ----------
    point : (3,) centroid of the data (a point on the plane).
    normal : (3,) unit normal; sign chosen so its largest-magnitude component is positive.
    rms : RMS of the signed distances.
    max_abs : largest absolute distance.
    residuals : (N,) signed distances of the points to the plane.
    """

    point: np.ndarray
    normal: np.ndarray
    rms: float
    max_abs: float
    residuals: np.ndarray

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Signed distances (N,) of points (N, 3) to the plane."""
        return (np.asarray(p, float) - self.point) @ self.normal

    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        """Two unit vectors (3,), (3,) spanning the plane, with ``u × v = normal``."""
        return _plane_basis(self.normal)


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.eye(3)[np.argmin(np.abs(n))]
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def _canonical_sign(v: np.ndarray) -> np.ndarray:
    return v if v[np.argmax(np.abs(v))] >= 0 else -v


def fit_plane(p: np.ndarray) -> Plane:
    """Total-least-squares plane through 3D points (SVD of the centred points).

    Parameters
    ----------
    p : (N, 3) points [m], N >= 3, not all on one line.

    Returns
    -------
    Plane
    """
    p = _points(p, 3, "p", 3, "a plane fit")
    c = p.mean(0)
    _, s, Vt = np.linalg.svd(p - c, full_matrices=False)
    if s[1] <= 1e-12 * max(s[0], 1e-300):
        raise EstimationError("plane fit: the points are collinear (or coincide); the plane is undetermined")
    n = _canonical_sign(Vt[2])
    d = (p - c) @ n
    return Plane(point=c, normal=n, rms=float(np.sqrt(np.mean(d**2))), max_abs=float(np.abs(d).max()), residuals=d)


@dataclass(frozen=True)
class Line:
    """A 3D line ``point + s · direction``.

    Attributes
    ----------
    point : (3,) centroid of the data.
    direction : (3,) unit direction; largest-magnitude component positive.
    rms : RMS perpendicular distance of the points.
    residuals : (N,) perpendicular distances.
    """

    point: np.ndarray
    direction: np.ndarray
    rms: float
    residuals: np.ndarray


def fit_line(p: np.ndarray) -> Line:
    """Total-least-squares 3D line (first principal axis).

    Parameters
    ----------
    p : (N, 3) points, N >= 2, not all coincident.
    """
    p = _points(p, 3, "p", 2, "a line fit")
    c = p.mean(0)
    _, s, Vt = np.linalg.svd(p - c, full_matrices=False)
    if s[0] <= 1e-12 * max(np.abs(p).max(), 1e-300):
        raise EstimationError("line fit: all points coincide; the direction is undetermined")
    d = _canonical_sign(Vt[0])
    r = p - c
    perp = np.linalg.norm(r - np.outer(r @ d, d), axis=1)
    return Line(point=c, direction=d, rms=float(np.sqrt(np.mean(perp**2))), residuals=perp)


# ============================================================================ spheres
@dataclass(frozen=True)
class Sphere:
    """A sphere. ``residuals`` (N,) = ``|p - center| - radius`` [m]; ``rms`` their RMS."""

    center: np.ndarray
    radius: float
    rms: float
    residuals: np.ndarray


def fit_sphere(p: np.ndarray, geometric: bool = True) -> Sphere:
    """Fit a sphere to 3D points: algebraic (linear) fit, then geometric least squares.

    Parameters
    ----------
    p : (N, 3) points, N >= 4, not coplanar.
    geometric : refine the orthogonal distances with ``scipy.optimize.least_squares``.
    """
    p = _points(p, 3, "p", 4, "a sphere fit")
    c0 = p.mean(0)
    X = p - c0
    scale = np.sqrt((X**2).sum(1).mean())
    if not scale > 0:
        raise EstimationError("sphere fit: all points coincide")
    X = X / scale
    # |x|² = 2 c·x + k, linear in (c, k).
    A = np.c_[2 * X, np.ones(len(X))]
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] < 1e-10 * sv[0]:
        raise EstimationError("sphere fit: the points are coplanar; the sphere is undetermined")
    sol, *_ = np.linalg.lstsq(A, (X**2).sum(1), rcond=None)
    center = sol[:3]
    radius = np.sqrt(sol[3] + center @ center)
    center = center * scale + c0
    radius = radius * scale
    if geometric:
        def fun(x):
            return np.linalg.norm(p - x[:3], axis=1) - x[3]

        def jac(x):
            d = p - x[:3]
            r = np.linalg.norm(d, axis=1, keepdims=True)
            return np.c_[-d / np.where(r > 0, r, 1.0), -np.ones(len(p))]

        sol = least_squares(fun, np.r_[center, radius], jac=jac, x_scale="jac")
        center, radius = sol.x[:3], abs(sol.x[3])
    res = np.linalg.norm(p - center, axis=1) - radius
    return Sphere(center=center, radius=float(radius), rms=float(np.sqrt(np.mean(res**2))), residuals=res)


# ============================================================================ RANSAC
def _robust_scale(r: np.ndarray, dof: int) -> float:
    """Threshold 2.5 σ for residual norms r = |e| of isotropic Gaussian e in ``dof`` dimensions.

    σ is estimated from the median of r: the median of a chi distribution with k dof is about
    ``σ √(k (1 - 2/(9k))³)`` (Wilson-Hilferty), i.e. 0.674 σ for k = 1 (the 1.4826 MAD factor).
    The threshold is the upper 99.4 % quantile of that chi distribution (z = 2.5 in the
    Wilson-Hilferty approximation): 2.7 σ for k = 1, 3.5 σ for k = 3.
    """
    med_factor = np.sqrt(dof * (1 - 2 / (9 * dof)) ** 3)
    sigma = np.median(np.abs(r)) / med_factor
    q = np.sqrt(dof * (1 - 2 / (9 * dof) + 2.5 * np.sqrt(2 / (9 * dof))) ** 3)
    return float(max(q * sigma, 1e-12))


@dataclass(frozen=True)
class RansacResult:
    """Outcome of :func:`ransac`.

    Attributes
    ----------
    model : the model refitted on all inliers.
    inliers : (N,) bool.
    threshold : inlier threshold used (given, or derived from the LMedS scale).
    n_trials : minimal samples drawn.
    """

    model: Any
    inliers: np.ndarray
    threshold: float
    n_trials: int


def ransac(
    fit_fn: Callable[[np.ndarray], Any],
    residual_fn: Callable[[Any, np.ndarray], np.ndarray],
    data: np.ndarray,
    min_samples: int,
    threshold: float | None = None,
    *,
    max_trials: int = 1000,
    confidence: float = 0.999,
    rng: np.random.Generator | int | None = 0,
    residual_dof: int = 1,
) -> RansacResult:
    """Generic RANSAC (or LMedS when no threshold is given) with a final refit on the inliers.

    Parameters
    ----------
    fit_fn : ``fit_fn(data_subset) -> model``; may raise :class:`EstimationError` for a
        degenerate sample (that sample is skipped).
    residual_fn : ``residual_fn(model, data) -> (N,)`` absolute residuals.
    data : (N, ...) data, indexed along the first axis.
    min_samples : size of a minimal sample (3 for a circle, 3 for a rigid transform, ...).
    threshold : inlier threshold in the residual's unit. ``None``: least median of squares
        picks the sample, and the threshold comes from the median residual (Rousseeuw's
        small-sample factor ``1 + 5 / (N - p)`` times the chi-quantile rule of
        ``residual_dof``-dimensional residual norms, see ``_robust_scale``).
    max_trials, confidence : stop after ``max_trials`` or when the adaptive count for the
        given confidence is reached.
    rng : seed or generator (default fixed, so results are reproducible).
    residual_dof : dimension of the error whose norm ``residual_fn`` returns (1 for signed
        scalar residuals, 3 for 3D point distances); only used without ``threshold``.

    Returns
    -------
    RansacResult
    """
    data = np.asarray(data)
    n = len(data)
    if not 1 <= min_samples <= n:
        raise EstimationError(f"RANSAC: min_samples must be in [1, N={n}], got {min_samples}")
    rng = np.random.default_rng(rng)
    best_score, best_model = np.inf, None
    trials = 0
    needed = max_trials
    while trials < min(max_trials, needed):
        trials += 1
        idx = rng.choice(n, min_samples, replace=False)
        try:
            model = fit_fn(data[idx])
        except EstimationError:
            continue
        r = np.abs(residual_fn(model, data))
        if threshold is None:
            score = float(np.median(r**2))
        else:
            # MSAC: truncated quadratic cost, better than counting inliers at equal cost.
            score = float(np.minimum(r**2, threshold**2).sum())
        if score < best_score:
            best_score, best_model = score, model
            # Adaptive trial count from the inlier fraction of the best model so far; for
            # LMedS the fraction under the provisional threshold (always >= 1/2).
            thr = threshold if threshold is not None else (
                (1 + 5 / max(n - min_samples, 1)) * _robust_scale(r, residual_dof))
            w = np.mean(r <= thr)
            if w >= 1:
                needed = trials
            elif w > 0:
                needed = int(np.ceil(np.log(1 - confidence) / np.log(1 - w**min_samples)))
    if best_model is None:
        raise EstimationError(f"RANSAC: every one of {trials} minimal samples was degenerate")
    r = np.abs(residual_fn(best_model, data))
    if threshold is None:
        dof = max(n - min_samples, 1)
        threshold = (1 + 5 / dof) * _robust_scale(r, residual_dof)
        threshold = max(threshold, 1e-12 * max(np.abs(np.asarray(data, float)).max(), 1.0))
    inliers = r <= threshold
    if inliers.sum() < min_samples:
        raise EstimationError(f"RANSAC: only {inliers.sum()} inliers below threshold {threshold:g}")
    model = fit_fn(data[inliers])
    # One re-selection with the refitted model recovers inliers the sample model missed.
    inliers2 = np.abs(residual_fn(model, data)) <= threshold
    if inliers2.sum() >= min_samples and not np.array_equal(inliers2, inliers):
        model, inliers = fit_fn(data[inliers2]), inliers2
    return RansacResult(model=model, inliers=inliers, threshold=float(threshold), n_trials=trials)


# ============================================================================ 3D circles
@dataclass(frozen=True)
class Circle3D:
    """A circle in space.

    Attributes
    ----------
    center : (3,) [m].
    normal : (3,) unit normal of the circle's plane (largest component positive).
    radius : [m].
    flatness_m : peak-to-valley of the signed distances of the (inlier) points to the
        circle's plane, ``max - min``: an approximation of the ASME minimum-zone flatness
        from above (the minimum zone is the smallest peak-to-valley over all planes).
    radial_rms_m : RMS of the in-plane radial residuals ``ρ - radius``.
    rms_m : RMS of the full 3D distances of the points to the circle.
    residuals : (N,) 3D distance of every point to the circle [m] (outliers included).
    inliers : (N,) bool, points used for the fit.
    """

    center: np.ndarray
    normal: np.ndarray
    radius: float
    flatness_m: float
    radial_rms_m: float
    rms_m: float
    residuals: np.ndarray
    inliers: np.ndarray

    def point_at(self, angle_rad: np.ndarray) -> np.ndarray:
        """Points (N, 3) on the circle at angles about ``normal`` from an arbitrary zero."""
        u, v = _plane_basis(self.normal)
        a = np.asarray(angle_rad, dtype=float)[..., None]
        return self.center + self.radius * (np.cos(a) * u + np.sin(a) * v)


def circle_3d_components(p: np.ndarray, center: np.ndarray, normal: np.ndarray, radius: float):
    """Height above the plane (N,) and in-plane radial residual (N,) of points to a 3D circle."""
    d = np.asarray(p, float) - center
    h = d @ normal
    rho = np.linalg.norm(d - np.outer(h, normal), axis=1)
    return h, rho - radius


def _circle3d_from_params(x, n0, u0, v0):
    n = n0 + x[3] * u0 + x[4] * v0
    return x[:3], n / np.linalg.norm(n), x[5]


def _fit_circle_3d_ls(p: np.ndarray, refine_3d: bool, loss: str = "linear", f_scale: float = 1.0):
    plane = fit_plane(p)
    u, v = plane.basis()
    q = np.c_[(p - plane.point) @ u, (p - plane.point) @ v]
    c2, r = _algebraic_circle(q, "hyper")
    c2, r = _geometric_circle(q, c2, r, loss=loss, f_scale=f_scale)
    center = plane.point + c2[0] * u + c2[1] * v
    normal = plane.normal
    if refine_3d:
        # Orthogonal distance to the circle in space: residual pair (height, radial) per point,
        # whose squared norm is the squared 3D distance. Normal perturbed in its tangent plane.
        def fun(x):
            c, n, rr = _circle3d_from_params(x, normal, u, v)
            h, dr = circle_3d_components(p, c, n, rr)
            return np.r_[h, dr] if loss == "linear" else np.hypot(h, dr)

        sol = least_squares(fun, np.r_[center, 0.0, 0.0, r], loss=loss, f_scale=f_scale, x_scale="jac")
        center, normal, r = _circle3d_from_params(sol.x, normal, u, v)
    return center, _canonical_sign(normal), float(abs(r))


def _circle_through_3_points(p: np.ndarray):
    a, b, c = p
    ab, ac = b - a, c - a
    n = np.cross(ab, ac)
    nn = n @ n
    if nn < 1e-24 * max((ab @ ab) * (ac @ ac), 1e-300):
        raise EstimationError("three collinear points define no circle")
    center = a + (np.cross(n, ab) * (ac @ ac) + np.cross(ac, n) * (ab @ ab)) / (2 * nn)
    return center, n / np.sqrt(nn), float(np.linalg.norm(a - center))


def fit_circle_3d(
    p: np.ndarray,
    *,
    refine_3d: bool = True,
    robust: bool | Literal["ransac", "huber", "soft_l1"] = False,
    threshold_m: float | None = None,
    rng: np.random.Generator | int | None = 0,
) -> Circle3D:
    """Fit a circle to 3D points (e.g. a crane-tip trajectory or a bearing edge).

    Steps: total-least-squares plane; project into the plane; 2D Hyper fit refined by
    geometric least squares; then (``refine_3d``) a full 3D orthogonal-distance refinement
    of centre, normal and radius.

    Parameters
    ----------
    p : (N, 3) points [m], N >= 3, not collinear.
    refine_3d : run the 3D geometric refinement (recommended; costs a few ms).
    robust : ``False``; ``True`` or ``"ransac"`` = RANSAC over 3-point circles (LMedS when
        ``threshold_m`` is None) and a refit on the inliers; ``"huber"`` / ``"soft_l1"`` =
        M-estimator via ``least_squares`` loss with scale ``threshold_m`` (default: 2.5 robust
        sigma, re-estimated over a few passes); inliers are then the points within the scale.
    threshold_m : inlier threshold / loss scale [m].
    rng : seed for RANSAC.

    Returns
    -------
    Circle3D
    """
    p = _points(p, 3, "p", 3, "a 3D circle fit")
    if robust is True or robust == "ransac":
        def fit_fn(s):
            if len(s) == 3:
                return _circle_through_3_points(s)
            return _fit_circle_3d_ls(s, refine_3d)

        def res_fn(m, s):
            return np.hypot(*circle_3d_components(s, *m))

        rr = ransac(fit_fn, res_fn, p, 3, threshold_m, rng=rng, residual_dof=2)
        (center, normal, radius), inliers = rr.model, rr.inliers
    elif robust in ("huber", "soft_l1"):
        model = _fit_circle_3d_ls(p, refine_3d)
        # Without a given scale, re-estimate it from the residuals of each pass: the first,
        # non-robust fit is pulled by the outliers and its residual median is too large.
        for _ in range(1 if threshold_m is not None else 4):
            r = np.hypot(*circle_3d_components(p, *model))
            scale = threshold_m if threshold_m is not None else _robust_scale(r, 2)
            model = _fit_circle_3d_ls(p, True, loss=robust, f_scale=scale)
        center, normal, radius = model
        r = np.hypot(*circle_3d_components(p, *model))
        if threshold_m is None:
            scale = _robust_scale(r, 2)
        inliers = r <= scale
    elif robust is False:
        center, normal, radius = _fit_circle_3d_ls(p, refine_3d)
        inliers = np.ones(len(p), bool)
    else:
        raise InputError(f"robust must be False, True, 'ransac', 'huber' or 'soft_l1', got {robust!r}")
    normal = _canonical_sign(normal)
    h, dr = circle_3d_components(p, center, normal, radius)
    dist = np.hypot(h, dr)
    hi, dri, di = h[inliers], dr[inliers], dist[inliers]
    return Circle3D(
        center=np.asarray(center, float),
        normal=normal,
        radius=float(radius),
        flatness_m=float(hi.max() - hi.min()),
        radial_rms_m=float(np.sqrt(np.mean(dri**2))),
        rms_m=float(np.sqrt(np.mean(di**2))),
        residuals=dist,
        inliers=inliers,
    )


# ============================================================================ transforms
@dataclass(frozen=True)
class RigidTransform:
    """``B ≈ T A``: T (4, 4) rigid; residuals (N,) = ``|T A_i - B_i|``; rms their (weighted) RMS."""

    T: np.ndarray
    rms: float
    residuals: np.ndarray
    inliers: np.ndarray

    def apply(self, A: np.ndarray) -> np.ndarray:
        return np.asarray(A, float) @ self.T[:3, :3].T + self.T[:3, 3]


@dataclass(frozen=True)
class SimilarityTransform:
    """``B ≈ scale · R A + t`` with ``T = [[R, t], [0, 1]]`` (rigid part) and ``scale`` > 0."""

    T: np.ndarray
    scale: float
    rms: float
    residuals: np.ndarray

    def apply(self, A: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(A, float) @ self.T[:3, :3].T + self.T[:3, 3]


def _kabsch(A, B, w, with_scale=False):
    w = w / w.sum()
    ca, cb = w @ A, w @ B
    X, Y = A - ca, B - cb
    H = (X * w[:, None]).T @ Y  # Σ w a bᵀ
    U, s, Vt = np.linalg.svd(H)
    # The sign fix picks the best proper rotation when the points are (nearly) coplanar or
    # noisy enough that the unconstrained optimum is a reflection.
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    scale = 1.0
    if with_scale:
        var_a = (w * (X**2).sum(1)).sum()
        scale = float(np.trace(np.diag(s) @ D) / var_a)
    return R, cb - scale * R @ ca, scale, s


def _check_pairs(A, B, weights):
    A = _points(A, 3, "A", 1, "a point-set transform")
    B = _points(B, 3, "B", 1, "a point-set transform")
    if A.shape != B.shape:
        raise InputError(f"A and B must have the same shape (N, 3), got {A.shape} and {B.shape}")
    w = np.ones(len(A)) if weights is None else np.asarray(weights, float).ravel()
    if w.shape != (len(A),) or np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
        raise InputError(f"weights must be {len(A)} non-negative numbers with a positive sum")
    if (w > 0).sum() < 3:
        raise EstimationError(f"a 3D transform needs at least 3 weighted points, got {(w > 0).sum()}")
    return A, B, w


def _check_rank(A, w, what):
    X = (A - (w / w.sum()) @ A)[w > 0]
    s = np.linalg.svd(X, compute_uv=False)
    if s[1] <= 1e-9 * max(s[0], 1e-300):
        raise EstimationError(f"{what}: the points are collinear (or coincide); the rotation is undetermined")


def rigid_transform(
    A: np.ndarray,
    B: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    robust: None | Literal["huber", "ransac"] = None,
    threshold_m: float | None = None,
    rng: np.random.Generator | int | None = 0,
) -> RigidTransform:
    """Least-squares rigid transform between corresponding point sets (Kabsch).

    Parameters
    ----------
    A, B : (N, 3) corresponding points, N >= 3 not collinear; finds ``T`` with
        ``B_i ≈ R A_i + t``, so ``T`` is ``T_b_a`` when A is in frame a and B in frame b.
    weights : (N,) non-negative weights.
    robust : ``None``; ``"huber"`` = iteratively reweighted Kabsch with Huber weights on the
        residual norms (rotation invariant M-estimator), scale ``threshold_m`` (default 2.5
        robust sigma); ``"ransac"`` = RANSAC over 3-point samples (LMedS without threshold).
    threshold_m : Huber scale / RANSAC inlier threshold [m].

    Returns
    -------
    RigidTransform (``inliers``: residual <= threshold for robust fits, else all True).
    """
    A, B, w = _check_pairs(A, B, weights)
    _check_rank(A, w, "rigid_transform")

    def solve(Aa, Bb, ww):
        R, t, _, _ = _kabsch(Aa, Bb, ww)
        return make_T(R, t)

    def resid(T, AB):
        a, b = AB[:, :3], AB[:, 3:]
        return np.linalg.norm(a @ T[:3, :3].T + T[:3, 3] - b, axis=1)

    inliers = w > 0
    if robust is None:
        T = solve(A, B, w)
    elif robust == "huber":
        T = solve(A, B, w)
        r = resid(T, np.c_[A, B])
        k = threshold_m
        for _ in range(100):
            if threshold_m is None:
                # Re-estimated each pass (IRLS with a MAD-type scale).
                k = _robust_scale(r[w > 0], 3)
            hw = np.where(r <= k, 1.0, k / np.maximum(r, 1e-300))
            T_new = solve(A, B, w * hw)
            r = resid(T_new, np.c_[A, B])
            done = np.abs(T_new - T).max() < 1e-13
            T = T_new
            if done:
                break
        inliers = (r <= k) & (w > 0)
    elif robust == "ransac":
        AB = np.c_[A, B]

        def fit_fn(s):
            _check_rank(s[:, :3], np.ones(len(s)), "rigid_transform sample")
            return solve(s[:, :3], s[:, 3:], np.ones(len(s)))

        rr = ransac(fit_fn, resid, AB[w > 0], 3, threshold_m, rng=rng, residual_dof=3)
        T = solve(A[w > 0][rr.inliers], B[w > 0][rr.inliers], w[w > 0][rr.inliers])
        inliers = np.zeros(len(A), bool)
        inliers[np.flatnonzero(w > 0)[rr.inliers]] = True
    else:
        raise InputError(f"robust must be None, 'huber' or 'ransac', got {robust!r}")
    r = resid(T, np.c_[A, B])
    wi = w * inliers
    return RigidTransform(T=T, rms=float(np.sqrt((wi * r**2).sum() / wi.sum())), residuals=r, inliers=inliers)


def similarity_transform(A: np.ndarray, B: np.ndarray, weights: np.ndarray | None = None) -> SimilarityTransform:
    """Least-squares similarity ``B ≈ s R A + t`` (Umeyama 1991).

    Parameters
    ----------
    A, B : (N, 3) corresponding points, N >= 3 not collinear.
    weights : (N,) non-negative weights.
    """
    A, B, w = _check_pairs(A, B, weights)
    _check_rank(A, w, "similarity_transform")
    R, t, s, _ = _kabsch(A, B, w, with_scale=True)
    r = np.linalg.norm(s * A @ R.T + t - B, axis=1)
    return SimilarityTransform(T=make_T(R, t), scale=s, rms=float(np.sqrt((w * r**2).sum() / w.sum())),
                               residuals=r)

