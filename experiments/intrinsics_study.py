"""Step 1 (intrinsics) alone on the virtual rig, scored against the simulator's true cameras.

Captures the step-1 chessboard views exactly as ``calibrate all --sim --clock sim`` does (same
seed, same poses; optionally another plan), then calibrates each camera with every lens model
and reports the principal point / focal errors against the truth, the held-out reprojection
error the model choice uses (:mod:`calibration.lens_model`), and the detection error of every
corner (detected minus the true projection): its mean over the image and its correlation with
the board's tilt, i.e. whether the corner finder itself biases the principal point. Truth is
read here only, after estimating.

    python -m experiments.intrinsics_study [--views 40] [--tilt 45] [--spread 1.5] [--distances 1.2 1.55 1.85]
                                           [--pickle F] [--load F] [--json]
    (the plan before: --views 14 --tilt 28 --spread 1 --distances 1.55 1.85)
"""

from __future__ import annotations

import argparse
import json
import pickle

import numpy as np


def capture(n_views: int = 40, seed: int = 0, **plan) -> dict:
    """Step-1 views of both cameras, rendered by the virtual rig's cameras (its imaging settings,
    noise and blur) at the board poses of ``calibrate all`` (the session's generator, same seed:
    same poses; ``plan``: the keywords of ``_chessboard_poses``, default the procedure's), with
    each pose and the truth cameras kept for scoring. The servos and the bus
    are not run (the cameras sit at home): seconds instead of minutes on a loaded machine."""
    from calibration.intrinsics import ViewObservation
    from calibration.procedure import ProcedureSettings, _chessboard_poses
    from hardware.sim.sim_clock import SimClock
    from hardware.sim.virtual_rig import DEFAULT, VirtualRig
    from vision.calib_boards import Chessboard

    st = ProcedureSettings()
    plan = {"max_tilt_deg": st.intrinsics_tilt_deg, "spread": st.intrinsics_spread,
            "distances_m": st.intrinsics_distances_m, **plan}
    vr = VirtualRig.from_yaml(DEFAULT, clock=SimClock())
    rng = np.random.default_rng(seed)
    board = Chessboard(11, 8, 0.05)
    out = {"cams": {}, "board": board.spec()}
    for cam in sorted(vr.true_cameras):
        src = vr.cameras[cam]
        T_wc = vr.sim_camera_pose(cam)
        Ts = _chessboard_poses(n_views, board, rng, **plan)
        views, kept_T, true_uv = [], {}, {}
        for k, T in enumerate(Ts):
            if "calib_board" in vr.scene:
                vr.scene.remove("calib_board")
            vr.scene.add("calib_board", board, T_wc @ T, present=True, px_per_m=4000.0)
            img, _ = src.render_at(vr.clock(), T_world_cam=T_wc)
            det = board.detect_points(img)
            if det is None or len(det) == 0:
                continue
            views.append(ViewObservation(f"{cam}-view{k:02d}", det.ids, det.corners_px, det.object_points_m))
            kept_T[k] = T
            true_uv[k] = vr.true_cameras[cam].project(det.object_points_m @ T[:3, :3].T + T[:3, 3])
        vr.scene.remove("calib_board")
        out["cams"][cam] = {"views": views, "size": vr.true_cameras[cam].image_size, "T_cam_board": kept_T,
                            "true_uv": true_uv, "truth": vr.true_cameras[cam]}
    return out


def score(data: dict, models=("standard", "rational", "thin_prism", "tilted")) -> dict:
    from calibration.intrinsics import solve_opencv
    from calibration.lens_model import MAX_FOLDS, held_out_rms

    rows = {}
    for cam, d in data["cams"].items():
        tc = d["truth"]
        views = d["views"]
        det = []
        for v in views:
            k = int(v.path.rsplit("view", 1)[1])
            det.append(v.corners_px - d["true_uv"][k])
        det_all = np.vstack(det)
        r = {"n_views": len(views), "detection_bias_px": det_all.mean(0).tolist(),
             "detection_rms_px": float(np.sqrt(np.mean(np.sum(det_all**2, 1))))}
        # calibrating on the TRUE corner positions: what the model/plan alone give
        from calibration.intrinsics import ViewObservation

        exact = [ViewObservation(v.path, v.ids, d["true_uv"][int(v.path.rsplit("view", 1)[1])], v.object_points_m)
                 for v in views]
        for m in models:
            rms, K, _, _, _, std, _ = solve_opencv(views, d["size"], m)
            folds = min(len(views), MAX_FOLDS)
            Ke = solve_opencv(exact, d["size"], m)[1]
            Kt = tc.K
            r[m] = {"rms_px": float(rms), "held_out_rms_px": held_out_rms(views, d["size"], m, folds),
                    "pp_err_px": [float(K[0, 2] - Kt[0, 2]), float(K[1, 2] - Kt[1, 2])],
                    "pp_sigma_px": [float(std[2, 0]), float(std[3, 0])],
                    "f_err_pct": float(100 * (K[0, 0] / Kt[0, 0] - 1)),
                    "pp_err_exact_corners_px": [float(Ke[0, 2] - Kt[0, 2]), float(Ke[1, 2] - Kt[1, 2])]}
        rows[cam] = r
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tilt", type=float, help="max board tilt [deg] (default: the procedure's)")
    ap.add_argument("--spread", type=float, help="board directions times this (default: the procedure's)")
    ap.add_argument("--distances", type=float, nargs="+", help="board distances [m] (default: the procedure's)")
    ap.add_argument("--pickle", help="keep the captured views here")
    ap.add_argument("--load", help="score views kept with --pickle instead of capturing")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if a.load:
        with open(a.load, "rb") as f:
            data = pickle.load(f)
    else:
        plan = {k: v for k, v in (("max_tilt_deg", a.tilt), ("spread", a.spread),
                                  ("distances_m", tuple(a.distances) if a.distances else None)) if v is not None}
        data = capture(a.views, a.seed, **plan)
        if a.pickle:
            with open(a.pickle, "wb") as f:
                pickle.dump(data, f)
    rows = score(data)
    print(json.dumps(rows, indent=None if a.json else 1))


if __name__ == "__main__":
    main()
