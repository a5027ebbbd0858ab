"""`stereotrack bench track`: the tracking loop's throughput and latency on pre-rendered frames
(:mod:`experiments.bench_track`): ROI tracking and full-frame re-acquisition, the worker-process
path and the old single-process path side by side, two and four cameras, with the machine load.
"""

from __future__ import annotations

from vision.errors import InputError

HELP = """Throughput and per-stage latency of the tracking loop on the virtual rig with pre-rendered
1626x1236 frames (rendering is not counted). In one command: ROI tracking and full-frame
re-acquisition on the two-gimbal rig with the loop's defaults (detection threads, coarse-to-fine
full-frame search); side by side the old single-process path (the same threads, full-resolution
full-frame search) and detection in worker processes through shared memory; and the default path
on the three- and four-gimbal rigs hardware/sim/virtual_rig_3.yaml, virtual_rig_4.yaml.

--json prints one object: stereo_rate_hz, latency_ms {p50, p99, max} (frame available -> tip
published) with frames fed as fast as the loop takes them (two groups in flight: the latency
includes the wait behind the other), paced {input, stereo_rate_hz, latency_ms, dropped} with
frames coming at --pace-hz as from a camera, reacquire {rate_hz, latency_ms, paced}, the same in
single_process, processes (or default, when --single-process / --processes picks the headline),
cameras_3 and cameras_4, ratio (each new path over the old one), per mode the stages, CPU time per frame group (cpu_ms_per_frame: the
process, the workers, each of the loop's threads by stage, the processing thread's stages, the simulated servos),
drops, and the load average at the start and end (load_start, load_end; every mode has its own too).
"""


def register(sub, group) -> None:
    b = group("bench", "benchmarks")
    q = b.add_parser("track", help="tracker throughput and per-stage latency on pre-rendered frames", description=HELP,
                     formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    q.add_argument("--frames", type=int, default=300, help="stereo pairs processed per mode (default 300)")
    q.add_argument("--clip", type=int, default=60, help="distinct pre-rendered pairs, replayed back and forth (default 60)")
    q.add_argument("--workers", type=int, default=2, help="detection threads of the single-process path (default 2)")
    q.add_argument("--method", choices=("midpoint", "optimal"), default="midpoint")
    q.add_argument("--modes", default="roi,full", help="comma list of roi, full (default both)")
    q.add_argument("--roi-margin", type=float, default=None, help="ROI margin around the predicted board [px] (default: the tracker's)")
    hp = q.add_mutually_exclusive_group()
    hp.add_argument("--single-process", action="store_true",
                    help="headline figures from the old single-process path (threads, full-resolution full-frame search)")
    hp.add_argument("--processes", action="store_true", help="headline figures from detection in worker processes")
    q.add_argument("--no-compare", action="store_true", help="skip the side-by-side runs of the other two paths")
    q.add_argument("--no-cameras-4", action="store_true", help="skip the four-gimbal rig")
    q.add_argument("--no-cameras-3", action="store_true", help="skip the three-gimbal rig")
    q.add_argument("--pyramid-levels", type=int, default=1,
                   help="halvings of the frame for the full-frame search's first pass (default 1; 0: none)")
    q.add_argument("--pace-hz", type=float, default=100.0,
                   help="also run every mode with frames pushed at this fixed rate, as a camera delivers them "
                        "(the modes roi_paced, full_paced; default 100; 0: unpaced only)")
    q.add_argument("--variants", action="store_true",
                   help="also run the default path's alternatives side by side (experiments.bench_track.VARIANTS)")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_bench)


def _bench(args) -> int:
    from experiments.bench_track import run_bench
    from stereotrack.cli import print_json

    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = set(modes) - {"roi", "full"}
    if bad or not modes:
        raise InputError(f"--modes: expected a comma list of roi, full; got {args.modes!r}")
    if args.frames < 10:
        raise InputError(f"--frames must be >= 10, got {args.frames}")
    if args.clip < 2:
        raise InputError(f"--clip must be >= 2, got {args.clip}")
    if not 0 <= args.pyramid_levels <= 3:
        raise InputError(f"--pyramid-levels must be 0..3, got {args.pyramid_levels}")
    if not 0 <= args.pace_hz <= 1000:
        raise InputError(f"--pace-hz must be 0..1000, got {args.pace_hz}")
    res = run_bench(n_pairs=args.frames, clip=args.clip, workers=args.workers, method=args.method, modes=modes,
                    progress=not args.json, roi_margin_px=args.roi_margin, single_process=args.single_process, processes=args.processes,
                    compare=not args.no_compare, cameras_4=not args.no_cameras_4,
                    cameras_3=not getattr(args, "no_cameras_3", False), pyramid_levels=args.pyramid_levels,
                    pace_hz=args.pace_hz or None, variants=getattr(args, "variants", False))
    if args.json:
        print_json(res)
        return 0
    la, lb = res["load_start"], res["load_end"]
    print(f"load average (1 min) at start {la['1min']}, at end {lb['1min']}, on {res['cpu_count']} cores")
    blocks = [(res["path"], res)]
    for name in ("default", "single_process", "processes", "cameras_3", "cameras_4"):
        if name in res:
            blocks.append((name, res[name]))
    blocks += [(f"variant {k}", v) for k, v in (res.get("variants") or {}).items()]
    for name, blk in blocks:
        for m, r in blk["modes"].items():
            lat = r["latency_ms"]
            cpu = r["cpu_ms_per_frame"]
            stages = ", ".join(f"{k} {v:.2f}" for k, v in (cpu.get("threads") or {}).items() if k != "other")
            print(f"{name} {m:4s} ({r['cameras']} cams): {r['stereo_rate_hz']:6.1f} frames/s, latency p50 {lat['p50']:.1f} ms, "
                  f"p99 {lat['p99']:.1f} ms ({r['frames']} groups, {r['tip_fraction'] * 100:.0f} % with a tip, "
                  f"load {r['load_start']['1min']}-{r['load_end']['1min']}); CPU per group {cpu['total']:.1f} ms ({stages})")
    for name, r in (res.get("ratio") or {}).items():
        print(f"{name} / old single-process path: " + ", ".join(f"{k} {v:.2f}" for k, v in r.items()))
    return 0
