"""Cost per stereo pair of the per-frame angle refinement (:mod:`tracker.angle_refine`): the live
solver (analytic Jacobian, Gauss-Newton) side by side with the SciPy reference (numerical
Jacobian), on the same pairs.

The pairs: the virtual rig's tip board where the crane's default slew puts it (boom angle and
slew sampled over the +-60 deg sweep), both gimbals aimed at it by the true rig, every board
corner projected by the true cameras with 0.3 px noise (what the loop's detection measures), the
encoder angles 0.03 deg off (the play and encoder residual) and the start pose a few mm off (the
triangulated fit). Both solvers get identical inputs; the figures are wall time per pair (median
and p90, ``time.perf_counter``, one thread), so give the load with them (printed).

    python -m experiments.refine_bench [--pairs 40] [--json]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np


def synthetic_pairs(n_pairs: int, *, seed: int = 0, noise_px: float = 0.3, angle_err_deg: float = 0.03):
    """``n_pairs`` refinement inputs on the virtual rig (module docstring): a list of dicts with
    the keyword arguments of :func:`tracker.angle_refine.refine_measurement` plus ``true_angles``."""
    from hardware.gimbal import aim_angles
    from hardware.sim.scene import CraneState
    from hardware.sim.virtual_rig import DEFAULT, VirtualRig
    from tracker.board import board_model_from_rig
    from vision.transforms import exp_so3, invert_T, make_T

    rng = np.random.default_rng(seed)
    vr = VirtualRig.from_yaml(DEFAULT)
    rig = vr.truth_rig()
    board = board_model_from_rig(rig)
    gimbals = {g.camera: g for g in rig.gimbals.values()}
    cameras = {c: rig.cameras[c] for c in gimbals}
    motion = dict((vr.config.get("crane") or {}).get("motion") or {})
    boom = math.radians(float(motion.get("boom_deg", 77.0)))
    amp = math.radians(float(motion.get("slew_amplitude_deg", 60.0)))
    out = []
    while len(out) < n_pairs:
        T_wb = vr.crane.T_world_board(state=CraneState(float(rng.uniform(-amp, amp)), boom))
        true_th, markers = {}, {}
        for c, g in gimbals.items():
            th = aim_angles(g, T_wb[:3, :3] @ board.centre_m + T_wb[:3, 3])
            T_cb = invert_T(g.T_world_cam(*th)) @ T_wb
            P = board.corners_board_m.reshape(-1, 3)
            p = P @ T_cb[:3, :3].T + T_cb[:3, 3]
            uv = cameras[c].project(p).reshape(-1, 4, 2)
            seen = np.all(cameras[c].in_image(uv.reshape(-1, 2), 5).reshape(-1, 4), axis=1)
            true_th[c] = th
            markers[c] = (board.ids[seen], uv[seen] + rng.normal(0, noise_px, uv[seen].shape))
        if min(len(m[0]) for m in markers.values()) < 4:
            continue
        enc = {c: tuple(np.add(true_th[c], np.radians(rng.normal(0, angle_err_deg, 2)))) for c in gimbals}
        start = make_T(exp_so3(rng.normal(0, 1e-3, 3)) @ T_wb[:3, :3], T_wb[:3, 3] + rng.normal(0, 3e-3, 3))
        out.append({"pair_markers": markers, "angles_rad": enc, "cameras": cameras, "gimbals": gimbals,
                    "board": board, "T_world_board0": start, "true_angles": true_th})
    return out


def _differential_deg(angles: dict, truth: dict) -> float:
    """The observable angle error: one camera's (pan, tilt) error minus the other's [deg]."""
    a, b = (np.subtract(angles[c], truth[c]) for c in truth)
    return float(np.linalg.norm(np.degrees(a - b)))


def run_bench(n_pairs: int = 40, *, seed: int = 0) -> dict:
    from tracker.angle_refine import refine_measurement

    pairs = synthetic_pairs(n_pairs, seed=seed)
    res: dict = {}
    refined = {}
    for solver in ("gauss-newton", "scipy"):
        ts, errs = [], []
        refined[solver] = []
        for p in pairs:
            kw = {k: v for k, v in p.items() if k != "true_angles"}
            t0 = time.perf_counter()
            r = refine_measurement(**kw, solver=solver)
            ts.append(time.perf_counter() - t0)
            refined[solver].append(r.angles_rad)
            errs.append(_differential_deg(r.angles_rad, p["true_angles"]))
        res[solver] = {"ms_per_pair_median": float(np.median(ts) * 1e3), "ms_per_pair_p90": float(np.percentile(ts, 90) * 1e3),
                       "differential_angle_error_deg_rms": float(np.sqrt(np.mean(np.square(errs))))}
    diff = [max(abs(a - b) for c in f for a, b in zip(f[c], s[c], strict=True))
            for f, s in zip(refined["gauss-newton"], refined["scipy"], strict=True)]
    before = [_differential_deg(p["angles_rad"], p["true_angles"]) for p in pairs]
    return {"pairs": len(pairs), "corners_per_pair_median": float(np.median(
                [sum(4 * len(m[0]) for m in p["pair_markers"].values()) for p in pairs])),
            "solvers": res,
            "speedup_median": res["scipy"]["ms_per_pair_median"] / res["gauss-newton"]["ms_per_pair_median"],
            "encoder_differential_angle_error_deg_rms": float(np.sqrt(np.mean(np.square(before)))),
            "solvers_max_angle_difference_deg": float(np.degrees(max(diff))),
            "load_average": list(os.getloadavg())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.refine_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=40, help="number of stereo pairs (default 40)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.pairs < 1:
        print("--pairs must be >= 1", file=sys.stderr)
        return 2
    out = run_bench(args.pairs, seed=args.seed)
    if args.json:
        import json

        print(json.dumps(out))
    else:
        for s, r in out["solvers"].items():
            print(f"{s:13s} {r['ms_per_pair_median']:8.2f} ms/pair median, p90 {r['ms_per_pair_p90']:8.2f} ms, "
                  f"differential angle error {r['differential_angle_error_deg_rms']:.4f} deg RMS")
        print(f"speed-up {out['speedup_median']:.0f}x; encoder error before {out['encoder_differential_angle_error_deg_rms']:.4f} deg; "
              f"solvers differ by <= {out['solvers_max_angle_difference_deg']:.5f} deg; {out['pairs']} pairs, "
              f"{out['corners_per_pair_median']:.0f} corners; load {out['load_average']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
