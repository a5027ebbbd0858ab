"""Which lens model: the 5-coefficient default, the rational 8 or rational + thin prism 12.

The choice is made on views the calibration did not see (cross-validation over board views,
:func:`choose_lens_model`): the estimator's models are OpenCV's, chosen by how well each
predicts held-out data, not by knowing the lens. Beside it, as mrcal users do, the residuals
are tested for structure: a model that is too simple leaves
residuals with spatial structure (neighbouring corners err the same way), which more views do
not average out; a richer model that removes it is worth its coefficients. Each candidate is
calibrated on the same detections; its residuals are binned on a grid over the image and the
binned mean vectors are tested against the residual scatter (``sum n_c |mean_c|^2 / s^2``,
chi-square with 2 per occupied cell if the residuals were structureless; reported, with the
BIC). The reason is returned as a sentence for the report.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from calibration.intrinsics import MODELS, IntrinsicsResult, calibrate_views, solve_opencv

ORDER = ("standard", "rational", "thin_prism")
MAX_FOLDS = 10  # cross-validation groups at most (each is one calibration per model)


@dataclass
class LensChoice:
    result: IntrinsicsResult
    model: str
    reason: str
    candidates: dict = field(default_factory=dict)  # model -> {rms_px, held_out_rms_px, bic, structure_p, n_coeffs}


def residual_structure(result: IntrinsicsResult, grid: int = 6, min_per_cell: int = 8) -> tuple[float, float]:
    """(statistic, p-value) of the spatial structure of the residuals over the image (module doc)."""
    uv = np.vstack(result.corners_px)
    r = np.vstack(result.residuals_px)
    w, h = result.camera.image_size
    ix = np.clip((uv[:, 0] / w * grid).astype(int), 0, grid - 1)
    iy = np.clip((uv[:, 1] / h * grid).astype(int), 0, grid - 1)
    cell = iy * grid + ix
    s2 = float(np.mean(r**2))
    stat, dof = 0.0, 0
    for c in np.unique(cell):
        sel = cell == c
        n = int(sel.sum())
        if n < min_per_cell:
            continue
        m = r[sel].mean(0)
        stat += n * float(m @ m) / s2
        dof += 2
    return stat, float(chi2.sf(stat, max(dof, 1)))


def choose_lens_model(views, image_size, *, where: str = "the images", z_better: float = 2.0,
                      models=ORDER, folds: int | None = None, **kw) -> LensChoice:
    """Calibrate each of ``models`` on ``views`` and choose by held-out reprojection error.

    Every candidate predicts each view from a calibration without it (:func:`held_out_errors`,
    ``folds`` groups, default one per view up to :data:`MAX_FOLDS`);
    walking from the simplest model, a richer one replaces the current choice only if it
    predicts the left-out views better by more than ``z_better`` standard errors of the paired
    per-view difference (a model that is no better on unseen views is not worth its
    coefficients). The residual-structure test (module docstring) is reported beside it."""
    cands, results, per_view = {}, {}, {}
    n_folds = int(min(len(views), MAX_FOLDS if folds is None else folds))
    n_obs = 2 * sum(len(v.object_points_m) for v in views)
    for m in models:
        r = calibrate_views(views, image_size, model=m, where=where, **kw)
        k = 4 + len(MODELS[m][1]) + 6 * len(r.per_view_rms_px)
        rss = float(sum(np.sum(x**2) for x in r.residuals_px))
        stat, p = residual_structure(r)
        ho = held_out_errors(views, image_size, m, n_folds)
        per_view[m] = np.array([np.mean(np.sum(e**2, 1)) for e in ho])  # mean squared error per view
        cands[m] = {"rms_px": float(r.rms_px), "n_coeffs": len(MODELS[m][1]), "structure_p": p,
                    "structure_chi2": stat, "bic": float(n_obs * np.log(rss / n_obs) + k * np.log(n_obs)),
                    "held_out_rms_px": float(np.sqrt(np.sum([np.sum(e**2) for e in ho]) / (n_obs / 2)))}
        results[m] = r
    best, steps = models[0], []
    for m in models[1:]:
        d = per_view[best] - per_view[m]  # > 0: m predicts the left-out view better
        z = float(np.mean(d) / max(np.std(d, ddof=1) / np.sqrt(len(d)), 1e-300))
        cands[m]["held_out_z_vs_" + best] = z
        steps.append(f"{m} vs {best}: z = {z:.1f}")
        if z > z_better:
            best = m
    c = cands[best]
    others = ", ".join(f"{m} {cands[m]['held_out_rms_px']:.4f}" for m in models if m != best)
    why = (f"{best} ({c['n_coeffs']} coefficients): held-out reprojection error {c['held_out_rms_px']:.4f} px "
           f"(cross-validated, {len(views)} views in {n_folds} folds; {others} px; a richer model must predict better by z > {z_better:g}: "
           f"{'; '.join(steps)}); residual structure p = {c['structure_p']:.2g}, rms {c['rms_px']:.3f} px")
    return LensChoice(results[best], best, why, cands)


def held_out_errors(views, image_size, model: str, folds: int | None = None) -> list[np.ndarray]:
    """Reprojection errors [px] of views left out of the calibration (cross-validation over views).

    The views are split into ``folds`` groups (default: leave one view out); each group is
    predicted by the intrinsics calibrated on the others, its board pose fitted to its own
    corners (solvePnP, then LM) with the intrinsics held. A model whose extra terms fit the noise
    or trade with the board poses predicts unseen views worse, whatever its in-sample RMS.
    Returns one (N_i, 2) array of residuals per view, in the order of ``views``."""
    import cv2

    n = len(views)
    folds = n if folds is None else int(min(max(folds, 2), n))
    group = np.arange(n) % folds
    out = [None] * n
    for g in range(folds):
        train = [v for v, k in zip(views, group, strict=True) if k != g]
        _, K, dist, *_ = solve_opencv(train, image_size, model, "the training views")
        for i in np.flatnonzero(group == g):
            v = views[i]
            obj = np.ascontiguousarray(v.object_points_m, np.float64)
            uv = np.ascontiguousarray(v.corners_px, np.float64)
            _, rv, tv = cv2.solvePnP(obj, uv, K, dist)
            rv, tv = cv2.solvePnPRefineLM(obj, uv, K, dist, rv, tv)
            out[i] = uv - cv2.projectPoints(obj, rv, tv, K, dist)[0].reshape(-1, 2)
    return out


def held_out_rms(views, image_size, model: str, folds: int | None = None) -> float:
    """RMS [px] of :func:`held_out_errors` over every corner."""
    r = np.vstack(held_out_errors(views, image_size, model, folds))
    return float(np.sqrt(np.mean(np.sum(r**2, 1))))
