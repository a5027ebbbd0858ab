"""Triangulation of points seen by two or more calibrated cameras (pure computation, vectorised).

Methods
-------
- :func:`triangulate_midpoint`: the midpoint of the common perpendicular of two rays, seed 002
  section II.B, equations 5-6: solve ``g1 v1 + t1 - (g2 v2 + t2) + g3 v3 = 0`` with
  ``v3 = v1 × v2``, then ``P = ½ (g1 v1 + t1 + g2 v2 + t2)``; the ray gap is ``|g3 v3|``.
- :func:`triangulate_rays`: the N-view generalisation (point closest to all rays in the least
  squares sense).
- :func:`triangulate_dlt`: linear homogeneous DLT on normalised coordinates.
- :func:`triangulate_optimal_two_view`: Lindstrom (2010) "Triangulation made easy": corrects
  the two observations to satisfy the epipolar constraint exactly with the (near) minimal
  image displacement, then intersects the corrected rays.
- :func:`refine_reprojection`: Gauss-Newton minimisation of the pixel reprojection error
  over any number of views (the maximum-likelihood point under isotropic pixel noise).
- :func:`triangulate_pixels`: all of the above from distorted pixels and camera poses.
- :func:`point_covariance`: first-order covariance of a point from pixel noise.

Frames: ``T_world_cam`` maps camera coordinates to the common frame ("world"); rays, centres
and points are in that frame [m]. Pixels follow OpenCV (``vision.camera``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from vision.camera import CameraModel
from vision.errors import InputError
from vision.transforms import invert_T

# Rays whose directions' sine of angle is below this are treated as parallel: the midpoint
# solve divides by sin^2, which amplifies pixel noise beyond any use for such pairs.
PARALLEL_SIN = 1e-9


def _vec3(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.shape[-1] != 3 or a.ndim > 2:
        raise InputError(f"{name} must have shape (3,) or (N, 3), got {a.shape}")
    return a


def triangulate_midpoint(
    c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray, *, return_scales: bool = False
):
    """Midpoint of the common perpendicular of two rays (seed 002, equations 5-6).

    Parameters
    ----------
    c1, c2 : (3,) or (N, 3) ray origins (camera centres ``t1``, ``t2``) in a common frame [m].
    d1, d2 : (3,) or (N, 3) ray directions ``v1``, ``v2`` in the same frame (any length).
    return_scales : also return the ray parameters ``g1``, ``g2`` (the depths along ``d1``,
        ``d2`` in units of their lengths; negative means the point is behind that origin).

    Returns
    -------
    p : (N, 3) midpoint [m]; NaN for (near-)parallel rays.
    gap_m : (N,) length of the common perpendicular ``|g3 v3|`` [m]; ``inf`` for parallel rays.
    g1, g2 : (N,) only with ``return_scales``.

    Examples
    --------
    >>> p, gap = triangulate_midpoint([0, 0, 0], [[0, 0, 1]], [1, 0, 0], [[-1, 0, 1]])
    >>> p.round(12).tolist(), gap.tolist()
    ([[0.0, 0.0, 1.0]], [0.0])
    """
    c1, d1, c2, d2 = (_vec3(a, n) for a, n in ((c1, "c1"), (d1, "d1"), (c2, "c2"), (d2, "d2")))
    c1, d1, c2, d2 = np.broadcast_arrays(*(np.atleast_2d(a) for a in (c1, d1, c2, d2)))
    v3 = np.cross(d1, d2)
    v3_sq = np.einsum("ij,ij->i", v3, v3)
    norms_sq = np.einsum("ij,ij->i", d1, d1) * np.einsum("ij,ij->i", d2, d2)
    parallel = ~(v3_sq > PARALLEL_SIN**2 * norms_sq)  # also catches NaN input
    v3_sq_s = np.where(parallel, 1.0, v3_sq)
    # Equation 5 is the 3x3 system [v1, -v2, v3] g = t2 - t1; Cramer's rule with the scalar
    # triple products gives each g in closed form, vectorised over all points.
    w = c2 - c1
    g1 = np.einsum("ij,ij->i", np.cross(w, d2), v3) / v3_sq_s
    g2 = np.einsum("ij,ij->i", np.cross(w, d1), v3) / v3_sq_s
    p1 = c1 + g1[:, None] * d1
    p2 = c2 + g2[:, None] * d2
    p = 0.5 * (p1 + p2)  # equation 6
    gap = np.linalg.norm(p1 - p2, axis=1)
    p[parallel] = np.nan
    gap[parallel] = np.inf
    g1[parallel] = np.nan
    g2[parallel] = np.nan
    if return_scales:
        return p, gap, g1, g2
    return p, gap


def triangulate_rays(
    centres: np.ndarray, dirs: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Point closest to V rays in the (weighted) least-squares sense, for N points at once.

    Minimises ``sum_v w_v |(I - d_v d_vᵀ)(p - c_v)|²`` (squared perpendicular distances).
    For two rays with equal weights this is exactly the midpoint of equations 5-6.

    Parameters
    ----------
    centres : (V, 3) ray origins (camera centres) [m], or (V, N, 3) per point.
    dirs : (V, N, 3) ray directions (normalised here). A NaN direction drops that view
        for that point.
    weights : (V,) or (V, N) non-negative weights, default 1.

    Returns
    -------
    p : (N, 3) [m]; NaN where fewer than two usable, non-parallel views remain.
    rms_m : (N,) weighted RMS perpendicular distance of ``p`` to its rays [m].
    """
    dirs = np.asarray(dirs, dtype=float)
    if dirs.ndim != 3 or dirs.shape[-1] != 3:
        raise InputError(f"dirs must have shape (V, N, 3), got {dirs.shape}")
    V, N, _ = dirs.shape
    centres = np.asarray(centres, dtype=float)
    if centres.shape == (V, 3):
        centres = np.broadcast_to(centres[:, None, :], (V, N, 3))
    elif centres.shape != (V, N, 3):
        raise InputError(f"centres must have shape ({V}, 3) or ({V}, {N}, 3), got {centres.shape}")
    w = np.ones((V, N)) if weights is None else np.broadcast_to(
        np.asarray(weights, float).reshape((V, -1)), (V, N)
    ).copy()
    d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    valid = np.all(np.isfinite(d), -1) & np.all(np.isfinite(centres), -1) & (w > 0)
    w = np.where(valid, w, 0.0)
    d = np.where(valid[..., None], d, 0.0)
    c = np.where(valid[..., None], centres, 0.0)
    proj = np.eye(3) - d[..., :, None] * d[..., None, :]  # (V, N, 3, 3)
    A = np.einsum("vn,vnij->nij", w, proj)
    b = np.einsum("vn,vnij,vnj->ni", w, proj, c)
    # Parallel rays make A rank 2: test its conditioning instead of letting solve blow up.
    ev = np.linalg.eigvalsh(A)  # ascending
    ok = (valid.sum(0) >= 2) & (ev[:, 0] > PARALLEL_SIN**2 * np.maximum(ev[:, 2], 1e-300))
    A_s = np.where(ok[:, None, None], A, np.eye(3))
    p = np.linalg.solve(A_s, b[..., None])[..., 0]
    r = p[None] - c
    perp = r - np.einsum("vni,vni->vn", r, d)[..., None] * d
    dist_sq = np.einsum("vni,vni->vn", perp, perp)
    wsum = w.sum(0)
    rms = np.sqrt((w * dist_sq).sum(0) / np.where(wsum > 0, wsum, 1.0))
    p[~ok] = np.nan
    rms[~ok] = np.nan
    return p, rms


def triangulate_dlt(P: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation from V views, vectorised over N points.

    Each view contributes the rows ``x P[2] - P[0]`` and ``y P[2] - P[1]``; the point is the
    right singular vector of the smallest singular value (as ``cv2.triangulatePoints``).

    Parameters
    ----------
    P : (V, 3, 4) normalised-camera projection matrices ``[R | t]`` = ``T_cam_world[:3]``.
    xy : (V, N, 2) undistorted normalised image coordinates. A view with NaN coordinates is
        left out for that point.

    Returns
    -------
    p : (N, 3) in the frame of ``P`` (world) [m]; NaN with fewer than two views or for a
        point at infinity.
    """
    P = np.asarray(P, dtype=float)
    xy = np.asarray(xy, dtype=float)
    if P.ndim != 3 or P.shape[1:] != (3, 4):
        raise InputError(f"P must have shape (V, 3, 4), got {P.shape}")
    if xy.ndim != 3 or xy.shape[0] != P.shape[0] or xy.shape[2] != 2:
        raise InputError(f"xy must have shape ({P.shape[0]}, N, 2), got {xy.shape}")
    V, N, _ = xy.shape
    valid = np.all(np.isfinite(xy), -1)  # (V, N)
    x = np.where(valid, xy[..., 0], 0.0)
    y = np.where(valid, xy[..., 1], 0.0)
    rows_x = x[..., None] * P[:, None, 2, :] - P[:, None, 0, :]  # (V, N, 4)
    rows_y = y[..., None] * P[:, None, 2, :] - P[:, None, 1, :]
    # Zero rows for missing views leave the null space untouched.
    rows_x = np.where(valid[..., None], rows_x, 0.0)
    rows_y = np.where(valid[..., None], rows_y, 0.0)
    A = np.concatenate([rows_x, rows_y], 0).transpose(1, 0, 2)  # (N, 2V, 4)
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        p = X[:, :3] / X[:, 3:4]
    bad = (valid.sum(0) < 2) | (np.abs(X[:, 3]) < 1e-12)
    p[bad] = np.nan
    return p


def _essential(T_world_cam1: np.ndarray, T_world_cam2: np.ndarray) -> np.ndarray:
    """E with ``x2ᵀ E x1 = 0`` for homogeneous normalised coordinates."""
    T21 = invert_T(T_world_cam2) @ T_world_cam1
    R, t = T21[:3, :3], T21[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def correct_matches(F: np.ndarray, x1: np.ndarray, x2: np.ndarray, iterations: int = 3):
    """Lindstrom (2010) correction of matches so that ``x2ᵀ F x1 = 0`` exactly.

    Each step moves both points along the current epipolar-line normals by the exact root of
    the (quadratic) epipolar constraint, measured from the *original* observations; the
    normals are then re-evaluated at the corrected points. Two steps are Lindstrom's
    ``niter2``, which already agrees with the Hartley-Sturm optimum (``cv2.correctMatches``)
    to far below any pixel noise; the constraint holds to rounding after every step.

    Parameters
    ----------
    F : (3, 3) fundamental (or essential) matrix in the coordinates of ``x1``, ``x2``.
    x1, x2 : (N, 2) inhomogeneous image coordinates.
    iterations : number of correction steps (>= 1).

    Returns
    -------
    x1c, x2c : (N, 2) corrected coordinates.
    """
    x1 = np.asarray(x1, dtype=float)
    x2 = np.asarray(x2, dtype=float)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], 1)
    # Lindstrom's x, x' with constraint xᵀ E x' = 0 are our x2, x1 with E = F.
    Et = F[:2, :2]
    n = h1 @ F[:2, :].T  # S F x1, (N, 2): normal of the epipolar constraint w.r.t. x2
    n1 = h2 @ F[:, :2]  # S Fᵀ x2: w.r.t. x1
    c = np.einsum("ni,ij,nj->n", h2, F, h1)
    m, m1 = n, n1
    dx2 = np.zeros_like(x2)
    dx1 = np.zeros_like(x1)
    for _ in range(max(1, iterations)):
        a = np.einsum("ni,ij,nj->n", m, Et, m1)
        b = 0.5 * (np.einsum("ni,ni->n", m, n) + np.einsum("ni,ni->n", m1, n1))
        disc = np.sqrt(np.maximum(b * b - a * c, 0.0))
        # The root of a λ² - 2b λ + c = 0 nearest zero, in the cancellation-free form.
        lam = c / (b + disc)
        dx2 = lam[:, None] * m
        dx1 = lam[:, None] * m1
        m = n - dx1 @ Et.T
        m1 = n1 - dx2 @ Et
    return x1 - dx1, x2 - dx2


def triangulate_optimal_two_view(
    T_world_cam1: np.ndarray,
    T_world_cam2: np.ndarray,
    xy1: np.ndarray,
    xy2: np.ndarray,
    *,
    f1_px: tuple[float, float] = (1.0, 1.0),
    f2_px: tuple[float, float] = (1.0, 1.0),
    iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optimal two-view triangulation (Lindstrom 2010, "Triangulation made easy").

    The observations are first corrected (:func:`correct_matches`) to satisfy the epipolar
    constraint exactly with minimal displacement; the corrected rays then intersect, and the
    intersection is computed with equations 5-6.

    Parameters
    ----------
    T_world_cam1, T_world_cam2 : (4, 4) camera poses.
    xy1, xy2 : (N, 2) undistorted normalised coordinates in camera 1 and 2.
    f1_px, f2_px : (fx, fy) focal lengths [px]: the displacement is minimised in coordinates
        scaled by these, i.e. in (undistorted) pixels. The default minimises it in
        normalised coordinates.
    iterations : correction steps (2 = Lindstrom's niter2).

    Returns
    -------
    p_world_m : (N, 3); NaN where either observation is NaN.
    xy1_corrected, xy2_corrected : (N, 2) corrected normalised coordinates.
    """
    xy1 = np.asarray(xy1, dtype=float).reshape(-1, 2)
    xy2 = np.asarray(xy2, dtype=float).reshape(-1, 2)
    if xy1.shape != xy2.shape:
        raise InputError(f"xy1 and xy2 must have the same shape (N, 2), got {xy1.shape} and {xy2.shape}")
    s1 = np.asarray(f1_px, dtype=float)
    s2 = np.asarray(f2_px, dtype=float)
    E = _essential(T_world_cam1, T_world_cam2)
    # F in scaled coordinates u = s * x: F = S2^-T E S1^-1 with S = diag(sx, sy, 1).
    F = E / np.append(s2, 1.0)[:, None] / np.append(s1, 1.0)[None, :]
    u1c, u2c = correct_matches(F, xy1 * s1, xy2 * s2, iterations)
    xy1c, xy2c = u1c / s1, u2c / s2
    c1, c2 = T_world_cam1[:3, 3], T_world_cam2[:3, 3]
    d1 = np.concatenate([xy1c, np.ones((len(xy1c), 1))], 1) @ T_world_cam1[:3, :3].T
    d2 = np.concatenate([xy2c, np.ones((len(xy2c), 1))], 1) @ T_world_cam2[:3, :3].T
    p, _ = triangulate_midpoint(c1, d1, c2, d2)
    return p, xy1c, xy2c


# ---------------------------------------------------------------------------- pixels level
def _projection_jacobian(
    camera: CameraModel, T_cam_world: np.ndarray, p_world_m: np.ndarray, step_m: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and their Jacobian d(uv)/dp (N, 2, 3) by central differences.

    The step is relative to the depth so the truncation error stays ~1e-10 px at any range.
    """
    p = np.asarray(p_world_m, dtype=float).reshape(-1, 3)
    n = len(p)
    depth = np.abs(p @ T_cam_world[2, :3] + T_cam_world[2, 3])
    h = step_m * np.maximum(depth, 1e-3)
    # One projection call for the point and its six perturbations (the call overhead
    # dominates for the few points of a frame).
    offsets = np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])  # (7, 3)
    q = p[None] + offsets[:, None, :] * h[None, :, None]  # (7, N, 3)
    uv_all = camera.project_world(T_cam_world, q.reshape(-1, 3)).reshape(7, n, 2)
    J = ((uv_all[1:4] - uv_all[4:7]) / (2 * h[None, :, None])).transpose(1, 2, 0)  # (N, 2, 3)
    return uv_all[0], J


def _check_views(cameras, T_world_cams, uv_px=None) -> None:
    V = len(cameras)
    if len(T_world_cams) != V or (uv_px is not None and len(uv_px) != V):
        raise InputError(
            f"cameras, T_world_cams{' and uv_px' if uv_px is not None else ''} must have one entry "
            f"per view, got {V}, {len(T_world_cams)}" + (f", {len(uv_px)}" if uv_px is not None else "")
        )
    for i, T in enumerate(T_world_cams):
        if np.shape(T) != (4, 4):
            raise InputError(f"T_world_cams[{i}] must be a 4x4 transform, got shape {np.shape(T)}")


def refine_reprojection(
    cameras: list[CameraModel],
    T_world_cams: list[np.ndarray],
    uv_px: list[np.ndarray],
    p0_world_m: np.ndarray,
    iterations: int = 5,
    tol_m: float = 1e-12,
) -> np.ndarray:
    """Gauss-Newton minimisation of the summed squared pixel reprojection error, per point.

    Parameters
    ----------
    cameras, T_world_cams : V camera models and poses.
    uv_px : V arrays (N, 2) of observed (distorted) pixels; NaN = not seen in that view.
    p0_world_m : (N, 3) start points (e.g. from DLT).
    iterations : maximum Gauss-Newton steps (converges quadratically; 3-5 are plenty).
    tol_m : stop early once no point moves by more than this [m].

    Returns
    -------
    p_world_m : (N, 3) refined points; NaN where the start is NaN or fewer than two views.
    """
    _check_views(cameras, T_world_cams, uv_px)
    p = np.array(p0_world_m, dtype=float, copy=True)
    T_cam_worlds = [invert_T(np.asarray(T, float)) for T in T_world_cams]
    obs = [np.asarray(u, dtype=float).reshape(-1, 2) for u in uv_px]
    for _ in range(iterations):
        H = np.zeros((len(p), 3, 3))
        g = np.zeros((len(p), 3))
        for cam, Tcw, uv in zip(cameras, T_cam_worlds, obs, strict=True):
            pred, J = _projection_jacobian(cam, Tcw, p)
            r = pred - uv
            use = np.all(np.isfinite(r), -1) & np.all(np.isfinite(J), (-1, -2))
            r = np.where(use[:, None], r, 0.0)
            J = np.where(use[:, None, None], J, 0.0)
            H += np.einsum("nki,nkj->nij", J, J)
            g += np.einsum("nki,nk->ni", J, r)
        ok = np.linalg.det(H) > 0
        H_s = np.where(ok[:, None, None], H, np.eye(3))
        step = np.linalg.solve(H_s, g[..., None])[..., 0]
        p = np.where(ok[:, None], p - step, np.nan)
        if not np.nanmax(np.abs(np.where(ok[:, None], step, 0.0)), initial=0.0) > tol_m:
            break
    return p


Method = Literal["midpoint", "dlt", "optimal", "reprojection"]


@dataclass(frozen=True)
class Triangulated:
    """Triangulated points and their quality.

    Attributes
    ----------
    p_world_m : (N, 3) points in the world frame [m]; NaN where not determined.
    residual : (N,) method residual, unit given by ``residual_kind``:
        ``"ray_gap_m"`` (two-view midpoint: length of the common perpendicular),
        ``"ray_rms_m"`` (midpoint with > 2 views: RMS distance to the rays), or
        ``"reproj_rms_px"`` (DLT / optimal / reprojection: RMS reprojection error over views).
    residual_kind : str, see ``residual``.
    reproj_err_px : (N,) largest reprojection error over the views that saw the point [px];
        ``inf`` when the point lies behind one of those cameras (a wrong match), NaN when
        the point is undetermined.
    n_views : (N,) number of views with a finite observation of each point.
    """

    p_world_m: np.ndarray
    residual: np.ndarray
    residual_kind: str
    reproj_err_px: np.ndarray
    n_views: np.ndarray


def reprojection_errors(
    cameras: list[CameraModel], T_world_cams: list[np.ndarray], uv_px: list[np.ndarray], p_world_m: np.ndarray
) -> np.ndarray:
    """Reprojection error norms (V, N) [px]; NaN where a view has no observation."""
    _check_views(cameras, T_world_cams, uv_px)
    p = np.asarray(p_world_m, dtype=float).reshape(-1, 3)
    out = []
    for cam, T, uv in zip(cameras, T_world_cams, uv_px, strict=True):
        pred = cam.project_world(invert_T(np.asarray(T, float)), p)
        out.append(np.linalg.norm(pred - np.asarray(uv, float).reshape(-1, 2), axis=-1))
    return np.stack(out)


def triangulate_pixels(
    cameras: list[CameraModel],
    T_world_cams: list[np.ndarray],
    uv_px: list[np.ndarray],
    method: Method = "midpoint",
) -> Triangulated:
    """Triangulate N points from their distorted pixel observations in V >= 2 views.

    Parameters
    ----------
    cameras : V camera models.
    T_world_cams : V (4, 4) camera poses in the world frame.
    uv_px : V arrays (N, 2) of OpenCV pixels of the same N points (row i = point i in every
        view); NaN marks a point not seen by that view.
    method : ``"midpoint"`` (seed 002 eq. 5-6; least-squares midpoint for > 2 views),
        ``"dlt"``, ``"optimal"`` (Lindstrom, two views only, minimises undistorted-pixel
        error) or ``"reprojection"`` (DLT then Gauss-Newton on the distorted pixel error).

    Returns
    -------
    Triangulated

    Examples
    --------
    >>> from vision.transforms import look_at, invert_T
    >>> cam = CameraModel.from_fov(1626, 1236, 2727.0)
    >>> Ts = [look_at([0, 0, 0], [2, 5, 0]), look_at([4, 0, 0], [2, 5, 0])]
    >>> p = np.array([[2.0, 5.0, 0.1]])
    >>> uv = [cam.project_world(invert_T(T), p) for T in Ts]
    >>> r = triangulate_pixels([cam, cam], Ts, uv, "optimal")
    >>> r.p_world_m.round(9).tolist(), r.residual_kind
    ([[2.0, 5.0, 0.1]], 'reproj_rms_px')
    """
    _check_views(cameras, T_world_cams, uv_px)
    V = len(cameras)
    if V < 2:
        raise InputError(f"triangulation needs at least two views, got {V}")
    uvs = []
    for i, u in enumerate(uv_px):
        u = np.asarray(u, dtype=float)
        if u.ndim != 2 or u.shape[1] != 2:
            raise InputError(f"uv_px[{i}] must have shape (N, 2), got {u.shape}")
        uvs.append(u)
    N = len(uvs[0])
    if any(len(u) != N for u in uvs):
        raise InputError(f"uv_px must all have the same N, got {[len(u) for u in uvs]}")
    Ts = [np.asarray(T, dtype=float) for T in T_world_cams]
    seen = np.stack([np.all(np.isfinite(u), -1) for u in uvs])  # (V, N)
    xy = np.full((V, N, 2), np.nan)
    for v, (cam, u) in enumerate(zip(cameras, uvs, strict=True)):
        if seen[v].any():
            xy[v, seen[v]] = cam.undistort_normalized(u[seen[v]])
    n_views = seen.sum(0)

    if method == "midpoint":
        dirs = np.concatenate([xy, np.ones((V, N, 1))], -1)
        dirs = np.einsum("vij,vnj->vni", np.stack([T[:3, :3] for T in Ts]), dirs)
        centres = np.stack([T[:3, 3] for T in Ts])
        if V == 2:
            p, residual = triangulate_midpoint(centres[0], dirs[0], centres[1], dirs[1])
            kind = "ray_gap_m"
        else:
            p, residual = triangulate_rays(centres, dirs)
            kind = "ray_rms_m"
    elif method in ("dlt", "reprojection"):
        P = np.stack([invert_T(T)[:3] for T in Ts])
        p = triangulate_dlt(P, xy)
        if method == "reprojection":
            p = refine_reprojection(cameras, Ts, uvs, p)
        kind = "reproj_rms_px"
    elif method == "optimal":
        if V != 2:
            raise InputError(f"method 'optimal' is two-view only, got {V} views; use 'reprojection'")
        p, _, _ = triangulate_optimal_two_view(
            Ts[0], Ts[1], xy[0], xy[1],
            f1_px=(cameras[0].fx, cameras[0].fy), f2_px=(cameras[1].fx, cameras[1].fy),
        )
        kind = "reproj_rms_px"
    else:
        raise InputError(f"unknown triangulation method {method!r}; use midpoint, dlt, optimal or reprojection")

    p[n_views < 2] = np.nan
    err = reprojection_errors(cameras, Ts, uvs, p)  # (V, N)
    with np.errstate(invalid="ignore"):
        # A point behind a camera that saw it has no reprojection: report inf, not NaN, so the
        # max over views cannot hide it.
        err_seen = np.where(seen, np.where(np.isfinite(err), err, np.inf), np.nan)
        err_seen[:, ~np.isfinite(p).all(1)] = np.nan
        all_nan = np.all(np.isnan(err_seen), 0)
        safe = np.where(all_nan[None], 0.0, err_seen)
        reproj_max = np.where(all_nan, np.nan, np.nanmax(safe, 0))
        if kind == "reproj_rms_px":
            residual = np.where(all_nan, np.nan, np.sqrt(np.nanmean(safe**2, 0)))
    residual = np.where(n_views >= 2, residual, np.nan)
    return Triangulated(p_world_m=p, residual=residual, residual_kind=kind, reproj_err_px=reproj_max, n_views=n_views)


def point_covariance(
    cameras: list[CameraModel],
    T_world_cams: list[np.ndarray],
    p_world_m: np.ndarray,
    sigma_px: float,
    visible: np.ndarray | None = None,
) -> np.ndarray:
    """First-order covariance (N, 3, 3) [m²] of triangulated points from isotropic pixel noise.

    ``Cov = (Σ_v J_vᵀ J_v / σ²)⁻¹`` with ``J_v = d(uv_v)/dp`` (2x3, central differences of
    ``CameraModel.project_world``, including distortion). This is the covariance of the
    maximum-likelihood (reprojection-error minimising) estimate; the midpoint and DLT are
    close to it for well-conditioned geometry.

    Parameters
    ----------
    cameras, T_world_cams : V camera models and poses (``T_world_cam``).
    p_world_m : (N, 3) points [m].
    sigma_px : standard deviation of each pixel coordinate [px].
    visible : optional (V, N) bool, which views observed each point (default: all views in
        which the point projects in front of the camera).

    Returns
    -------
    cov : (N, 3, 3); NaN where fewer than two views constrain the point.
    """
    _check_views(cameras, T_world_cams)
    if not sigma_px > 0:
        raise InputError(f"sigma_px must be positive, got {sigma_px}")
    p = np.asarray(p_world_m, dtype=float).reshape(-1, 3)
    info = np.zeros((len(p), 3, 3))
    for v, (cam, T) in enumerate(zip(cameras, T_world_cams, strict=True)):
        _, J = _projection_jacobian(cam, invert_T(np.asarray(T, float)), p)
        use = np.all(np.isfinite(J), (-1, -2))
        if visible is not None:
            use &= np.asarray(visible, bool)[v]
        J = np.where(use[:, None, None], J, 0.0)
        info += np.einsum("nki,nkj->nij", J, J) / sigma_px**2
    ev = np.linalg.eigvalsh(info)
    ok = ev[:, 0] > 1e-12 * np.maximum(ev[:, 2], 1e-300)
    cov = np.linalg.inv(np.where(ok[:, None, None], info, np.eye(3)))
    cov[~ok] = np.nan
    return cov
