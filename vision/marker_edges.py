"""Edge-line refinement of marker corners: the default ``"subpix"`` of :mod:`vision.markers`.

Lines are fitted to sub-pixel points of the four outer edges of each marker's black border (the
crossings of intensity profiles across each edge between its dark and bright plateau) and the
corners are the intersections of neighbouring lines (:func:`_edge_corners`). Where a marker's
profiles do not reach both plateaus (:func:`_plateau_slope`: a blur that is wide against the
white margin, as on ChArUco close-ups), the crossings sit inside the edges and a blur model is
fitted to each side instead (:func:`_model_edge_corners`). All markers of a frame are done at
once (vectorised NumPy plus one ``cv2.remap`` per pass). Pure computation, no I/O.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtr, ndtri

_EDGE_SAMPLES = 16  # profiles per side
_EDGE_STEPS = 17  # samples per profile
# fixed sample positions (fractions along a side, offsets across it in reaches)
_EDGE_T = np.linspace(0.15, 0.85, _EDGE_SAMPLES)
_PLATEAU_T = np.linspace(0.15, 0.85, 8)
_EDGE_OFF = np.linspace(-1.0, 1.0, _EDGE_STEPS)[None, :]
_NEXT = [1, 2, 3, 0]  # the next corner of each corner
_NORMAL_SIGN = np.array([1.0, -1.0])  # (d_y, -d_x) = d[::-1] * this: a side's normal


def _weighted_lines(P: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted total-least-squares lines: points (L, S, 2), weights (L, S) -> centroids, directions (L, 2)."""
    sw = w.sum(1, keepdims=True)
    c = (P * w[..., None]).sum(1) / sw
    Q = P - c[:, None, :]
    sxx = (w * Q[..., 0] ** 2).sum(1)
    syy = (w * Q[..., 1] ** 2).sum(1)
    sxy = (w * Q[..., 0] * Q[..., 1]).sum(1)
    theta = 0.5 * np.arctan2(2 * sxy, sxx - syy)  # principal axis of each 2x2 scatter matrix
    return c, np.stack([np.cos(theta), np.sin(theta)], -1)


def _row_median(x: np.ndarray, valid: np.ndarray, at=None) -> np.ndarray:
    """Median of the valid entries of each row of (L, S) -> (L, 1) (np.nanmedian is 10x slower).
    ``at``: :func:`_median_at` of ``valid``, when already computed."""
    rows, lo_i, hi_i, some = _median_at(valid) if at is None else at
    srt = np.sort(np.where(valid, x, np.inf), axis=1)
    return np.where(some, (srt[rows, lo_i] + srt[rows, hi_i]) / 2, 0.0)[:, None]


def _median_at(valid: np.ndarray):
    """Where the row medians of :func:`_row_median` sit for the mask ``valid`` (L, S): (rows,
    lower index, upper index, row has a valid entry)."""
    k = valid.sum(1)
    return np.arange(len(valid)), np.maximum((k - 1) // 2, 0), np.maximum(k // 2, 0), k > 0


def _reach(module: np.ndarray) -> np.ndarray:
    """Half length [px] of the crossing profiles: 0.6 module in and out (border and quiet zone), 1.5-6 px."""
    return np.minimum(np.maximum(0.6 * module, 1.5), 6.0)  # np.clip, without its dispatch cost


def _sides(quads: np.ndarray, cells: int):
    """Per side of each quad: length (M, 4), unit direction and outward normal (M, 4, 2); module (M,) [px]."""
    nxt = quads[:, _NEXT]
    vec = nxt - quads
    side = np.sqrt((vec**2).sum(-1))
    d = vec / np.maximum(side, 1e-9)[..., None]
    # Shoelace area: positive for OpenCV's clockwise order; flip the normals of any other quad.
    area = (quads[..., 0] * nxt[..., 1] - nxt[..., 0] * quads[..., 1]).sum(1)
    # outward normals (d_y, -d_x) for clockwise corners (y down), times the orientation's sign
    n = d[..., ::-1] * (np.where(area < 0, -1.0, 1.0)[:, None, None] * _NORMAL_SIGN)
    return side, d, n, side.sum(1) / 4 / cells  # .mean(1): the same division, less dispatch


def _profiles(img, quads, side, d, n, t, off):
    """Intensity profiles across every side (bilinear, one ``cv2.remap``).

    At fractions ``t`` (S,) along each side, at offsets ``off`` (M, P) [px] along its outward
    normal; returns the profiles (M * 4 * S, P) float32 and their base points (M, 4, S, 2).
    """
    P = off.shape[1]
    base = quads[:, :, None, :] + (t[None, None, :, None] * side[..., None, None]) * d[:, :, None, :]
    o = off[:, None, None, :]
    maps = []
    for k in (0, 1):  # the sample points' x and y, each computed as base + off * n, then float32
        m = np.empty(base.shape[:3] + (P,), np.float32)
        np.add(base[..., k, None], o * n[:, :, None, None, k], out=m, casting="same_kind")
        maps.append(m.reshape(-1, P))
    return cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float32), base


def _intersect(c: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Corners (M, 4, 2) where the lines (point c, direction dirs; (M, 4, 2) each) of neighbouring sides meet.

    Corner k = side k-1 meets side k: ca + x da = cb + y db, x = cross(cb - ca, db) / cross(da, db);
    also returns the cross products (M, 4) (near 0: parallel sides).
    """
    ca, da = c[:, [3, 0, 1, 2]], dirs[:, [3, 0, 1, 2]]
    den = da[..., 0] * dirs[..., 1] - da[..., 1] * dirs[..., 0]
    wv = c - ca
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (wv[..., 0] * dirs[..., 1] - wv[..., 1] * dirs[..., 0]) / den
    return ca + x[..., None] * da, den


def _plateau_slope(img: np.ndarray, quads: np.ndarray, cells: int) -> np.ndarray:
    """How far the crossing profiles of each marker are from flat at their ends, (M,).

    The median over a marker's profiles of the larger change over the outermost fifth of either
    end, as a fraction of the step: near 0 where both plateaus are reached (the 50 % crossing is
    then unbiased), large where the blur is wide against the quiet zone.
    """
    if len(quads) == 0:
        return np.zeros(0)
    P = _EDGE_STEPS
    q = P // 5
    side, d, n, module = _sides(quads, cells)
    off = _EDGE_OFF * _reach(module)[:, None]
    prof, _ = _profiles(img, quads, side, d, n, _PLATEAU_T, off)
    step = np.maximum(prof[:, -q:].sum(1) / q - prof[:, :q].sum(1) / q, 1.0)  # the means
    tail = np.maximum(np.abs(prof[:, -1] - prof[:, -q]), np.abs(prof[:, q - 1] - prof[:, 0])) / step
    tail = tail.reshape(len(quads), -1)
    return _row_median(tail, np.ones(tail.shape, bool))[:, 0]  # np.median per row, cheaper here


def _edge_corners(img: np.ndarray, quads: np.ndarray, cells: int, level: float = 0.5,
                  max_move_modules: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Edge-line refinement of contour corners, all markers at once.

    Parameters
    ----------
    img : (rows, cols) uint8.
    quads : (M, 4, 2) contour corners, clockwise in the image (OpenCV order).
    cells : cells per marker side, border included.
    level : edge level as a fraction from the dark to the bright plateau.
    max_move_modules : a corner moving further than this (in modules, at least 2 px) fails.

    Returns
    -------
    corners : (M, 4, 2) refined corners (the input where it failed).
    ok : (M,) bool, refinement succeeded.
    """
    M = len(quads)
    S, P = _EDGE_SAMPLES, _EDGE_STEPS
    side, d, n, module = _sides(quads, cells)
    reach = _reach(module)
    off = _EDGE_OFF * reach[:, None]  # (M, P) offsets along the normal [px]
    prof, base = _profiles(img, quads, side, d, n, _EDGE_T, off)
    q = P // 5
    lo = prof[:, :q].sum(1) / q  # the means of the ends (float32, as .mean: the same rounding)
    hi = prof[:, -q:].sum(1) / q
    half = lo + level * (hi - lo)
    above = prof >= half[:, None]
    idx = np.argmax(above, axis=1)  # first sample at or above the mid level, from inside out
    rows = np.arange(len(prof))
    i1 = np.minimum(np.maximum(idx, 1), P - 1)  # np.clip's dispatch costs more than the work here
    a, b = prof[rows, i1 - 1], prof[rows, i1]
    step = np.repeat(2 * reach / (P - 1), 4 * S)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.repeat(off[:, 0], 4 * S) + (i1 - 1 + (half - a) / (b - a)) * step
    good = ((hi - lo) > 20.0) & (idx > 0) & np.isfinite(e)
    e = np.where(good, e, 0.0)
    edge = base.reshape(-1, 2) + e[:, None] * np.repeat(n.reshape(-1, 2), S, axis=0)
    edge = edge.reshape(M * 4, S, 2)
    w = good.reshape(M * 4, S).astype(float)
    c, dirs = _weighted_lines(edge, np.maximum(w, 1e-12))
    for _ in range(2):
        # Drop points more than 3 robust sigmas off their line, refit.
        r = ((edge - c[:, None, :]) * (dirs[:, None, ::-1] * _NORMAL_SIGN[::-1])).sum(-1)  # across the line
        valid = w > 0
        at = _median_at(valid)
        med = _row_median(r, valid, at)
        dev = np.abs(r - med)
        keep = valid & (dev <= np.maximum(3 * 1.4826 * _row_median(dev, valid, at), 0.05))
        if np.array_equal(keep, valid):
            break
        w = keep.astype(float)
        c, dirs = _weighted_lines(edge, np.maximum(w, 1e-12))
    enough = (w.reshape(M, 4, S).sum(-1) >= 4).all(1)
    new, den = _intersect(c.reshape(M, 4, 2), dirs.reshape(M, 4, 2))
    moved = np.sqrt(((new - quads) ** 2).sum(-1)).max(1)
    ok = (
        enough
        & (module >= 2.5)
        & (side.min(1) >= 8)
        & (np.abs(den).min(1) > 1e-3)
        & np.isfinite(new).all((1, 2))
        & (moved <= np.maximum(max_move_modules * module, 2.0))
    )
    return np.where(ok[:, None, None], new, quads), ok


def _grow_one_module(quads: np.ndarray, cells: int) -> np.ndarray:
    """Quads taken as the inner outline of the black border (cells - 2 modules wide) -> the outer one."""
    inner = np.array([[1, 1], [cells - 1, 1], [cells - 1, cells - 1], [1, cells - 1]], np.float32)
    outer = np.array([[0, 0], [cells, 0], [cells, cells], [0, cells]], np.float64).reshape(-1, 1, 2)
    out = quads.copy()
    for m, q in enumerate(quads):
        H = cv2.getPerspectiveTransform(inner, q.astype(np.float32))
        out[m] = cv2.perspectiveTransform(outer, H).reshape(4, 2)
    return out


#: Profiles per side, samples per profile and their span (in modules, inwards and outwards from
#: the edge) of :func:`_model_edge_corners`. The span covers the black border (one module) and
#: a ChArUco board's white margin (0.75 module at the common marker fraction 0.8) with the drop
#: to the next black square; longer profiles reach the inner bits or the next marker.
_MODEL_SAMPLES, _MODEL_STEPS = 16, 24
_MODEL_SPAN = (0.75, 1.1)
_MODEL_ITERS = 10
_SATURATED_DN = 254.0
_INV_SQRT_2PI = 1.0 / np.sqrt(2.0 * np.pi)


def _ring_model(p: np.ndarray, x: np.ndarray, tau: np.ndarray):
    """Blurred edge of a black border followed by a white band of width w that drops by a fraction k.

    I(x) = lo(tau) + A(tau) [Phi((x - e) / s) - k Phi((x - e - w) / s)], e = a + b tau, with
    p = (a, b, log s, log w, logit k, lo0, lo1, A0, A1) per side; returns the model (L, N) and
    its Jacobian (L, N, 9).
    """
    a, b, ls, lw, lk, lo0, lo1, a0, a1 = (p[:, i : i + 1] for i in range(9))
    s, w, k = np.exp(ls), np.exp(lw), 1.0 / (1.0 + np.exp(-lk))
    z1 = (x - a - b * tau) / s
    z2 = z1 - w / s
    F1, F2 = ndtr(z1), ndtr(z2)
    f1, f2 = _INV_SQRT_2PI * np.exp(-0.5 * z1**2), _INV_SQRT_2PI * np.exp(-0.5 * z2**2)
    amp = a0 + a1 * tau
    shape = F1 - k * F2
    J = np.empty(z1.shape + (9,))
    J[..., 0] = de = amp * (k * f2 - f1) / s
    J[..., 1] = de * tau
    J[..., 2] = amp * (k * f2 * z2 - f1 * z1)
    J[..., 3] = amp * k * f2 * w / s
    J[..., 4] = -amp * F2 * k * (1 - k)
    J[..., 5] = 1.0
    J[..., 6] = tau
    J[..., 7] = shape
    J[..., 8] = shape * tau
    return lo0 + lo1 * tau + amp * shape, J


def _model_edge_corners(img: np.ndarray, quads: np.ndarray, cells: int, level: float = 0.5,
                        max_move_modules: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Corners from a blur model fitted to each side's intensity profiles (all markers at once).

    The 50 % crossing of :func:`_edge_corners` is unbiased only where the profile reaches both
    plateaus. On close-ups of a ChArUco board (pycamset_cam3_20x20) the white margin between a
    marker's border and the next black square is 0.75 module wide and the blur sigma 1-6 px, up
    to a third of it: the margin never reaches white, and the crossing sits up to 1-2 px inside
    the edge, by an amount that changes with the defocus across the view (which a homography
    cannot absorb). Here each side gets one least-squares fit (Levenberg-Marquardt, Huber
    weights, saturated samples left out) of :func:`_ring_model`: a straight edge (offset and
    tilt along the side), a Gaussian blur, the margin's width and drop, and a linear
    illumination change along the side. With a wide quiet zone the drop goes to zero and the
    model is a plain blurred step.

    Parameters and returns as :func:`_edge_corners`; ``quads`` should already be close (the
    edge-line corners). ``level`` moves the edge to that fraction of the step.
    """
    M = len(quads)
    if M == 0:
        return quads.copy(), np.zeros(0, bool)
    S, P = _MODEL_SAMPLES, _MODEL_STEPS
    side, d, n, module = _sides(quads, cells)
    t = np.linspace(0.1, 0.9, S)
    off = np.linspace(-_MODEL_SPAN[0], _MODEL_SPAN[1], P)[None, :] * module[:, None]  # (M, P) [px]
    prof, base = _profiles(img, quads, side, d, n, t, off)
    L = 4 * M
    meas = prof.reshape(L, S * P).astype(np.float64)
    x = np.broadcast_to(np.repeat(off, 4, 0)[:, None, :], (L, S, P)).reshape(L, S * P)
    tau = np.broadcast_to((t - 0.5)[:, None], (S, P)).reshape(1, S * P)
    mod = np.repeat(module, 4)
    usable = ((meas < _SATURATED_DN) & (meas > 0)).astype(float)  # clipped samples say nothing of the shape
    lo, hi = np.percentile(meas, 5, axis=1), np.percentile(meas, 95, axis=1)
    p = np.zeros((L, 9))
    p[:, 2], p[:, 3], p[:, 5], p[:, 7] = np.log(np.maximum(0.15 * mod, 0.6)), np.log(0.8 * mod), lo, hi - lo
    lower = np.stack([np.full(L, np.log(0.3)), np.log(0.25 * mod), np.full(L, -8.0)], 1)
    upper = np.stack([np.log(np.maximum(0.6 * mod, 0.31)), np.log(4 * mod), np.full(L, 8.0)], 1)

    def weights(r):  # Huber at 2 robust sigmas (JPEG blocks, dust, a neighbour's pixels at the ends)
        scale = 2.0 * (1.4826 * np.median(np.abs(r), axis=1, keepdims=True) + 0.5)
        return usable * np.minimum(1.0, scale / np.maximum(np.abs(r), 1e-9))

    model, J = _ring_model(p, x, tau)
    r = model - meas
    W = weights(r)
    cost = (W * r**2).sum(1)
    lam = np.full(L, 1e-2)
    eye = np.eye(9)[None]
    for _ in range(_MODEL_ITERS):
        JW = J * W[..., None]
        H = np.matmul(JW.transpose(0, 2, 1), J)
        g = np.matmul(JW.transpose(0, 2, 1), r[..., None])[..., 0]
        diag = np.maximum(np.diagonal(H, axis1=1, axis2=2), 1e-9)[:, :, None]
        with np.errstate(all="ignore"):
            step = -np.linalg.solve(H + lam[:, None, None] * eye * diag + 1e-12 * eye, g[..., None])[..., 0]
        step[~np.isfinite(step)] = 0.0
        trial = p + step
        trial[:, 2:5] = np.clip(trial[:, 2:5], lower, upper)
        m_t, J_t = _ring_model(trial, x, tau)
        r_t = m_t - meas
        better = (W * r_t**2).sum(1) < cost
        p = np.where(better[:, None], trial, p)
        J = np.where(better[:, None, None], J_t, J)
        r = np.where(better[:, None], r_t, r)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        W = weights(r)
        cost = (W * r**2).sum(1)
        if np.all(~better | (np.abs(step[:, :2]).max(1) < 1e-3)):  # every edge settled to 0.001 px
            break
    sigma = np.exp(p[:, 2])
    e = p[:, 0] + sigma * ndtri(level)  # the requested fraction of the step (0.5: the edge itself)
    # Each side's line: through its edge points at the two ends of the sampled stretch.
    B, nn = base.reshape(L, S, 2), n.reshape(L, 2)
    pa = B[:, 0] + (e + p[:, 1] * (t[0] - 0.5))[:, None] * nn
    pb = B[:, -1] + (e + p[:, 1] * (t[-1] - 0.5))[:, None] * nn
    dirs = (pb - pa) / np.maximum(np.linalg.norm(pb - pa, axis=1, keepdims=True), 1e-9)
    new, den = _intersect((0.5 * (pa + pb)).reshape(M, 4, 2), dirs.reshape(M, 4, 2))
    moved = np.sqrt(((new - quads) ** 2).sum(-1)).max(1)
    ok = (
        (module >= 2.5)
        & (side.min(1) >= 8)
        & (p[:, 7].reshape(M, 4) > 20.0).all(1)  # contrast
        & (p[:, 2] < upper[:, 0] - 1e-6).reshape(M, 4).all(1)  # blur not at its bound
        & (np.abs(den).min(1) > 1e-3)
        & np.isfinite(new).all((1, 2))
        & (moved <= np.maximum(max_move_modules * module, 2.0))
    )
    return np.where(ok[:, None, None], new, quads), ok
