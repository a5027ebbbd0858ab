"""Report of a calibration run: one PNG per step plus the uncertainty map, and one Markdown page.

Pictures: step 1 corner coverage of the image; step 2 angle coverage, image coverage,
residuals and the pattern-origin paths with the fitted axes in the camera frame; step 3
residuals and the rig in 3D; step 4 the tip trajectories, fitted circles and crane axes; the
predicted 3D uncertainty (sqrt trace of the covariance, mm) over the crane's working annulus.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vision.transforms import adjoint, exp_se3, invert_T


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_intrinsics(res, path: Path) -> Path:
    plt = _plt()
    n = len(res.intrinsics)
    fig, axs = plt.subplots(1, n, figsize=(6 * n, 4.5), squeeze=False)
    for c, r in enumerate(res.intrinsics):
        ax = axs[0, c]
        w, h = r.camera.image_size
        for uv, e in zip(r.corners_px, r.residuals_px, strict=True):
            ax.scatter(uv[:, 0], uv[:, 1], s=3)
            ax.quiver(uv[:, 0], uv[:, 1], e[:, 0], -e[:, 1], angles="xy", scale_units="xy", scale=0.005, width=0.002)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title(f"step 1 cam{c}: {len(r.corners_px)} views, rms {r.rms_px:.3f} px (arrows x200)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_axes(res, path: Path) -> Path:
    plt = _plt()
    n = len(res.axes)
    fig = plt.figure(figsize=(18, 4.8 * n))
    for gi, a in enumerate(res.axes):
        views = res.plans[gi]["views"] if res.plans else []
        m = a.model
        # angle coverage
        ax = fig.add_subplot(n, 4, 4 * gi + 1)
        th = np.array([m.angles_from_ticks(views[i].pan_ticks, views[i].tilt_ticks) for i in a.view_index])
        sw = [views[i].sweep for i in a.view_index]
        for name, col in (("pan", "C0"), ("tilt", "C1"), ("grid", "C2")):
            s = [k for k, v in enumerate(sw) if v == name]
            if s:
                ax.scatter(np.degrees(th[s, 0]), np.degrees(th[s, 1]), c=col, s=12, label=name)
        ax.set_xlabel("pan [deg]")
        ax.set_ylabel("tilt [deg]")
        ax.legend(fontsize=7)
        ax.set_title(f"gimbal{gi}: angle coverage ({a.n_views} views)")
        # image coverage + residual vectors
        ax = fig.add_subplot(n, 4, 4 * gi + 2)
        uv, e = a.uv_px, a.residuals_px
        ax.scatter(uv[:, 0], uv[:, 1], s=1, c="0.6")
        ax.quiver(uv[::4, 0], uv[::4, 1], e[::4, 0], -e[::4, 1], angles="xy", scale_units="xy", scale=0.005, width=0.002)
        w, h = (a.camera.image_size if a.camera is not None else (1626, 1236))
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title(f"image coverage, residuals x200 (rms {a.rms_px:.3f} px)")
        # residual histogram
        ax = fig.add_subplot(n, 4, 4 * gi + 3)
        ax.hist(np.linalg.norm(e, axis=1), bins=60)
        ax.set_xlabel("reprojection error [px]")
        ax.set_title(f"backlash {np.degrees(a.backlash_rad).round(4).tolist()} deg")
        # pattern origin paths (camera frame at each view) and the fitted axes
        ax = fig.add_subplot(n, 4, 4 * gi + 4, projection="3d")
        P = np.array([T[:3, 3] for T in a.view_poses])
        for name, col in (("pan", "C0"), ("tilt", "C1"), ("grid", "C2")):
            s = [k for k, v in enumerate(sw) if v == name]
            if s:
                ax.scatter(P[s, 0], P[s, 2], -P[s, 1], c=col, s=8)
        # the axis lines in the camera frame at home
        for S, col in ((m.pan.screw, "C0"), (adjoint(exp_se3(np.zeros(6))) @ m.tilt.screw, "C1")):
            S_cam = adjoint(invert_T(m.M_gimbal_cam)) @ S
            w_ = S_cam[:3]
            q = np.cross(w_, S_cam[3:])
            L = np.stack([q - 0.8 * w_, q + 0.8 * w_])
            ax.plot(L[:, 0], L[:, 2], -L[:, 1], c=col, lw=2)
        ax.scatter([0], [0], [0], c="k", marker="^")
        ax.set_xlabel("x")
        ax.set_ylabel("z (forward)")
        ax.set_zlabel("-y (up)")
        ax.set_title("pattern origin paths + axes (camera frame at home)")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def plot_extrinsics_crane(res, path: Path) -> Path:
    plt = _plt()
    fig = plt.figure(figsize=(16, 6))
    ax = fig.add_subplot(1, 2, 1)
    for gi, e in enumerate(res.extrinsics):
        ax.hist(np.linalg.norm(e.residuals_px, axis=1), bins=40, alpha=0.6, label=f"gimbal{gi} rms {e.rms_px:.3f} px")
    ax.legend()
    ax.set_xlabel("cross reprojection error [px]")
    ax.set_title("step 3 residuals")
    ax = fig.add_subplot(1, 2, 2, projection="3d")
    for name, g in res.rig.gimbals.items():
        p = g.T_world_gimbal[:3, 3]
        ax.scatter(*p, marker="^", s=40)
        ax.text(*p, name)
    if res.crane is not None:
        cr = res.crane
        for pts, circ, col in ((cr.slew_points_m, cr.slew_circle, "C0"), (cr.lift_points_m, cr.lift_circle, "C1")):
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=col, s=8)
            c = circ.point_at(np.linspace(0, 2 * np.pi, 200))
            ax.plot(c[:, 0], c[:, 1], c[:, 2], c=col, lw=1)
        T = cr.T_world_crane
        for k, col in enumerate(("r", "g", "b")):
            L = np.stack([T[:3, 3], T[:3, 3] + 1.5 * T[:3, k]])
            ax.plot(L[:, 0], L[:, 1], L[:, 2], c=col, lw=2)
        ax.set_title(f"step 4: tip circles, crane frame (axes angle {cr.axes_angle_deg:.3f} deg)")
    ax.scatter([0], [0], [0], c="k", marker="+", s=80)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def uncertainty_map(res, path: Path, *, step_m: float = 0.3, height_m: float = 3.3,
                    sigma_px: float = 0.25) -> tuple[Path, dict]:
    """Heat map of the predicted 3D sigma over the crane's working annulus at tip height."""
    from calibration.refine import point_uncertainty, workspace_grid

    plt = _plt()
    pts, xs, mask = workspace_grid(res.rig.T_world_crane, step_m=step_m, height_m=height_m)
    u = point_uncertainty(res.refine, pts, sigma_px=sigma_px)
    grid = np.full(mask.shape, np.nan)
    gp = np.full(mask.shape, np.nan)
    grid[mask] = u.sigma_mm
    gp[mask] = u.sigma_params_mm
    fig, axs = plt.subplots(1, 2, figsize=(13, 5.5))
    for ax, g, title in ((axs[0], grid, f"total (calibration + {sigma_px:g} px tracked corners + encoder quantisation)"),
                         (axs[1], gp, "calibration parameters only")):
        im = ax.imshow(g, origin="lower", extent=[xs[0], xs[-1], xs[0], xs[-1]], cmap="viridis")
        fig.colorbar(im, ax=ax, label="sqrt(trace cov) [mm]")
        ax.set_xlabel("crane x [m]")
        ax.set_ylabel("crane y [m]")
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"predicted 3D uncertainty of a tracked point at crane z = {height_m} m")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    v = u.valid
    stats = {"sigma_mm_median": float(np.nanmedian(u.sigma_mm[v])) if v.any() else None,
             "sigma_mm_max": float(np.nanmax(u.sigma_mm[v])) if v.any() else None,
             "sigma_params_mm_median": float(np.nanmedian(u.sigma_params_mm[v])) if v.any() else None,
             "sigma_params_mm_max": float(np.nanmax(u.sigma_params_mm[v])) if v.any() else None,
             "n_points": int(v.sum()), "sigma_px_assumed": sigma_px}
    return path, stats


def write_report(res, out_dir, *, score: dict | None = None, uncertainty: bool = True) -> dict:
    """Write the PNGs and ``report.md`` into ``out_dir``; returns {name: path}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    if res.intrinsics:
        files["intrinsics"] = str(plot_intrinsics(res, out / "step1_intrinsics.png"))
    if res.axes:
        files["axes"] = str(plot_axes(res, out / "step2_axes.png"))
    if res.extrinsics:
        files["extrinsics_crane"] = str(plot_extrinsics_crane(res, out / "step3_4_extrinsics_crane.png"))
    unc = None
    if uncertainty and res.refine is not None and res.rig.T_world_crane is not None:
        p, unc = uncertainty_map(res, out / "uncertainty_map.png")
        files["uncertainty"] = str(p)
    lines = ["# Calibration report", "", f"Rig provenance: {res.rig.provenance}", ""]
    s = res.summary
    lines += ["## Timings [s]", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in s.get("timings_s", {}).items()]
    lines += ["", "## Steps", "", "| quantity | value |", "|---|---|"]
    for k, v in s.items():
        if k != "timings_s":
            lines.append(f"| {k} | {v} |")
    if unc:
        lines += ["", "## Predicted 3D uncertainty over the working annulus", ""]
        lines += [f"- {k}: {v}" for k, v in unc.items()]
    if score:
        lines += ["", "## Recovered versus simulator truth", "", "| error | value |", "|---|---|"]
        for k, v in score.items():
            if k != "per_gimbal":
                lines.append(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |")
        for g, d in score.get("per_gimbal", {}).items():
            lines += ["", f"### {g}", ""] + [f"- {k}: {v:.4g}" for k, v in d.items()]
    lines += ["", "## Pictures", ""] + [f"![{k}]({Path(v).name})" for k, v in files.items()]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    files["markdown"] = str(out / "report.md")
    if unc:
        files["uncertainty_stats"] = unc
    return files
