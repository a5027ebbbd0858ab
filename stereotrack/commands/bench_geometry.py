"""`stereotrack bench geometry`: triangulation methods and circle fits side by side.

Synthetic, seeded truth in the virtual rig's geometry (two 1626x1236 cameras, fx 2727 px,
mild distortion, 4 m baseline, points ~5 m away): for each triangulation method the time per
call (median, p99) for one frame's worth of points, the 3D error against the truth, and the
reprojection error; then the 3D circle fit of a crane-tip-like trajectory (seed 002: ~350
points on a 2.7-3.9 m radius circle) with and without the robust variant.
"""

from __future__ import annotations

import time

import numpy as np


def register(sub, group) -> None:
    bench = group("bench", "benchmarks (median, p99)")
    p = bench.add_parser(
        "geometry",
        help="triangulation methods and circle fits: time per call and error vs synthetic truth",
        description="Time triangulate_pixels (midpoint, dlt, optimal, reprojection) and fit_circle_3d "
        "on seeded synthetic data and score them against the truth.",
    )
    p.add_argument("--points", type=int, default=16, help="points per triangulation call (default 16 = 4 markers)")
    p.add_argument("--repeats", type=int, default=300, help="timed calls per method (default 300)")
    p.add_argument("--sigma-px", type=float, default=0.3, help="pixel noise sigma (default 0.3 px)")
    p.add_argument("--circle-points", type=int, default=350, help="points on the fitted circle (default 350)")
    p.add_argument("--circle-noise-m", type=float, default=0.002, help="3D noise on circle points (default 2 mm)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def _time(fn, repeats: int) -> dict:
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    a = np.asarray(t) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99))}


def run(args) -> int:
    from scipy.spatial.transform import Rotation
    from tqdm import tqdm

    from stereotrack.cli import print_json
    from vision.camera import CameraModel
    from vision.errors import InputError
    from vision.fit import fit_circle_3d
    from vision.transforms import invert_T, look_at
    from vision.triangulation import point_covariance, triangulate_pixels

    if args.points < 1 or args.repeats < 10 or args.circle_points < 10 or args.sigma_px < 0:
        raise InputError("--points >= 1, --repeats >= 10, --circle-points >= 10 and --sigma-px >= 0 are required")
    rng = np.random.default_rng(args.seed)
    K = np.array([[2727.0, 0, 812.5], [0, 2727.0, 617.5], [0, 0, 1]])
    cam = CameraModel(K, [-0.12, 0.08, 4e-4, -3e-4, 0.01], (1626, 1236))
    target = np.array([2.0, 5.0, 0.5])
    Ts = [look_at([0, 0, 0], target), look_at([4, 0, 0], target)]
    # Accuracy over many points; timing on one frame's worth.
    n_acc = 2000
    p_true = rng.uniform(target - 0.6, target + 0.6, (n_acc, 3))
    uv = [cam.project_world(invert_T(T), p_true) + rng.normal(0, args.sigma_px, (n_acc, 2)) for T in Ts]
    frame = [u[: args.points] for u in uv]
    methods = ["midpoint", "dlt", "optimal", "reprojection"]
    cov = point_covariance([cam] * 2, Ts, p_true, max(args.sigma_px, 1e-6))
    predicted_mm = float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2)))) * 1e3
    out: dict = {"sigma_px": args.sigma_px, "points_per_call": args.points, "triangulation": {},
                 "predicted_rms_err_mm": predicted_mm}
    for m in tqdm(methods, desc="triangulation", disable=args.json, file=None):
        r = triangulate_pixels([cam] * 2, Ts, uv, m)
        e = np.linalg.norm(r.p_world_m - p_true, axis=1)
        out["triangulation"][m] = {
            **_time(lambda m=m: triangulate_pixels([cam] * 2, Ts, frame, m), args.repeats),
            "rms_err_mm": float(np.sqrt(np.mean(e**2)) * 1e3),
            "max_err_mm": float(e.max() * 1e3),
            "median_reproj_max_px": float(np.median(r.reproj_err_px)),
        }
    R = Rotation.from_rotvec([0.05, -0.03, 0.4]).as_matrix()
    radius, center = 3.2, np.array([2.0, 5.0, 1.0])
    t = rng.uniform(0, 2 * np.pi, args.circle_points)
    pc = np.c_[radius * np.cos(t), radius * np.sin(t), np.zeros_like(t)] @ R.T + center
    pc += rng.normal(0, args.circle_noise_m, pc.shape)
    out["circle_3d"] = {}
    for name, kw in (("plane+hyper", {"refine_3d": False}), ("3d_geometric", {}), ("ransac", {"robust": True})):
        f = fit_circle_3d(pc, **kw)
        out["circle_3d"][name] = {
            **_time(lambda kw=kw: fit_circle_3d(pc, **kw), max(10, args.repeats // 10)),
            "radius_err_mm": float((f.radius - radius) * 1e3),
            "center_err_mm": float(np.linalg.norm(f.center - center) * 1e3),
            "normal_err_deg": float(np.degrees(np.arccos(min(1.0, abs(f.normal @ R[:, 2]))))),
            "flatness_mm": f.flatness_m * 1e3,
        }
    if args.json:
        print_json(out)
        return 0
    print(f"triangulation, 2 views, {args.points} points per call, sigma {args.sigma_px} px "
          f"(first-order predicted RMS error {predicted_mm:.3f} mm)")
    print(f"{'method':<14}{'median ms':>10}{'p99 ms':>9}{'rms mm':>9}{'max mm':>9}{'reproj px':>11}")
    for m, s in out["triangulation"].items():
        print(f"{m:<14}{s['median_ms']:>10.3f}{s['p99_ms']:>9.3f}{s['rms_err_mm']:>9.3f}{s['max_err_mm']:>9.3f}"
              f"{s['median_reproj_max_px']:>11.3f}")
    print(f"\ncircle 3D fit, {args.circle_points} points, radius {radius} m, noise {args.circle_noise_m * 1e3:g} mm")
    print(f"{'method':<14}{'median ms':>10}{'p99 ms':>9}{'dR mm':>8}{'dC mm':>8}{'dn deg':>8}{'flat mm':>9}")
    for m, s in out["circle_3d"].items():
        print(f"{m:<14}{s['median_ms']:>10.3f}{s['p99_ms']:>9.3f}{s['radius_err_mm']:>8.3f}{s['center_err_mm']:>8.3f}"
              f"{s['normal_err_deg']:>8.4f}{s['flatness_mm']:>9.3f}")
    return 0
