"""Report pictures of the intrinsic calibration (matplotlib, Agg backend: no display needed).

One PNG with three panels:

1. residual vectors (detected minus reprojected corner) over the image, drawn as arrows
   magnified by a stated factor, with a scale arrow labelled in pixels;
2. coverage: where the corners of each view fell (one colour per view) over the grid of cells
   used by the capture guidance, uncovered cells shaded;
3. board tilts of every view about the camera's x and y axes, with the guidance target span.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration.guidance import MIN_TILT_SPAN_DEG, CaptureGuidance


def _magnification(residuals_px: np.ndarray, image_size: tuple[int, int]) -> float:
    # Make the 95th-percentile residual about 4 % of the image width long: visible but not a mess.
    r95 = float(np.percentile(np.linalg.norm(residuals_px, axis=1), 95)) if len(residuals_px) else 0.0
    if r95 <= 0:
        return 1.0
    raw = 0.04 * image_size[0] / r95
    # A round factor reads better on the label.
    exp = 10 ** np.floor(np.log10(raw))
    return float(min((1, 2, 5, 10), key=lambda m: abs(m * exp - raw)) * exp)


def write_intrinsics_report(result, path: str | Path, guidance: CaptureGuidance | None = None) -> Path:
    """Write the report picture of an :class:`~calibration.intrinsics.IntrinsicsResult` to ``path``.

    Returns
    -------
    The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import colormaps

    if guidance is None:
        from calibration.guidance import guidance_from_result

        guidance = guidance_from_result(result)
    w, h = result.camera.image_size
    corners = np.concatenate(result.corners_px) if result.corners_px else np.zeros((0, 2))
    residuals = np.concatenate(result.residuals_px) if result.residuals_px else np.zeros((0, 2))
    mag = _magnification(residuals, (w, h))

    fig, axes = plt.subplots(1, 3, figsize=(18, 5.6), gridspec_kw={"width_ratios": [1, 1, 0.75]})
    ax = axes[0]
    norms = np.linalg.norm(residuals, axis=1)
    q = ax.quiver(corners[:, 0], corners[:, 1], residuals[:, 0], residuals[:, 1], norms,
                  cmap="viridis", angles="xy", scale_units="xy", scale=1.0 / mag, width=0.003)
    fig.colorbar(q, ax=ax, fraction=0.046, pad=0.02, label="|residual| [px]")
    ref_px = float(np.round(np.percentile(norms, 95), 2)) if len(norms) else 1.0
    ref_px = ref_px if ref_px > 0 else 1.0
    # Key inside the bottom-left corner, where boards rarely reach.
    ax.quiverkey(q, 0.05, 0.04, ref_px, f"{ref_px:g} px (arrows magnified x{mag:g})", labelpos="E",
                 coordinates="axes", color="k", fontproperties={"size": 8})
    ax.set_title(f"residuals, RMS {result.rms_px:.3f} px ({len(result.views_used)} views, {result.model})",
                 loc="left", fontsize=10)

    ax = axes[1]
    rows, cols = guidance.grid
    covered = (guidance.cell_hits > 0).astype(float)
    ax.imshow(covered, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="Greys_r", vmin=-1.5, vmax=1,
              alpha=0.5, interpolation="nearest")
    for x in np.linspace(-0.5, w - 0.5, cols + 1):
        ax.axvline(x, color="0.7", lw=0.5)
    for y in np.linspace(-0.5, h - 0.5, rows + 1):
        ax.axhline(y, color="0.7", lw=0.5)
    cmap = colormaps["tab20"]
    for i, c in enumerate(result.corners_px):
        ax.plot(c[:, 0], c[:, 1], ".", ms=3, color=cmap(i % 20))
    ax.set_title(f"coverage {guidance.coverage:.0%} of {rows}x{cols} cells (grey = no corner;\n"
                 "one colour per view, as in the tilt panel)", loc="left", fontsize=10)

    for ax in axes[:2]:
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)  # image rows grow downwards
        ax.set_aspect("equal")
        ax.set_xlabel("u [px]")
        ax.set_ylabel("v [px]")

    ax = axes[2]
    for i, (ty, tx) in enumerate(zip(guidance.tilt_y_deg, guidance.tilt_x_deg, strict=True)):
        name = Path(result.views_used[i]).name if i < len(result.views_used) else str(i)
        ax.scatter([ty], [tx], color=cmap(i % 20), label=name)
    if 0 < len(guidance.tilt_x_deg) <= 40:
        ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0,
                  ncol=1 if len(guidance.tilt_x_deg) <= 20 else 2)
    ax.axhline(0, color="0.8", lw=0.5)
    ax.axvline(0, color="0.8", lw=0.5)
    lim = max(45.0, float(np.max(np.abs(np.r_[guidance.tilt_x_deg, guidance.tilt_y_deg, 0]))) + 5)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("tilt about camera y [deg]")
    ax.set_ylabel("tilt about camera x [deg]")
    verdict = "GOOD ENOUGH" if guidance.good_enough else "not yet"
    fx_txt = "" if guidance.fx_std_rel is None else f", std fx {100 * guidance.fx_std_rel:.3f} %"
    ax.set_title(f"tilt spans {guidance.tilt_y_span_deg:.0f} / {guidance.tilt_x_span_deg:.0f} deg "
                 f"(want {MIN_TILT_SPAN_DEG:.0f}){fx_txt}\ncapture: {verdict}", loc="left", fontsize=10)

    fig.suptitle(f"intrinsics: fx {result.camera.fx:.2f} fy {result.camera.fy:.2f} "
                 f"cx {result.camera.K[0, 2]:.2f} cy {result.camera.K[1, 2]:.2f} px; board {result.board_spec}",
                 fontsize=11)
    fig.tight_layout()
    out = Path(path)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
