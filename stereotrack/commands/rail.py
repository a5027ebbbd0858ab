"""`stereotrack rail simulate|reconstruct|evaluate|sweep|bench`: seed 003's rail reconstruction
with the arch camera array (known poses, dense stereo, two-way cloud-to-cloud evaluation)."""

from __future__ import annotations

import sys
from pathlib import Path

from vision.errors import InputError


def register(sub, group) -> None:
    g = group("rail", "rail reconstruction with the arch camera array (seed 003)")

    def common(p):
        p.add_argument("--json", action="store_true", help="print one JSON object on stdout")

    def refine_poses(p):
        p.add_argument("--refine-poses", action="store_true",
                       help="bundle-adjust the CNC stations and arch mountings from feature tracks, with the rig file's "
                       "errors as priors (for an imprecise CNC or arch; on group 10 EX-GT 0.165 -> 0.103 mm, but several "
                       "minutes more on 217 images, so off by default)")

    def dask(p):
        p.add_argument("--workers", type=int, default=0, help="0 = in-process (default); N = a local Dask cluster of N processes")
        p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="a running Dask scheduler (overrides --workers)")

    p = g.add_parser("simulate", help="render a configuration on the simulated bench into a dataset directory",
                     description="Render every camera at every station of an X-Y-(Z)-L configuration (true poses with "
                     "the rig file's mounting/CNC errors) and write images, dataset.json, the rig file and, under "
                     "truth/, the true poses and the ground-truth cloud (PLY with normals).")
    p.add_argument("--label", default="30-7-(0-30-60-90-120-150-180)-1", help="configuration X-Y-(Z)-L (default group 10)")
    p.add_argument("--group", type=int, help="a group of the seed's Table 1 instead of --label (1-15)")
    p.add_argument("--rig", metavar="YAML", help="arch rig file (default: hardware/rail_arch.yaml)")
    p.add_argument("--section", default="56E1", choices=("56E1", "60E1"))
    p.add_argument("--length-m", type=float, default=0.30)
    p.add_argument("--speed", type=float, default=0.0, help="arch speed during exposure [m/s] (motion blur)")
    p.add_argument("--defect", metavar="X0,X1,DEPTH", help="worn head between X0 and X1 [m], DEPTH deep [m]")
    p.add_argument("--perfect", action="store_true", help="no mounting/CNC errors")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="DIR")
    common(p)
    dask(p)
    p.set_defaults(func=run_simulate)

    p = g.add_parser("reconstruct", help="dataset directory -> fused cloud (PLY, PCD) and coverage report",
                     description="Known-pose reconstruction: camera refinement from the CNC travel and the cameras' "
                     "overlap, rectified SGBM of along-rail pairs, fusion with cross-view support; writes cloud.ply, "
                     "cloud.pcd and report.json (coverage, success and the reason of a failure).")
    p.add_argument("dataset", metavar="DIR")
    p.add_argument("--out", metavar="DIR", help="output directory (default DATASET/recon)")
    p.add_argument("--no-refine", action="store_true", help="use the nominal poses as they are")
    refine_poses(p)
    common(p)
    dask(p)
    p.set_defaults(func=run_reconstruct)

    p = g.add_parser("evaluate", help="two-way C2C distances of two clouds (EX-GT, GT-EX), error picture",
                     description="For each point of A the distance to B's least-squares plane through its 12 nearest "
                     "neighbours (never more than the nearest-neighbour distance; CloudCompare C2C, local model LS "
                     "plane), and the same for B against A; mean/std of |d| (the seed's EX-GT and GT-EX), signed "
                     "statistics, histograms and the jet-scale error picture.")
    p.add_argument("ex", metavar="A.ply", help="compared cloud (the reconstruction, EX)")
    p.add_argument("gt", metavar="B.ply", help="reference cloud (the ground truth, GT)")
    p.add_argument("--register", choices=("none", "icp", "coarse+icp"), default="none",
                   help="align A to B first (default none: same frame)")
    p.add_argument("--out", metavar="DIR", help="write ex_gt.png, gt_ex.png and evaluation.json here")
    common(p)
    p.set_defaults(func=run_evaluate)

    p = g.add_parser("sweep", help="the 15 groups of Table 1 and Table 5's speeds, next to the seed's numbers",
                     description="Simulate the data collections, reconstruct and evaluate every group; write "
                     "rail_sweep.md/.csv (ours next to the seed), a PLY and an EX-GT picture per group.")
    p.add_argument("--groups", default="1-15", help="e.g. 1-15 or 8,10,12 (default 1-15)")
    p.add_argument("--speeds", default="0.02,0.04", help="Table 5 speeds [m/s]; 'none' to skip")
    p.add_argument("--out", default="rail_sweep", metavar="DIR")
    p.add_argument("--rig", metavar="YAML", help="arch rig file (default: hardware/rail_arch.yaml)")
    refine_poses(p)
    common(p)
    dask(p)
    p.set_defaults(func=run_sweep)

    p = g.add_parser("refine", help="a group without and with --refine-poses, per rig file, scored against the truth",
                     description="Simulate one Table 1 group per rig file (images cached in --out), reconstruct it "
                     "without and with the pose bundle adjustment; EX-GT / GT-EX and the camera-centre error.")
    p.add_argument("--rig", action="append", metavar="YAML",
                   help="rig file (repeatable; default: hardware/rail_arch.yaml and hardware/rail_arch_imprecise_cnc.yaml)")
    p.add_argument("--group", type=int, default=10, help="Table 1 group (default 10)")
    p.add_argument("--out", metavar="DIR", help="cache the simulated images here")
    p.add_argument("--refined-only", action="store_true", help="only the run with --refine-poses")
    common(p)
    p.set_defaults(func=run_refine)

    p = g.add_parser("bench", help="217 images (group 10) to an evaluated cloud, timed",
                     description="Simulate group 10 (7 cameras x 31 stations), then time images -> evaluated cloud, "
                     "ours and (when pycolmap is installed) pycolmap's CPU SfM / known-pose triangulation "
                     "on the same images.")
    p.add_argument("--no-colmap", action="store_true", help="skip the pycolmap comparison")
    p.add_argument("--stations", type=int, default=None, help="use only the first N stations (a smaller run)")
    p.add_argument("--partial", metavar="FILE", help="rewrite FILE (JSON) after every stage with the figures so far")
    common(p)
    dask(p)
    p.set_defaults(func=run_bench)

    _middlebury(g, common)


def _middlebury(g, common) -> None:
    p = g.add_parser("middlebury", help="the known-pose dense stereo on Middlebury templeSparseRing (real images)",
                     description="Rectify neighbouring views of templeSparseRing with their published P = K[R t], "
                     "SGBM with left-right check, fuse with two-pair support; report the fraction inside the "
                     "published bounding box and the reprojection error into the observing views.")
    p.add_argument("--data", default="../shared/data/middlebury_templeSparseRing", metavar="DIR")
    p.add_argument("--out", metavar="DIR", help="write temple.ply and temple.png here")
    common(p)
    p.set_defaults(func=run_middlebury)


def run_middlebury(args) -> int:
    from experiments.middlebury import picture, temple_known_pose
    from inspection.cloud_io import Cloud, write_cloud
    from stereotrack.cli import print_json

    r = temple_known_pose(args.data)
    if args.out:
        write_cloud(Path(args.out) / "temple.ply", Cloud(r["_points"]))
        picture(r, Path(args.out) / "temple.png")
    out = {k: v for k, v in r.items() if not k.startswith("_")}
    if args.json:
        print_json(out)
    else:
        print(f"{out['points']} points from {out['pairs']} pairs; {out['inside_bbox_fraction']:.1%} inside the published "
              f"bounding box; reprojection median {out['reprojection_median_px']:.2f} px, p90 {out['reprojection_p90_px']:.2f} px")
    return 0


def _int_list(text: str, what: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out += list(range(int(a), int(b) + 1))
            elif part.strip():
                out.append(int(part))
    except ValueError:
        raise InputError(f"{what} '{text}': expected numbers like 1-15 or 8,10,12") from None
    return out


def run_simulate(args) -> int:
    import numpy as np

    from hardware.rail_arch import DEFAULT_ARCH_FILE, TABLE1, load_arch_rig, parse_label
    from hardware.sim.rail_bench import simulate
    from hardware.sim.rail_scene import Defect, Exposure, make_rail_scene, truth_cloud
    from inspection.cloud_io import Cloud, write_cloud
    from inspection.rail.dataset import write_dataset
    from stereotrack.cli import print_json

    if args.group is not None and args.group not in TABLE1:
        raise InputError(f"--group {args.group}: Table 1 has groups 1-15")
    label = TABLE1[args.group] if args.group is not None else args.label
    cfg = parse_label(label)
    rig_file = Path(args.rig) if args.rig else DEFAULT_ARCH_FILE
    rig = load_arch_rig(rig_file)
    defect = None
    if args.defect:
        try:
            x0, x1, depth = (float(v) for v in args.defect.split(","))
        except ValueError:
            raise InputError(f"--defect '{args.defect}': expected X0,X1,DEPTH in metres") from None
        defect = Defect(x0, x1, depth)
    scene = make_rail_scene(args.section, args.length_m, args.seed, defect)
    ex = Exposure(speed_m_s=args.speed, vibration_rad=np.deg2rad(0.01) if args.speed > 0 else 0.0)
    from inspection.fanout import mapper

    ds = simulate(rig, cfg, scene, seed=args.seed, exposure=ex, perfect=args.perfect,
                  mapper=mapper(workers=args.workers, scheduler=args.scheduler, progress=not args.json))
    out = Path(args.out)
    write_dataset(out, ds.images, cfg, rig_file, args.section, args.length_m,
                  {"speed_m_s": args.speed, "seed": args.seed, "simulated": True})
    (out / "truth").mkdir(exist_ok=True)
    np.save(out / "truth" / "T_world_cam_true.npy", ds.T_world_cam_true)
    gt, n = truth_cloud(scene, 5e-4)
    write_cloud(out / "truth" / "gt.ply", Cloud(gt, normals=n))
    res = {"out": str(out), "label": cfg.label, "images": int(ds.images.shape[0] * ds.images.shape[1]),
           "stations": int(ds.images.shape[0]), "cameras": int(ds.images.shape[1]), "gt_points": len(gt)}
    print_json(res) if args.json else print(f"wrote {res['images']} images of {cfg.label} and truth/gt.ply to {out}")
    return 0


def run_reconstruct(args) -> int:
    import json

    from inspection.cloud_io import write_cloud
    from inspection.rail.dataset import read_dataset
    from inspection.rail.pipeline import reconstruct_rail
    from stereotrack.cli import print_json

    data = read_dataset(args.dataset)
    res = reconstruct_rail(data.images, data.T_world_cam, data.config, data.rig, data.section, data.length_m,
                           refine=not args.no_refine, refine_poses=args.refine_poses, workers=args.workers,
                           scheduler=args.scheduler, progress=not args.json)
    out = Path(args.out) if args.out else Path(args.dataset) / "recon"
    out.mkdir(parents=True, exist_ok=True)
    summary = res.summary()
    if len(res.cloud):
        write_cloud(out / "cloud.ply", res.cloud)
        write_cloud(out / "cloud.pcd", res.cloud)
    (out / "report.json").write_text(json.dumps(summary, indent=1, default=float))
    summary = {"out": str(out), "label": data.config.label, **summary}
    if args.json:
        print_json(summary)
    else:
        c = res.coverage
        print(f"{data.config.label}: {summary['points']} points, coverage {c.total:.0%} of the profile "
              f"({c.total_visible:.0%} of the {c.visible:.0%} in sight), "
              f"{'success' if c.success else 'FAILED'} {c.reason}".rstrip())
        if c.out_of_sight:
            print(c.out_of_sight)
        print(f"wrote {out}/cloud.ply, cloud.pcd, report.json")
    return 0


def run_evaluate(args) -> int:
    import json

    from inspection.cloud_io import read_cloud
    from inspection.rail.evaluate import register, two_way
    from stereotrack.cli import print_json

    A, B = read_cloud(args.ex), read_cloud(args.gt)
    pa = A.points_m
    reg = None
    if args.register != "none":
        T, rms = register(pa, B.points_m, coarse=args.register == "coarse+icp")
        pa = pa @ T[:3, :3].T + T[:3, 3]
        reg = {"T_b_a": T.tolist(), "icp_rms_mm": rms * 1e3}
    r = two_way(pa, B.points_m, B.normals, A.normals)
    out = {k: v for k, v in r.items() if not k.startswith("_")}
    out["registration"] = reg
    out["ex_gt_histogram"] = r["_ex_gt"].histogram()
    out["gt_ex_histogram"] = r["_gt_ex"].histogram()
    if args.out:
        from inspection.rail.report import error_picture

        d = Path(args.out)
        error_picture(pa, r["_ex_gt"].signed_m, d / "ex_gt.png", f"EX-GT: {args.ex} vs {args.gt}")
        error_picture(B.points_m, r["_gt_ex"].signed_m, d / "gt_ex.png", f"GT-EX: {args.gt} vs {args.ex}")
        (d / "evaluation.json").write_text(json.dumps(out, indent=1, default=float))
    if args.json:
        print_json(out)
    else:
        print(f"EX-GT mean {out['ex_gt_mean_mm']:.3f} mm std {out['ex_gt_std_mm']:.3f} mm ({out['ex_points']} points); "
              f"GT-EX mean {out['gt_ex_mean_mm']:.3f} mm std {out['gt_ex_std_mm']:.3f} mm ({out['gt_points']} points)")
    return 0


def run_sweep(args) -> int:
    from experiments.rail_study import sweep
    from hardware.rail_arch import TABLE1
    from stereotrack.cli import print_json

    groups = _int_list(args.groups, "--groups")
    bad = [g for g in groups if g not in TABLE1]
    if bad:
        raise InputError(f"--groups: {bad[0]} is not a group of Table 1 (1-15)")
    speeds = [] if args.speeds.strip().lower() == "none" else [float(v) for v in args.speeds.split(",") if v.strip()]
    from hardware.rail_arch import load_arch_rig

    rig = load_arch_rig(args.rig) if args.rig else None
    res = sweep(groups, speeds, args.out, progress=not args.json, workers=args.workers, scheduler=args.scheduler,
                rig=rig, refine_poses=args.refine_poses)
    keys = ("group", "label", "speed_m_s", "success", "reason", "ex_gt_mean_mm", "ex_gt_std_mm", "gt_ex_mean_mm",
            "gt_ex_std_mm", "gt_ex_visible_mean_mm", "points", "seconds", "coverage", "visible", "coverage_visible",
            "out_of_sight", "seed")
    rows = [{k: r.get(k) for k in keys} for r in res["rows"]]
    if args.json:
        print_json({"rows": rows, "out": args.out})
    else:
        print((Path(args.out) / "rail_sweep.md").read_text())
    return 0


def run_refine(args) -> int:
    from experiments.rail_refine import refine_study
    from hardware.rail_arch import DEFAULT_ARCH_FILE, TABLE1
    from stereotrack.cli import print_json

    if args.group not in TABLE1:
        raise InputError(f"--group {args.group}: Table 1 has groups 1-15")
    rigs = args.rig or [DEFAULT_ARCH_FILE, DEFAULT_ARCH_FILE.with_name("rail_arch_imprecise_cnc.yaml")]
    for r in rigs:
        if not Path(r).is_file():
            raise InputError(f"--rig {r}: no such file")
    res = refine_study(rigs, args.group, args.out, progress=not args.json,
                       modes=(True,) if args.refined_only else (False, True))
    if args.json:
        print_json(res)
    else:
        for r in res["rows"]:
            print(f"{Path(r['rig']).name} refine_poses={r['refine_poses']}: EX-GT {r['ex_gt_mean_mm']:.3f} mm, "
                  f"GT-EX {r['gt_ex_mean_mm']:.3f} mm, camera centres {r['centre_error_um']:.0f} um "
                  f"(nominal {r['centre_error_nominal_um']:.0f} um), {r['seconds']:.0f} s")
    return 0


def run_bench(args) -> int:
    import os

    from experiments.rail_study import bench_217
    from stereotrack.cli import print_json

    load0 = list(os.getloadavg())
    res = bench_217(progress=not args.json, workers=args.workers, scheduler=args.scheduler,
                    colmap=not args.no_colmap, stations=args.stations, partial=args.partial)
    res["load_average_start"], res["load_average_end"] = load0, list(os.getloadavg())
    if args.json:
        print_json(res)
    else:
        print(f"{res['images']} images -> evaluated cloud: {res['images_to_evaluated_cloud_s']:.1f} s "
              f"(EX-GT {res['ex_gt_mean_mm']:.3f} mm, load {load0[0]:.1f})", file=sys.stdout)
        cm = res["pycolmap"]
        for route in ("known", "sfm"):
            if isinstance(cm, dict) and route in cm:
                r = cm[route]
                print(f"pycolmap {route}: {r['images_to_evaluated_cloud_s']:.1f} s ({r['ratio_to_ours']:.1f}x ours), "
                      f"{r['points']} points, EX-GT {r.get('ex_gt_mean_mm', float('nan')):.3f} mm, "
                      f"GT-EX {r.get('gt_ex_mean_mm', float('nan')):.3f} mm", file=sys.stdout)
        if not isinstance(cm, dict):
            print(f"pycolmap: {cm}", file=sys.stdout)
    return 0
