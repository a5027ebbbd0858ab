"""Seed 003 on the simulated bench: the 15 groups of Table 1 (Tables 2-4), the two speeds of
Table 5, the 217-image benchmark and the long-rail scale-out on Dask.

As in the seed, one data collection per working distance (7 cameras at 0-180 deg, 1 cm steps)
serves the groups that only drop cameras or stations (groups 2, 4-8, 12-15 from group 1's
data); group 3 (other angles) and the moving runs are collections of their own. Every
collection has its own mounting errors (the arch is re-set), drawn from the rig file's
tolerances with the collection's seed. The pipeline sees images + nominal poses; the truth
(true poses, ground-truth cloud) only scores.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hardware.rail_arch import TABLE1, ArchRig, load_arch_rig, parse_label
from hardware.sim.rail_bench import RailDataset, simulate, subset
from hardware.sim.rail_scene import Defect, Exposure, make_rail_scene, truth_cloud
from inspection.fanout import mapper as fan_mapper
from inspection.rail.evaluate import register, two_way
from inspection.rail.pipeline import reconstruct_rail

#: Seed 003 Tables 2-4 (EX-GT mean, std, GT-EX mean, std [mm]); None = the group failed.
SEED = {1: (0.96, 0.66, 1.29, 2.11), 2: (1.30, 0.81, 1.65, 2.53), 3: None, 4: None, 5: None,
        6: (0.56, 0.47, 1.54, 3.53), 7: None, 8: (0.49, 0.40, 1.70, 3.84), 9: (0.93, 0.72, 1.26, 2.31),
        10: (0.38, 0.40, 0.93, 2.47), 11: None, 12: (0.50, 0.43, 1.06, 2.57), 13: (0.54, 0.45, 1.19, 2.69),
        14: (0.52, 0.40, 1.19, 2.49), 15: None}
#: Seed 003 Table 5: speed [m/s] -> EX-GT mean, std [mm] (group 10's layout).
SEED_SPEED = {0.02: (0.63, 0.68), 0.04: (0.96, 0.81)}
#: Why the seed's groups failed (its sections 3.1-3.3).
SEED_REASON = {3: "separate collection; no model (seed 3.1)", 4: "no model (seed 3.1)", 5: "no model (seed 3.1)",
               7: "no model (seed 3.1)", 11: "26 cm: cameras do not cover the rail, poor feature links (seed 3.2)",
               15: "5 cm step: too little correlation between captures (seed 3.3)"}
SEVEN = (0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0)
RAIL_LENGTH_M = 0.30
EVAL_MAX_POINTS = 300_000


def collection_label(group: int) -> str:
    """The data collection a group's images come from (seed 2.1.3)."""
    cfg = parse_label(TABLE1[group])
    if group == 3:
        return TABLE1[3]
    return parse_label(f"{cfg.working_distance_m * 100:g}-7-(0-30-60-90-120-150-180)-1").label


@dataclass
class Bench:
    """The simulated bench shared by the runs of one study."""

    rig: ArchRig
    scene_seed: int = 1
    defect: Defect | None = None

    def __post_init__(self):
        self.scene = make_rail_scene("56E1", RAIL_LENGTH_M, self.scene_seed, self.defect)
        self.gt, self.gt_normals = truth_cloud(self.scene, 5e-4)


def _seed_of(label: str, speed: float) -> int:
    return int(np.frombuffer(label.encode(), np.uint8).astype(np.int64).sum() * 7 + round(speed * 1000))


def evaluate_cloud(points_m: np.ndarray, bench: Bench, seed: int = 0) -> dict:
    """EX-GT / GT-EX after ICP (the seed registers before measuring), on at most
    ``EVAL_MAX_POINTS`` random points of each cloud (the means move by < 1 um)."""
    rng = np.random.default_rng(seed)

    def sub(p):
        return p[rng.choice(len(p), EVAL_MAX_POINTS, replace=False)] if len(p) > EVAL_MAX_POINTS else p

    T, rms = register(points_m, bench.gt, coarse=False)
    ex = sub(points_m @ T[:3, :3].T + T[:3, 3])
    r = two_way(ex, bench.gt, bench.gt_normals)
    r["icp_rms_mm"] = rms * 1e3
    r["_ex_points"] = ex
    return r


def _in_sight(bench: Bench, T_world_cam_station0: np.ndarray) -> np.ndarray:
    """(len(bench.gt),) bool: ground-truth points on outline samples some camera sees (the
    coverage report's visibility test), for GT-EX over the visible profile."""
    from scipy.spatial import cKDTree

    from hardware.rail_profile import profile_polyline
    from inspection.rail.coverage import visibility

    outline = profile_polyline(bench.scene.section, 1e-3)
    seen = visibility(bench.scene.section, T_world_cam_station0, outline).any(0)
    _, i = cKDTree(0.5 * (outline[1:] + outline[:-1])).query(bench.gt[:, 1:], workers=-1)
    return seen[i]


def run_group(ds: RailDataset, bench: Bench, *, progress: bool = False, workers: int = 0,
              scheduler: str | None = None, picture: str | None = None, refine_poses: bool = False) -> dict:
    """Reconstruct one configuration from its images and score it against the truth."""
    t0 = time.perf_counter()
    res = reconstruct_rail(ds.images, ds.T_world_cam_nominal, ds.config, bench.rig, bench.scene.section,
                           RAIL_LENGTH_M, progress=progress, workers=workers, scheduler=scheduler,
                           refine_poses=refine_poses)
    t_rec = time.perf_counter() - t0
    row = {"label": ds.config.label, "success": res.coverage.success, "reason": res.coverage.reason,
           "points": len(res.cloud), "images": int(ds.images.shape[0] * ds.images.shape[1]),
           "coverage": res.coverage.total, "coverage_visible": res.coverage.total_visible,
           "visible": res.coverage.visible, "out_of_sight": res.coverage.out_of_sight,
           "reconstruct_s": t_rec, "summary": res.summary()}
    if len(res.cloud) >= 100:
        ev = evaluate_cloud(res.cloud.points_m, bench)
        row.update({k: v for k, v in ev.items() if k.endswith("_mm") or k.endswith("_points")})
        seen = _in_sight(bench, ds.T_world_cam_nominal[0])
        row["gt_ex_visible_mean_mm"] = float(ev["_gt_ex"].abs_m[seen].mean() * 1e3)
        if picture:
            from inspection.rail.report import error_picture

            error_picture(ev["_ex_points"], ev["_ex_gt"].signed_m, picture, f"EX-GT {ds.config.label}", vmax_m=1e-3)
    row["seconds"] = time.perf_counter() - t0
    row["_cloud"] = res.cloud
    row["_pose_adjustment"] = res.pose_adjustment
    return row


def sweep(groups=tuple(range(1, 16)), speeds=(0.02, 0.04), out=None, progress: bool = True,
          workers: int = 0, scheduler: str | None = None, rig: ArchRig | None = None,
          refine_poses: bool = False) -> dict:
    """All requested groups and speeds: one row each (the CLI's ``rail sweep``)."""
    from pathlib import Path

    from inspection.cloud_io import write_cloud

    rig = rig or load_arch_rig()
    bench = Bench(rig)
    out = Path(out) if out else None
    rows = []
    by_collection: dict[str, list[int]] = {}
    for g in groups:
        by_collection.setdefault(collection_label(g), []).append(g)
    jobs = [(lab, gs, 0.0) for lab, gs in by_collection.items()]
    jobs += [(TABLE1[10], [10], v) for v in speeds]
    for lab, gs, speed in jobs:
        cfg = parse_label(lab)
        ex = Exposure(speed_m_s=speed, vibration_rad=np.deg2rad(0.01) * (speed > 0)) if speed else None
        ds_all = simulate(rig, cfg, bench.scene, seed=_seed_of(lab, speed), exposure=ex,
                          mapper=fan_mapper(workers=workers, scheduler=scheduler, progress=progress))
        for g in gs:
            ds = subset(ds_all, parse_label(TABLE1[g]))
            tag = f"group{g:02d}" + (f"_{speed:g}ms" if speed else "")
            pic = str(out / f"{tag}_ex_gt.png") if out else None
            row = run_group(ds, bench, progress=progress, workers=workers, scheduler=scheduler, picture=pic,
                            refine_poses=refine_poses)
            row.update(group=g, speed_m_s=speed, seed=_seed_row(g, speed))
            if out and len(row["_cloud"]):
                write_cloud(out / f"{tag}.ply", row["_cloud"])
            row.pop("_cloud")
            row.pop("_pose_adjustment")
            rows.append(row)
            if out:  # after every row, so a long sweep leaves its finished rows behind
                write_tables(rows, out)
            if progress:
                import sys

                print(f"{tag}: success={row['success']} EX-GT {row.get('ex_gt_mean_mm', float('nan')):.3f} mm "
                      f"GT-EX {row.get('gt_ex_mean_mm', float('nan')):.3f} mm ({row['seconds']:.0f} s)", file=sys.stderr)
    result = {"rows": rows}
    if out:
        write_tables(rows, out)
    return result


def _seed_row(group: int, speed: float) -> dict:
    if speed:
        m = SEED_SPEED.get(speed)
        return {"success": True, "ex_gt_mean_mm": m[0], "ex_gt_std_mm": m[1]} if m else {}
    s = SEED[group]
    if s is None:
        return {"success": False, "reason": SEED_REASON.get(group, "failed")}
    return {"success": True, "ex_gt_mean_mm": s[0], "ex_gt_std_mm": s[1], "gt_ex_mean_mm": s[2], "gt_ex_std_mm": s[3]}


def write_tables(rows: list[dict], out) -> None:
    """rail_sweep.md and rail_sweep.csv: ours next to the seed's."""
    import csv
    from pathlib import Path

    from inspection.rail.report import markdown_table

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    flat = []
    for r in rows:
        s = r.get("seed", {})
        flat.append({"group": r["group"], "label": r["label"], "speed_m_s": r.get("speed_m_s", 0.0),
                     "success": r["success"], "seed_success": s.get("success"),
                     "ex_gt_mean_mm": r.get("ex_gt_mean_mm"), "seed_ex_gt_mean_mm": s.get("ex_gt_mean_mm"),
                     "ex_gt_std_mm": r.get("ex_gt_std_mm"), "seed_ex_gt_std_mm": s.get("ex_gt_std_mm"),
                     "gt_ex_mean_mm": r.get("gt_ex_mean_mm"), "seed_gt_ex_mean_mm": s.get("gt_ex_mean_mm"),
                     "gt_ex_std_mm": r.get("gt_ex_std_mm"), "seed_gt_ex_std_mm": s.get("gt_ex_std_mm"),
                     "gt_ex_visible_mean_mm": r.get("gt_ex_visible_mean_mm"),
                     "coverage": r.get("coverage"), "visible": r.get("visible"),
                     "coverage_visible": r.get("coverage_visible"), "points": r.get("points"), "seconds": r.get("seconds"),
                     "reason": r.get("reason") or "", "out_of_sight": r.get("out_of_sight") or "",
                     "seed_reason": s.get("reason", "")})
    cols = [("group", "group"), ("label", "label"), ("speed_m_s", "speed m/s"), ("success", "ok"),
            ("seed_success", "seed ok"), ("ex_gt_mean_mm", "EX-GT mean"), ("seed_ex_gt_mean_mm", "seed"),
            ("ex_gt_std_mm", "EX-GT std"), ("seed_ex_gt_std_mm", "seed"), ("gt_ex_mean_mm", "GT-EX mean"),
            ("seed_gt_ex_mean_mm", "seed"), ("gt_ex_std_mm", "GT-EX std"), ("seed_gt_ex_std_mm", "seed"),
            ("gt_ex_visible_mean_mm", "GT-EX visible"), ("coverage", "coverage"), ("visible", "in sight"),
            ("coverage_visible", "of visible"), ("points", "points"), ("seconds", "s"),
            ("reason", "reason / holes"), ("out_of_sight", "out of sight")]
    (out / "rail_sweep.md").write_text(markdown_table(flat, cols) + "\n")
    with open(out / "rail_sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(flat[0]))
        w.writeheader()
        w.writerows(flat)


def bench_217(progress: bool = True, workers: int = 0, scheduler: str | None = None, colmap: bool = True,
              colmap_routes=("known", "sfm"), stations: int | None = None, partial=None) -> dict:
    """Group 10's 217 images to an evaluated cloud, timed (rendering not counted), and, on
    the same images in the same run, the pycolmap route (``experiments.rail_colmap``) when
    pycolmap is installed. ``stations`` keeps the first n stations (a smaller run). ``partial``:
    a JSON file rewritten after every stage with the figures so far."""
    import json
    import os

    from experiments import rail_colmap
    from inspection.rail.reconstruct import in_volume, params_for_section

    rig = load_arch_rig()
    bench = Bench(rig)
    cfg = parse_label(TABLE1[10])
    t0 = time.perf_counter()
    ds = simulate(rig, cfg, bench.scene, seed=_seed_of(cfg.label, 0.0),
                  mapper=fan_mapper(workers=workers, scheduler=scheduler, progress=progress))
    t_sim = time.perf_counter() - t0
    if stations:
        ds = RailDataset(cfg, ds.images[:stations], ds.T_world_cam_nominal[:stations], ds.T_world_cam_true[:stations],
                         ds.stations_x_m[:stations])
    row = run_group(ds, bench, progress=progress, workers=workers, scheduler=scheduler)
    row.pop("_cloud")
    row.pop("_pose_adjustment")
    ours_s = row["seconds"]
    out = {"images": row["images"], "simulate_s": t_sim, "reconstruct_s": row["reconstruct_s"],
           "images_to_evaluated_cloud_s": ours_s, "ex_gt_mean_mm": row.get("ex_gt_mean_mm"),
           "gt_ex_mean_mm": row.get("gt_ex_mean_mm"), "points": row["points"],
           "stages_s": row["summary"]["seconds"], "load_average_after_ours": list(os.getloadavg())}

    def report(cm: dict) -> None:
        if partial:
            done = {k: (v if not isinstance(v, dict) else {a: b for a, b in v.items() if a != "points_m"})
                    for k, v in cm.items()}
            Path(partial).write_text(json.dumps({**out, "pycolmap_so_far": done,
                                                 "load_average": list(os.getloadavg())}, indent=1, default=float))

    report({})
    why = rail_colmap.available() if colmap else "not requested"
    if why:
        out["pycolmap"] = f"not run: {why}"
        return out
    cm = rail_colmap.run(ds.images, ds.T_world_cam_nominal, rig.camera, routes=colmap_routes, report=report)
    shared = cm["write_images_s"] + cm["extract_s"] + cm["match_s"]
    params = params_for_section(bench.scene.section)
    rep = {k: v for k, v in cm.items() if not isinstance(v, dict)}
    for route in colmap_routes:
        r = cm[route]
        t0 = time.perf_counter()
        p = r.pop("points_m")
        p = p[in_volume(p, params, (0.0, RAIL_LENGTH_M))]  # the same measurement volume as ours
        r["points"] = int(len(p))
        if len(p) >= 100:
            ev = evaluate_cloud(p, bench)
            r.update({k: v for k, v in ev.items() if k.endswith("_mm")})
        r["images_to_evaluated_cloud_s"] = shared + r.get("triangulate_s", r.get("mapping_s", 0.0)) + (
            time.perf_counter() - t0)
        r["ratio_to_ours"] = r["images_to_evaluated_cloud_s"] / ours_s
        rep[route] = r
    out["pycolmap"] = rep
    return out


# ---------------------------------------------------------------------------- scale-out
@dataclass(frozen=True)
class RailChunk:
    """One chunk of a long rail: its stations and its own seed (never the worker's)."""

    index: int
    first_station: int
    n_stations: int
    seed: int


@functools.lru_cache(maxsize=2)
def _scene(section: str, length_m: float, seed: int):
    return make_rail_scene(section, length_m, seed)


def chunk_task(args) -> tuple[np.ndarray, np.ndarray]:
    """Render and reconstruct one chunk (module-level: runs on any Dask worker).

    ``args`` = (chunk, rig, label, length_m, keep_x_range, params). Returns the chunk's points and grey
    values inside ``keep_x_range`` (so neighbouring chunks do not overlap)."""
    from hardware.rail_arch import nominal_poses
    from hardware.sim.rail_bench import true_poses
    from hardware.sim.rail_scene import render_view

    chunk, rig, label, length_m, keep, params = args
    cfg = parse_label(label)
    scene = _scene("56E1", length_m, 1)
    sel = slice(chunk.first_station, chunk.first_station + chunk.n_stations)
    T_true = true_poses(rig, cfg, seed=0)[sel]  # one arch: the same mounting errors for every chunk
    T_nom = nominal_poses(rig, cfg)[sel]
    imgs = np.stack([[render_view(scene, rig.camera, T_true[i, j], rng=np.random.default_rng([chunk.seed, i, j]))
                      for j in range(cfg.n_cameras)] for i in range(chunk.n_stations)])
    res = reconstruct_rail(imgs, T_nom, cfg, rig, scene.section, length_m, progress=False, params=params)
    p = res.cloud.points_m
    if not len(p):
        return np.zeros((0, 3), np.float32), np.zeros(0, np.uint8)
    m = (p[:, 0] >= keep[0]) & (p[:, 0] < keep[1])
    return p[m].astype(np.float32), res.cloud.colors[m, 0]


def long_rail(rig: ArchRig, label: str, length_m: float, chunk_stations: int, *, workers: int = 0,
              scheduler: str | None = None, progress: bool = True, params=None) -> dict:
    """A long rail in chunks of stations on Dask (``inspection.fanout``); the arch's travel is
    the rail length. Chunks overlap by the pair baseline so every point has its pairs."""
    from dataclasses import replace

    from inspection.fanout import map_tasks

    rig = replace(rig, travel_m=length_m)
    cfg = parse_label(label)
    xs = rig.stations_x_m(cfg.step_m)
    k = max(1, int(round(0.04 / cfg.step_m)))
    chunks, tasks = [], []
    for c, s0 in enumerate(range(0, len(xs) - 1, chunk_stations)):
        first = max(0, s0 - k)
        last = min(len(xs) - 1, s0 + chunk_stations + k)
        keep = (-np.inf if s0 == 0 else xs[s0], np.inf if s0 + chunk_stations >= len(xs) - 1 else xs[s0 + chunk_stations])
        ch = RailChunk(c, first, last - first + 1, seed=1000 + c)
        chunks.append(ch)
        tasks.append((ch, rig, label, length_m, keep, params))
    t0 = time.perf_counter()
    parts = map_tasks(chunk_task, tasks, workers=workers, scheduler=scheduler, progress=progress, desc="rail chunks")
    pts = np.concatenate([p for p, _ in parts])
    return {"points_m": pts, "grey": np.concatenate([g for _, g in parts]), "chunks": len(chunks),
            "stations": len(xs), "seconds": time.perf_counter() - t0}
