"""`stereotrack experiment length-bar|crane-circles`: seed 002's Tables 1-3 on the virtual rig,
tracked live by the real loop (experiments/length_bar.py, experiments/crane_circles.py; the budget: experiments/budget.py), analysed from the run's recording."""

from __future__ import annotations

import sys

from experiments.setup import MODELS
from stereotrack.defaults import SIMULATOR_TRUTH, virtual_rig_file
from vision.errors import InputError
from vision.seed002 import TABLE2_BOOM_DEG
from vision.text_format import format_number


def register(sub, group) -> None:
    g = group("experiment", "seed 002's experiments on the virtual rig (length bar: Table 1; crane circles: Tables 2-3)")

    def common(p, out_default):
        p.add_argument("--rig", metavar="FILE", help="rig file for the tracker (default: the shipped calibrated virtual rig, "
                       "calibration/virtual_rig_calibrated.yaml; 'simulator-truth' or 'truth': the simulator's true "
                       "parameters, said so in rig_provenance)")
        p.add_argument("--virtual-rig", metavar="YAML", help="virtual rig YAML (default: the shipped one)")
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a virtual-rig YAML value, e.g. servo_defaults.backlash_deg=0 or "
                       "camera_defaults.noise_sigma_dn=0 (error budget: switch one imperfection off); repeatable")
        p.add_argument("--method", choices=("midpoint", "optimal"), default=None, help="triangulation method of the loop")
        p.add_argument("--clock", choices=("real", "sim"), default="real",
                       help="real: the loop's threads on the machine's clock (default); sim: servos, cameras, crane "
                       "and loop in lock step on simulated time, with the loop's processing time modelled: the same "
                       "table on a quiet or a loaded machine, identical between runs")
        p.add_argument("--naive", action="store_true",
                       help="the seed's own method: every compensation model off (no play model; the rig file's "
                       "circle-fit geometry)")
        p.add_argument("--disable", action="append", default=[], metavar="MODEL",
                       help=f"switch one compensation model off (ablation; repeatable): {', '.join(MODELS)}")
        p.add_argument("--out", default=out_default, metavar="DIR", help=f"output directory (default {out_default})")
        p.add_argument("--json", action="store_true", help="print one JSON object {\"rows\": [...], ...} on stdout")

    p = g.add_parser("length-bar", help="seed Table 1: the 1124.56 mm bar at observation angles, horizontal and vertical",
                     description="Place the length bar at each observation angle around the midpoint between the gimbals "
                     "(horizontal and vertical), aim the gimbals at it, track it live for N frames and report the "
                     "measured length between the end-marker centres and its deviation from the reference.")
    p.add_argument("--angles", default="-80:80:16", help="observation angles [deg]: START:STOP:STEP or a list (default -80:80:16)")
    p.add_argument("--orientations", default="horizontal,vertical", help="horizontal and/or vertical (default both)")
    p.add_argument("--frames", type=int, default=30, help="frames with both end markers per position (default 30)")
    p.add_argument("--timeout", type=float, default=None, help="give up on a position after S seconds")
    common(p, "experiments/length-bar")
    p.set_defaults(func=_length_bar)

    p = g.add_parser("crane-circles", help="seed Tables 2-3: constant slewing +-60 deg at 16 boom angles, circle errors",
                     description="The crane slews over +-AMPLITUDE at constant speed at each boom angle (lifting between "
                     "sweeps), tracked live; each sweep is fitted with a circle and scored with seed 002's geometric "
                     "errors against the crane's true reference circle. Real time: 16 x (sweep + lift) ~ 6 min.")
    p.add_argument("--boom-angles", default=",".join(f"{b:g}" for b in TABLE2_BOOM_DEG),
                   help="boom angles [deg] (default: seed Table 2's 16 angles 47.25..121.2)")
    p.add_argument("--points", type=int, default=350, help="points per trajectory used in the fit (default 350)")
    p.add_argument("--sweep-s", type=float, default=20.0, help="duration of one sweep [s] (seed: ~20)")
    p.add_argument("--lift-s", type=float, default=3.0, help="boom lift between sweeps [s]")
    p.add_argument("--amplitude-deg", type=float, default=60.0, help="slewing amplitude [deg] (seed: 60)")
    common(p, "experiments/crane-circles")
    p.set_defaults(func=_crane)

    p = g.add_parser("budget", help="error budget: pixel noise, encoder quantisation, backlash, timing, calibration",
                     description="First-order error budget of the seed's measurements on the virtual rig's TRUE "
                     "geometry: the gimbals aimed at each target, the triangulation repeated with one error source "
                     "at a time (Monte Carlo); 'calibration' uses the rig file (--rig, or the cached calibrated rig) "
                     "instead of the true models. No live run: seconds to a few minutes.")
    p.add_argument("--kind", choices=("length-bar", "crane-circles"), default="crane-circles")
    p.add_argument("--sigma-px", type=float, default=0.05, help="corner noise [px] (default 0.05)")
    p.add_argument("--samples", type=int, default=100, help="Monte Carlo samples per configuration (default 100)")
    p.add_argument("--slew-rate-deg-s", type=float, default=6.0, help="crane slewing rate for the timing term (seed: 120 deg in 20 s)")
    p.add_argument("--rig", metavar="FILE", help="rig file whose calibration error to include (default: the cached calibrated rig)")
    p.add_argument("--virtual-rig", metavar="YAML", help="virtual rig YAML (default: the shipped one)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a virtual-rig YAML value")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_budget)


def _tracker_config(args) -> dict:
    from experiments.setup import model_overrides

    out = model_overrides(naive=args.naive, disable=args.disable)
    if args.method:
        out["measure.method"] = args.method
    return out


def _length_bar(args) -> int:
    from experiments.length_bar import LB_TABLE, length_bar_experiment
    from experiments.setup import parse_overrides, parse_range
    from stereotrack.cli import print_json

    angles = parse_range(args.angles)
    if not angles:
        raise InputError("--angles: no angle given")
    oris = [o.strip() for o in args.orientations.split(",") if o.strip()]
    res = length_bar_experiment(angles_deg=angles, orientations=oris, frames=args.frames, rig_path=_rig_path(args),
                                   out_dir=args.out, vr_yaml=args.virtual_rig, overrides=parse_overrides(args.set),
                                   timeout_s=args.timeout, progress=not args.json and sys.stderr.isatty(),
                                   tracker_config=_tracker_config(args), clock=args.clock)
    if args.json:
        print_json(res.to_json())
        return 0
    from experiments.report import markdown_table

    print(f"rig: {res.summary['note']}")
    print(markdown_table(res.rows, LB_TABLE))
    s = res.summary
    print(f"max |deviation| {format_number(s['max_abs_deviation_mm'], 2)} mm (target {s['target_abs_deviation_mm']} mm: "
          f"{'met' if s['target_met'] else 'NOT met'}); {s['elapsed_s']:.0f} s; tables in {args.out}")
    return 0


def _crane(args) -> int:
    from experiments.crane_circles import CRANE_TABLE, crane_circles_experiment
    from experiments.report import markdown_table
    from experiments.setup import parse_overrides, parse_range
    from stereotrack.cli import print_json

    booms = parse_range(args.boom_angles)
    res = crane_circles_experiment(boom_angles_deg=booms, points=args.points, sweep_s=args.sweep_s, lift_s=args.lift_s,
                                      amplitude_deg=args.amplitude_deg, rig_path=_rig_path(args), out_dir=args.out,
                                      vr_yaml=args.virtual_rig, overrides=parse_overrides(args.set),
                                      progress=not args.json and sys.stderr.isatty(), tracker_config=_tracker_config(args),
                                      clock=args.clock)
    if args.json:
        print_json(res.to_json())
        return 0
    print(f"rig: {res.summary['note']}")
    print(markdown_table(res.rows, CRANE_TABLE))
    s = res.summary
    print("worst: " + ", ".join(f"{k} {format_number(v, 3)} ({'met' if s['target_met'][k] else 'NOT met'})"
                                for k, v in s["worst"].items()) + f"; {s['elapsed_s']:.0f} s; tables in {args.out}")
    return 0


def _rig_path(args) -> str:
    return virtual_rig_file(args.rig)


def _budget(args) -> int:
    from experiments.budget import error_budget
    from experiments.setup import make_virtual_rig, parse_overrides
    from stereotrack.cli import print_json

    if not args.sigma_px >= 0 or args.samples < 1:
        raise InputError("--sigma-px must be >= 0 and --samples >= 1")
    vr = make_virtual_rig(args.virtual_rig, parse_overrides(args.set))
    rig = None
    path = virtual_rig_file(args.rig)
    if path != SIMULATOR_TRUTH:
        from hardware.rig import Rig

        rig = Rig.load(path)
    res = error_budget(vr, rig, kind=args.kind, sigma_px=args.sigma_px, samples=args.samples,
                          slew_rate_deg_s=args.slew_rate_deg_s)
    res["rig"] = str(path)
    if args.json:
        print_json(res)
        return 0
    print(f"error budget ({args.kind}, {res['configurations']} configurations, sigma_px {args.sigma_px}):")
    for s, v in res["sources"].items():
        print(f"  {s:12s} " + ", ".join(f"{k} {x:.3f}" for k, x in v.items()))
    print("  combined (random sources, RSS): " + ", ".join(f"{k} {x:.3f}" for k, x in res["combined_rms"].items()))
    return 0
