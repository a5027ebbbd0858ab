"""Does the pose bundle adjustment (``reconstruct_rail(refine_poses=True)``) earn its keep?

For each rig file: simulate one data collection of a Table 1 group on the simulated bench
(the rig file's errors drawn into the true poses; the images are cached under ``out`` so the
two runs share them), reconstruct it without and with the pose refinement, and score both
clouds (EX-GT / GT-EX after ICP, as the sweep) and the poses against the truth (camera centres
after the best rigid fit of all of them, i.e. up to the gauge that no image can see).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from experiments.rail_study import Bench, _seed_of, run_group
from hardware.rail_arch import TABLE1, load_arch_rig, parse_label
from hardware.sim.rail_bench import RailDataset, simulate
from inspection.fanout import mapper as fan_mapper


def centre_error_m(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """RMS distance of the camera centres after the best rigid fit (Kabsch) of all of them."""
    A, B = T_est[..., :3, 3].reshape(-1, 3), T_true[..., :3, 3].reshape(-1, 3)
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((B - mb).T @ (A - ma))
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    return float(np.sqrt(np.mean(np.sum(((A - ma) @ R.T + mb - B) ** 2, axis=1))))


def _dataset(rig, rig_file: Path, group: int, bench: Bench, out: Path | None, progress: bool, workers: int):
    cfg = parse_label(TABLE1[group])
    cache = out / f"{rig_file.stem}_group{group:02d}.npz" if out else None
    if cache and cache.exists():
        z = np.load(cache)
        return RailDataset(cfg, z["images"], z["T_nominal"], z["T_true"], z["x"])
    ds = simulate(rig, cfg, bench.scene, seed=_seed_of(cfg.label, 0.0),
                  mapper=fan_mapper(workers=workers, progress=progress))
    if cache:
        cache.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cache, images=ds.images, T_nominal=ds.T_world_cam_nominal, T_true=ds.T_world_cam_true,
                 x=ds.stations_x_m)
    return ds


def refine_study(rig_files, group: int = 10, out=None, progress: bool = True, workers: int = 0,
                 modes=(False, True)) -> dict:
    """One row per (rig file, refine_poses in ``modes``) with the cloud and pose scores."""
    out = Path(out) if out else None
    rows = []
    for f in rig_files:
        f = Path(f)
        rig = load_arch_rig(f)
        bench = Bench(rig)
        ds = _dataset(rig, f, group, bench, out, progress, workers)
        for rp in modes:
            row = run_group(ds, bench, progress=progress, workers=workers, refine_poses=rp)
            row.pop("_cloud")
            adj = row.pop("_pose_adjustment")
            T = adj.T_world_cam if adj is not None else ds.T_world_cam_nominal
            r = {"rig": str(f), "group": group, "refine_poses": rp,
                 "cnc_sigma_mm": rig.errors.get("cnc_position_sigma_m", 0.0) * 1e3,
                 "centre_error_um": centre_error_m(T, ds.T_world_cam_true) * 1e6,
                 "centre_error_nominal_um": centre_error_m(ds.T_world_cam_nominal, ds.T_world_cam_true) * 1e6,
                 **{k: row.get(k) for k in ("success", "ex_gt_mean_mm", "ex_gt_std_mm", "gt_ex_mean_mm",
                                            "gt_ex_std_mm", "gt_ex_visible_mean_mm", "points", "seconds")},
                 "stages_s": row["summary"]["seconds"],
                 "pose_adjustment": adj.summary() if adj is not None else None}
            rows.append(r)
            if out:  # after every row: a long study leaves its finished rows behind
                (out / f"rail_refine{'' if len(modes) == 2 else '_refined'}.json").write_text(json.dumps({"rows": rows}, indent=1, default=float))
            if progress:
                print(f"{f.name} refine_poses={rp}: EX-GT {r['ex_gt_mean_mm']:.3f} GT-EX {r['gt_ex_mean_mm']:.3f} mm, "
                      f"centres {r['centre_error_um']:.0f} um (nominal {r['centre_error_nominal_um']:.0f}), "
                      f"{r['seconds']:.0f} s", file=sys.stderr)
    return {"rows": rows}
