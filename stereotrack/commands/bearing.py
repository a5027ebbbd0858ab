"""`stereotrack bearing plan|simulate|reconstruct|segment|measure|experiment|bench` (seed 000)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from vision.errors import InputError


def register(sub, group) -> None:
    g = group("bearing", "rail-viaduct bearing inspection (seed 000): pseudo-stereo sweep -> cloud -> displacement")

    p = g.add_parser("plan", help="capture plan of the cascaded actuator (eq 10) and its motor torque (eqs 7-9)")
    p.add_argument("--overlap", type=float, default=0.80, help="wanted image overlap (default 0.80)")
    p.add_argument("--distance-m", type=float, default=0.070, help="working distance for W_w (default 0.070: the minimum)")
    p.add_argument("--tiers", type=int, default=2, help="rack tiers (default 2)")
    p.add_argument("--binning", type=int, default=3, help="IMX185 binning of the simulated camera (default 3: 640x400)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_plan)

    p = g.add_parser("simulate", help="render one simulated inspection (images, step counts, calibration; truth beside)")
    p.add_argument("out", metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--yaw-deg", type=float, default=0.0, help="landing rotation about the vertical")
    p.add_argument("--distance-m", type=float, default=0.090, help="rail line to the base plate's front")
    p.add_argument("--lateral-m", type=float, default=0.0)
    p.add_argument("--height-m", type=float, default=0.0)
    p.add_argument("--tiers", type=int, default=2)
    p.add_argument("--overlap", type=float, default=0.80)
    p.add_argument("--displacement-mm", type=float, default=3.0, help="top plate offset along the bridge (truth d = 2x)")
    p.add_argument("--binning", type=int, default=3)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_simulate)

    p = g.add_parser("reconstruct", help="capture directory -> fused metric cloud (PLY/PCD)")
    p.add_argument("capture", metavar="DIR")
    p.add_argument("--out", metavar="CLOUD", help="output .ply or .pcd (default DIR/cloud.ply)")
    p.add_argument("--no-refine", action="store_true", help="use the step counts as they are (no bundle adjustment)")
    p.add_argument("--pair-step", type=int, default=1, help="stereo pairs (i, i+k) (default 1)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_reconstruct)

    p = g.add_parser("segment", help="label a cloud: background / base plate / top plate / reference region")
    p.add_argument("cloud", metavar="CLOUD", nargs="?")
    p.add_argument("--model", metavar="PKL|PT|pointnet",
                   help="a segmenter: a .pkl (default kind), a PointNet++ .pt, or 'pointnet' for the cached PointNet++ "
                        "(optional extra: pip install '.[pointnet]'); default: the cached gradient-boosting segmenter")
    p.add_argument("--out", metavar="CLOUD", help="labelled output (default: CLOUD stem + _labelled)")
    p.add_argument("--train", metavar="FILE", help="train a segmenter into FILE and exit (PointNet++ with --model pointnet)")
    p.add_argument("--budget-s", type=float, default=600.0, help="PointNet++ training time budget (default 600 s)")
    p.add_argument("--table-i", action="store_true",
                   help="seed Table I for the default segmenter (and PointNet++ with --model) on simulated clouds")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_segment)

    p = g.add_parser("measure", help="displacement of one or many sites (capture directories or clouds), fanned out on Dask")
    p.add_argument("inputs", nargs="+", metavar="DIR|CLOUD")
    p.add_argument("--ref-length-mm", type=float, help="scale bar length for clouds (capture directories carry it)")
    p.add_argument("--model", metavar="PKL", help="segmenter for unlabelled clouds (default: the cached default)")
    p.add_argument("--out", metavar="DIR", help="per-site labelled clouds, pictures and table.csv")
    p.add_argument("--pictures", action="store_true", help="draw circles, axis and gaps (needs --out)")
    p.add_argument("--workers", type=int, default=0, help="0: in process; N: a local Dask cluster of N processes")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_measure)

    p = g.add_parser("experiment", help="seed Tables I-V on simulated bearings, scored against the truth")
    p.add_argument("--tables", default="II,III,IV,V", help="comma list of II, III, IV, V (Table I always)")
    p.add_argument("--runs", type=int, default=10, help="runs per condition (seed: 10)")
    p.add_argument("--runs-iii", type=int, help="runs per rotated landing (default --runs)")
    p.add_argument("--runs-iv", type=int, help="runs per actuator of Table IV (default --runs)")
    p.add_argument("--binning", type=int, default=3, help="IMX185 binning (default 3: 640x400; CI's reduced form: 6)")
    p.add_argument("--model", metavar="PKL", help="segmenter (default: the cached default)")
    p.add_argument("--workdir", default="/tmp/stereotrack-bearing", help="captures and per-case rows are kept here and reused")
    p.add_argument("--cached-only", action="store_true", help="tabulate the cases an interrupted run finished; run nothing")
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_experiment)

    p = g.add_parser("bench", help="time the whole pipeline, images to displacement, stage by stage")
    p.add_argument("--workdir", default="/tmp/stereotrack-bearing-bench")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_bench)


def _out(args, obj: dict, text: str) -> int:
    from stereotrack.cli import print_json

    if args.json:
        print_json(obj)
    else:
        print(text)
    return 0


def _plan(args) -> int:
    from hardware.bearing_actuator import (
        CascadedActuator,
        base_baseline_m,
        capture_steps,
        fov_width_m,
        seed_torque_check,
        seen_arc_deg,
    )
    from hardware.sim.bearing_rig import imx185_m12
    from hardware.sim.bearing_scene import BearingGeometry

    cam = imx185_m12(args.binning)
    act = CascadedActuator(n_tiers=args.tiers, travel_m=0.255 * args.tiers)
    w_w = fov_width_m(args.distance_m, cam.image_size[0], cam.fx)
    b = base_baseline_m(w_w, args.overlap, args.tiers)
    steps = capture_steps(act, w_w, args.overlap)
    cam_pos = act.camera_position_m(steps)
    tq = seed_torque_check()
    half_fov = float(np.arctan(cam.image_size[0] / 2 / cam.fx))
    r_b = BearingGeometry().base_radius_m
    arc = {"any_incidence": seen_arc_deg(act.travel_m, args.distance_m, r_b, half_fov),
           "within_70deg_incidence": seen_arc_deg(act.travel_m, args.distance_m, r_b, half_fov, 70.0)}
    obj = {"n_tiers": args.tiers, "travel_m": act.travel_m, "fov_width_m": w_w, "coverage_m": act.coverage_m(w_w),
           "b_base_m": b, "camera_step_m": float(np.diff(cam_pos).mean()), "images": len(steps),
           "steps": steps.tolist(), "camera_positions_m": cam_pos.tolist(), "torque": tq,
           "base_plate_seen_half_arc_deg": arc}
    text = (f"{args.tiers}-tier actuator, travel L_max {act.travel_m * 1e3:.0f} mm, W_w {w_w * 1e3:.1f} mm at "
            f"{args.distance_m * 1e3:.0f} mm, W_max {act.coverage_m(w_w) * 1e3:.0f} mm\n"
            f"eq 10: b_base = {b * 1e3:.2f} mm (camera step {obj['camera_step_m'] * 1e3:.2f} mm) for "
            f"{args.overlap:.0%} overlap -> {len(steps)} images at steps {steps.tolist()}\n"
            f"base plate (r {r_b * 1e3:.0f} mm) seen to +-{arc['any_incidence']:.1f} deg from its front "
            f"(+-{arc['within_70deg_incidence']:.1f} deg within the reconstruction's 70 deg incidence limit)\n"
            f"eq 9 (seed inputs, 0.167 kg, safety 2.25): tau_m >= {tq['eq9_torque_nm']:.5f} N m; the seed prints "
            f"{tq['printed_torque_nm']} N m, which needs {tq['mass_implied_by_printed_kg']:.3f} kg")
    return _out(args, obj, text)


def _simulate(args) -> int:
    from hardware.sim.bearing_rig import BearingGeometry, CaptureSpec, Landing, simulate_capture

    g = BearingGeometry(displacement_xz_m=(args.displacement_mm * 1e-3, 0.0))
    spec = CaptureSpec(geometry=g, seed=args.seed, overlap=args.overlap, n_tiers=args.tiers, binning=args.binning,
                       landing=Landing(np.deg2rad(args.yaw_deg), args.lateral_m, args.distance_m, args.height_m))
    truth = simulate_capture(spec, args.out, progress=not args.json)
    obj = {"out": args.out, "images": len(truth["camera_position_m"]), "truth_displacement_mm": truth["displacement_m"] * 1e3}
    return _out(args, obj, f"{obj['images']} images in {args.out} (truth beside them: d = {obj['truth_displacement_mm']:.3f} mm)")


def _reconstruct(args) -> int:
    from inspection.bearing.capture import load_capture
    from inspection.bearing.reconstruct import ReconstructionSettings, reconstruct
    from inspection.cloud_io import write_cloud

    cap = load_capture(args.capture)
    rec = reconstruct(cap, ReconstructionSettings(pair_step=args.pair_step, refine_poses=not args.no_refine),
                      progress=not args.json)
    out = write_cloud(args.out or Path(args.capture) / "cloud.ply", rec.cloud)
    obj = {"cloud": str(out), "points": len(rec.cloud), "positions_m": rec.positions_m,
           "nominal_positions_m": cap.nominal_positions_m, "seconds": rec.seconds,
           "pose_rms_px": rec.poses.rms_px if rec.poses else None, "pose_tracks": rec.poses.n_tracks if rec.poses else None}
    return _out(args, obj, f"{len(rec.cloud)} points -> {out} ({sum(rec.seconds.values()):.1f} s)")


def _segmenter_path(model: str | None, progress: bool) -> str:
    from experiments.bearing_study import default_segmenter_path

    if model:
        if not Path(model).is_file():
            raise InputError(f"--model {model}: file not found")
        return model
    return str(default_segmenter_path(progress=progress))


def _pointnet_path(args) -> str | None:
    """The PointNet++ checkpoint the arguments ask for, or None for the default kind."""
    m = args.model
    if m == "pointnet":
        from experiments.bearing_study import default_pointnet_path

        return str(default_pointnet_path(progress=not args.json, max_seconds=args.budget_s))
    if m and m.endswith(".pt"):
        import inspection.bearing.pointnet  # noqa: F401 - a clear error when PyTorch is missing

        if not Path(m).is_file():
            raise InputError(f"--model {m}: file not found")
        return m
    return None


def _segment(args) -> int:
    from inspection.bearing.segment import (
        CLASS_NAMES,
        load_segmenter,
        save_segmenter,
        train_segmenter,
    )
    from inspection.cloud_io import read_cloud, write_cloud

    if args.train:
        from experiments.bearing_study import segmenter_training_clouds

        if args.model == "pointnet":
            from inspection.bearing.pointnet import save_pointnet, train_pointnet

            seg = train_pointnet(segmenter_training_clouds(), epochs=1000, max_seconds=args.budget_s,
                                 progress=not args.json)
            save_pointnet(seg, args.train)
            return _out(args, {"model": args.train, "epochs": len(seg.history), "loss": seg.history},
                        f"PointNet++ ({len(seg.history)} epochs, loss {seg.history[-1]:.3f}) -> {args.train}")
        seg = train_segmenter(segmenter_training_clouds(), n_augmented=40)
        save_segmenter(seg, args.train)
        return _out(args, {"model": args.train, "train_points": seg.n_train_points}, f"segmenter -> {args.train}")
    pn = _pointnet_path(args)
    if args.table_i:
        from experiments.bearing_study import segmenter_table_i

        rows = segmenter_table_i(pn)
        text = "\n".join(f"Table I  {r['condition']:<40} accuracy {r['accuracy']:.4f} mIoU {r['miou']:.4f} precision "
                         f"{r['precision']:.4f} recall {r['recall']:.4f} F1 {r['f1']:.4f} ({r['clouds']} clouds)"
                         for r in rows)
        return _out(args, {"rows": rows}, text)
    if not args.cloud:
        raise InputError("bearing segment: give a CLOUD (or --train FILE, or --table-i)")
    if pn is not None:
        from inspection.bearing.pointnet import load_pointnet

        seg = load_pointnet(pn)
    else:
        seg = load_segmenter(_segmenter_path(args.model, not args.json))
    cloud = read_cloud(args.cloud)
    lab = seg.predict(cloud)
    src = Path(args.cloud)
    out = write_cloud(args.out or src.with_name(src.stem + "_labelled" + src.suffix), cloud.with_labels(lab))
    counts = {CLASS_NAMES[i]: int((lab == i).sum()) for i in range(len(CLASS_NAMES))}
    return _out(args, {"cloud": str(out), "counts": counts, "model": pn or "default"}, f"{out}: {counts}")


def _needs_segmenter(inputs) -> bool:
    """Capture directories and unlabelled clouds need one; labelled clouds do not."""
    from inspection.cloud_io import read_cloud

    return any(Path(p).is_dir() or read_cloud(p).labels is None for p in inputs)


def _measure(args) -> int:
    from inspection.bearing.pipeline import InspectJob, run_job
    from inspection.fanout import map_tasks

    if args.pictures and not args.out:
        raise InputError("--pictures needs --out DIR")
    for p in args.inputs:
        if not Path(p).exists():
            raise InputError(f"{p}: no such capture directory or cloud")
    seg_path = _segmenter_path(args.model, not args.json) if args.model or _needs_segmenter(args.inputs) else None
    ref = args.ref_length_mm * 1e-3 if args.ref_length_mm else None
    jobs = [InspectJob(str(p), seg_path, ref, str(Path(args.out) / f"site_{i:03d}") if args.out else None, args.pictures)
            for i, p in enumerate(args.inputs)]
    rows = map_tasks(run_job, jobs, workers=args.workers, scheduler=args.scheduler, progress=not args.json,
                     desc="sites")
    table = [{"input": r["input"], "displacement_mm": r["displacement_mm"], "sigma_mm": r["sigma_mm"],
              "x1_mm": r["x1_mm"], "x2_mm": r["x2_mm"], "scale": r["scale"], "points": r["points"],
              "total_s": r["seconds"]["total_s"]} for r in rows]
    if args.out:
        import csv

        Path(args.out).mkdir(parents=True, exist_ok=True)
        with open(Path(args.out) / "table.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(table[0]))
            w.writeheader()
            w.writerows(table)
    text = "\n".join(f"{t['input']}: d = {t['displacement_mm']:.3f} +- {t['sigma_mm']:.3f} mm "
                     f"(X1 {t['x1_mm']:.3f}, X2 {t['x2_mm']:.3f}; {t['total_s']:.1f} s)" for t in table)
    return _out(args, {"rows": table, "details": rows}, text)


def _experiment(args) -> int:
    from experiments.bearing_study import TABLES, run_experiment

    tables = [t.strip().upper() for t in args.tables.split(",") if t.strip()]
    bad = [t for t in tables if t not in TABLES]
    if bad or args.runs < 1:
        raise InputError(f"--tables: unknown {bad}; choose from {TABLES}; --runs >= 1")
    res = run_experiment(tables, args.runs, args.runs_iii, args.workdir, args.workers, args.scheduler,
                         progress=not args.json, cached_only=args.cached_only, runs_iv=args.runs_iv,
                         binning=args.binning, segmenter_path=_segmenter_path(args.model, not args.json) if args.model else None)
    lines = []
    for r in res["rows"]:
        if r["table"] == "I":
            lines.append(f"Table I  {r['condition']}: accuracy {r['accuracy']:.4f} mIoU {r['miou']:.4f} precision "
                         f"{r['precision']:.4f} recall {r['recall']:.4f} F1 {r['f1']:.4f} ({r['clouds']} clouds)")
        elif "wilcoxon_p_abs_error" in r:
            lines.append(f"Table {r['table']:<4} {r['condition']}: RMSE difference {r['rmse_difference_mm']:+.3f} mm "
                         f"(95% CI {r['ci95_mm'][0]:+.3f} .. {r['ci95_mm'][1]:+.3f}), Wilcoxon p = "
                         f"{r['wilcoxon_p_abs_error']:.3f} over {r['pairs']} paired bearings")
        elif "mean_mm" in r:
            lines.append(f"Table {r['table']:<4} {r['condition']:<28} GT {r['ground_truth_mm']:.3f} mean {r['mean_mm']:.3f} "
                         f"std {r['std_mm']:.3f} RMSE {r['rmse_mm']:.3f} max {r['max_error_mm']:.3f} mm "
                         f"({r['runs'] - r['failed']}/{r['runs']} ok)")
        else:
            lines.append(f"Table {r['table']:<4} {r['condition']:<28} all {r['runs']} runs failed: {r.get('failures')}")
    return _out(args, res, "\n".join(lines))


def _bench(args) -> int:
    import os

    from hardware.sim.bearing_rig import CaptureSpec, simulate_capture
    from inspection.bearing.pipeline import inspect_capture
    from inspection.bearing.segment import load_segmenter

    seg = load_segmenter(_segmenter_path(None, not args.json))
    d = Path(args.workdir) / f"seed{args.seed}"
    if not (d / "capture.json").is_file():
        simulate_capture(CaptureSpec(seed=args.seed), d, progress=not args.json)
    t0 = time.perf_counter()
    res = inspect_capture(d, seg, progress=not args.json)
    total = time.perf_counter() - t0
    sec = res["result"]["seconds"]
    obj = {"total_s": total, "stages_s": {k: v for k, v in sec.items() if k != "total_s"},
           "images": len(res["result"]["positions_m"]), "points": res["result"]["points"],
           "displacement_mm": res["result"]["displacement_mm"], "load_avg": os.getloadavg(), "cpus": os.cpu_count()}
    stages = ", ".join(f"{k[:-2]} {v:.2f}" for k, v in obj["stages_s"].items())
    if not args.json:
        print(f"load average {obj['load_avg'][0]:.2f} on {obj['cpus']} cpus", file=sys.stderr)
    return _out(args, obj, f"images -> displacement in {total:.1f} s ({stages} s); {obj['images']} images, "
                           f"{obj['points']} points, d = {obj['displacement_mm']:.3f} mm")
