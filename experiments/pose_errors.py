"""Where a virtual-rig tracking run's tip error comes from: every camera pose the loop used
against the simulator's truth, frame by frame.

A run of ``stereotrack track --record DIR/rec.rrd --save-truth DIR`` leaves the loop's camera
poses (``world/cam*``, after the angle refinement), its tips and the truth (per rendered frame:
the true camera pose at mid-exposure). This compares them (truth only for scoring): each
camera's rotation error about its own x (image rows: the tilt direction), y (the pan direction)
and z axes, its centre error, the tip error per world axis, and how much of the tip error a
linear fit on the cameras' rotation errors explains (R^2). Used to show that the vertical tip
error of the crane runs is the sum of both cameras' errors about their x axes (the common part
the board cannot see).

    python -m experiments.pose_errors DIR [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from vision.transforms import log_so3


def match_truth(t_ns: np.ndarray, truth_t_ns: np.ndarray) -> np.ndarray:
    """Index of the truth frame nearest in time to each of ``t_ns`` (truth times sorted or not)."""
    order = np.argsort(truth_t_ns, kind="stable")
    ts = truth_t_ns[order]
    k = np.clip(np.searchsorted(ts, t_ns), 1, len(ts) - 1)
    k -= (t_ns - ts[k - 1]) < (ts[k] - t_ns)
    return order[k]


def pose_errors(T_est: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation error (N, 3) [rad] about the true camera's x, y, z axes: log(R_true^T R_est),
    centre error (N, 3) [m], world frame: estimate minus truth) of camera poses T_world_cam."""
    rot = log_so3(np.einsum("kji,kjl->kil", T_true[:, :3, :3], T_est[:, :3, :3]))
    return rot, T_est[:, :3, 3] - T_true[:, :3, 3]


def explained(y: np.ndarray, X: np.ndarray) -> float:
    """R^2 of the least-squares fit of ``y`` on the columns of ``X`` plus a constant."""
    A = np.column_stack([X, np.ones(len(y))])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    r = y - A @ coef
    v = float(np.var(y))
    return float(1.0 - np.var(r) / v) if v > 0 else 0.0


def analyse(run_dir: str | Path, worst: int = 10) -> dict:
    from hardware.sim.truth import load_truth
    from tracker.recording import read_recording, transforms

    run_dir = Path(run_dir)
    rec_path = run_dir / "rec.rrd"
    if not rec_path.is_file():
        raise FileNotFoundError(f"{rec_path}: no recording (run track with --record {rec_path} --save-truth {run_dir})")
    truth, _ = load_truth(run_dir)
    cams = sorted({str(c) for c in truth["camera"]})
    rec = read_recording(rec_path, contents=["/world/tip", "/world/tip_truth"] + [f"/world/{c}" for c in cams])

    def positions_by_frame(name):
        es = rec[name]
        return dict(zip(es.frame.tolist(), es.values("positions").reshape(-1, 3).astype(float), strict=True))

    tip, true_by_frame = positions_by_frame("world/tip"), positions_by_frame("world/tip_truth")
    frames = np.array(sorted(f for f in tip if f in true_by_frame), np.int64)
    d_tip = np.array([tip[f] - true_by_frame[f] for f in frames.tolist()])
    out: dict = {"run": str(run_dir), "pairs": int(len(frames)), "cameras": {}}
    rot_cols = []
    for c in cams:
        es = rec[f"world/{c}"]
        by_frame = {f: i for i, f in enumerate(es.frame.tolist())}
        rows = np.array([by_frame.get(f, -1) for f in frames.tolist()])
        if np.any(rows < 0):
            raise ValueError(f"{rec_path}: no pose of {c} for {int(np.sum(rows < 0))} tip frames")
        T_est = transforms(es)[rows]
        m = truth["camera"] == c
        idx = np.flatnonzero(m)[match_truth(es.capture_time_ns[rows], truth["t_stamp_ns"][m])]
        rot, dc = pose_errors(T_est, truth["T_world_cam"][idx])
        rot_cols.append(rot)
        out["cameras"][c] = {"rotation_rms_mdeg": (np.degrees(np.sqrt(np.mean(rot**2, 0))) * 1e3).round(2).tolist(),
                             "centre_rms_mm": (np.sqrt(np.mean(dc**2, 0)) * 1e3).round(3).tolist()}
    R = np.concatenate(rot_cols, axis=1)  # (N, 3 * cameras)
    x_sum = sum(r[:, 0] for r in rot_cols)
    out["tip_rms_mm"] = (np.sqrt(np.mean(d_tip**2, 0)) * 1e3).round(3).tolist()
    out["vertical_vs_sum_of_x_rotations_corr"] = round(float(np.corrcoef(d_tip[:, 2], x_sum)[0, 1]), 4)
    out["explained_by_rotations_r2"] = [round(explained(d_tip[:, k], R), 4) for k in range(3)]
    order = np.argsort(-np.abs(d_tip[:, 2]))[:worst]
    out["worst_vertical"] = [{"frame": int(frames[i]), "tip_error_mm": (d_tip[i] * 1e3).round(2).tolist(),
                              "x_rotation_mdeg": [round(float(np.degrees(r[i, 0]) * 1e3), 1) for r in rot_cols]}
                             for i in order]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.pose_errors", description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", help="directory with rec.rrd and the saved truth (track --record DIR/rec.rrd --save-truth DIR)")
    ap.add_argument("--worst", type=int, default=10, help="frames with the largest vertical tip error to list")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        res = analyse(args.run_dir, worst=args.worst)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"{res['pairs']} pairs; tip error RMS x/y/z {res['tip_rms_mm']} mm")
    for c, v in res["cameras"].items():
        print(f"  {c}: rotation error RMS about x/y/z {v['rotation_rms_mdeg']} mdeg, centre {v['centre_rms_mm']} mm")
    print(f"  vertical tip error vs the sum of the cameras' x rotations: r = {res['vertical_vs_sum_of_x_rotations_corr']}")
    print(f"  tip error explained by the cameras' rotation errors (R^2 x/y/z): {res['explained_by_rotations_r2']}")
    for w in res["worst_vertical"]:
        print(f"    frame {w['frame']}: tip error {w['tip_error_mm']} mm, x rotations {w['x_rotation_mdeg']} mdeg")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
