"""Where one simulated inspection's displacement error comes from (reads the simulator's truth).

A diagnostic, not part of the pipeline: it re-runs one case of ``stereotrack bearing experiment``
from its cached capture and splits the error of ``d`` into its sources:

* segmentation: the measurement with the true labels instead of the segmenter's;
* stereo points by incidence angle: the median radial residual from the true plates, per 10 deg
  of incidence (every third stereo pair, before fusion and before the grazing filter);
* levelling: the tilt of the estimated plate axis [mrad] and ``d`` in the true (level, metric)
  bearing frame without levelling;
* scale: eq 14's reference length against the true one.

``python -m experiments.bearing_diagnose III "330 deg" 7 --workdir /tmp/stereotrack-bearing``
(run 7 of the 330 deg landing = seed 35007) prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _case(table: str, condition: str, run: int):
    from experiments.bearing_study import cases

    for c in cases((table,), runs=run + 1, runs_iv=run + 1):
        if c.condition == condition and c.seed % 100 == run:
            return c
    raise SystemExit(f"no case {table} {condition!r} run {run}")


def incidence_residuals(cap, positions, truth, every: int = 3) -> list[dict]:
    """Median radial residual [mm] of the plates' stereo points per 10 deg of incidence."""
    from hardware.sim.bearing_rig import T_bearing_rail, geometry_from_truth
    from hardware.sim.bearing_scene import label_points
    from inspection.bearing.reconstruct import ReconstructionSettings, incidence_deg, pose_of
    from vision.dense_stereo import match_pair, rectify_pair

    st = ReconstructionSettings()
    T, s = T_bearing_rail(truth, positions)
    g = geometry_from_truth(truth)
    centre = {1: np.zeros(2), 2: np.asarray(g.displacement_xz_m)}
    radius = {1: g.base_radius_m, 2: g.top_radius_m}
    res_all, inc_all = [], []
    for i in range(0, len(positions) - 1, every):
        pr = rectify_pair(cap.camera, pose_of(positions[i], cap.rail_dir_cam),
                          cap.camera, pose_of(positions[i + 1], cap.rail_dir_cam))
        res = match_pair(pr, cap.images[i], cap.images[i + 1], depth_min_m=st.depth_min_m,
                         depth_max_m=st.depth_max_m, params=st.sgbm, min_texture=st.min_texture_dn)
        inc = incidence_deg(pr, res, st.normal_step_px)
        P = (s * res.p_world_m) @ T[:3, :3].T + T[:3, 3]
        lab = label_points(g, P, 0.004)
        for k in (1, 2):
            m = (lab == k) & np.isfinite(inc)
            res_all.append(np.hypot(*(P[m][:, [0, 2]] - centre[k]).T) - radius[k])
            inc_all.append(inc[m])
    r, a = np.concatenate(res_all), np.concatenate(inc_all)
    return [{"incidence_deg": [lo, lo + 10], "points": int(sel.sum()), "median_radial_mm": float(np.median(r[sel]) * 1e3)}
            for lo in range(0, 90, 10) if (sel := (a >= lo) & (a < lo + 10)).sum() >= 30]


def diagnose(table: str, condition: str, run: int, workdir: str) -> dict:
    from experiments.bearing_study import default_segmenter_path, simulate_case
    from hardware.sim.bearing_rig import T_bearing_rail, load_truth, truth_labels
    from inspection.bearing.capture import load_capture
    from inspection.bearing.measure import measure_displacement
    from inspection.bearing.reconstruct import reconstruct
    from inspection.bearing.segment import load_segmenter
    from inspection.cloud_io import Cloud

    case = _case(table, condition, run)
    d = simulate_case(case, Path(workdir))
    truth = load_truth(d)
    cap = load_capture(d)
    rec = reconstruct(cap)
    seg = load_segmenter(str(default_segmenter_path()))
    pred = seg.predict(rec.cloud)
    true = truth_labels(truth, rec.positions_m, rec.cloud.points_m)
    d_true_mm = truth["displacement_m"] * 1e3
    ref_m = truth["geometry"]["ref_length_m"]
    m_pred = measure_displacement(rec.cloud.with_labels(pred), ref_m)
    m_true = measure_displacement(rec.cloud.with_labels(true), ref_m)
    T, s = T_bearing_rail(truth, rec.positions_m)
    P = (s * rec.cloud.points_m) @ T[:3, :3].T + T[:3, 3]
    level = measure_displacement(Cloud(P, rec.cloud.colors, pred), ref_m)
    flat = measure_displacement(Cloud(P, rec.cloud.colors, pred), ref_m, level=False)
    return {
        "case": {"table": table, "condition": condition, "run": run, "seed": case.seed, "capture": str(d)},
        "error_mm": m_pred.displacement_m * 1e3 - d_true_mm,
        "error_true_labels_mm": m_true.displacement_m * 1e3 - d_true_mm,
        # x, z components of the estimated axis in the true frame (0 when level): a tilt about z
        # moves the plates apart along the axis by tilt x their height difference.
        "levelling_tilt_mrad": [float(v * 1e3) for v in (level.R_level.T @ [0.0, 1.0, 0.0])[[0, 2]]],
        "error_without_levelling_in_true_frame_mm": flat.displacement_m * 1e3 - d_true_mm,
        "reference_length_error_pct": float((flat.ref_l / ref_m - 1) * 100),
        "plate_centre_dx_true_frame_mm": float((flat.top.center[0] - flat.base.center[0]) * 1e3),
        "radial_residual_by_incidence": incidence_residuals(cap, rec.positions_m, truth),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table")
    ap.add_argument("condition", help='as in the experiment\'s rows, e.g. "330 deg", "cascaded"')
    ap.add_argument("run", type=int)
    ap.add_argument("--workdir", default="/tmp/stereotrack-bearing")
    a = ap.parse_args(argv)
    print(json.dumps(diagnose(a.table, a.condition, a.run, a.workdir), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
