"""The rail job end to end: images + nominal arch/CNC poses + calibration -> fused cloud,
camera refinement, coverage verdict.

``reconstruct_rail`` runs, for one configuration:

1. (``refine=True``) each camera's orientation from the direction of the CNC travel seen in
   feature matches between two of its stations (``refine.travel_direction``): this fixes the
   pitch and yaw of the mounting, which decide the rectification;
2. the rectified dense stereo of the planned pairs with these poses;
   (``refine_poses=True``) instead: the bundle adjustment of the CNC stations and the arch
   mountings from feature tracks with the rig file's error magnitudes as priors
   (``tracks.feature_tracks``, ``bundle.adjust_poses``), for a CNC or arch less precise than
   the dense stereo needs;
3. (``refine=True``) the multi-view adjustment of each camera's roll about the rail axis and
   its shift across the rail, from the overlap of the cameras' clouds, with the rig file's
   tolerances as priors (``refine.refine_cameras``), applied to the points;
4. fusion with cross-view support, and the coverage report against the nominal section.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from hardware.rail_arch import ArchConfig, ArchRig
from hardware.rail_profile import RailSection
from inspection.cloud_io import Cloud
from inspection.rail.bundle import PoseAdjustment, PosePriors, adjust_poses
from inspection.rail.coverage import Coverage, coverage_report
from inspection.rail.reconstruct import (
    PairCloud,
    ReconParams,
    camera_clouds,
    fuse,
    match_pairs,
    params_for_section,
    plan_pairs,
)
from inspection.rail.refine import (
    Refinement,
    refine_cameras,
    rotation_from_travel,
    travel_direction,
)
from inspection.rail.tracks import feature_tracks
from vision.errors import EstimationError


@dataclass(frozen=True, eq=False)
class RailReconstruction:
    """Result of :func:`reconstruct_rail`."""

    cloud: Cloud
    support: np.ndarray
    coverage: Coverage
    refinement: Refinement | None
    pairs: list[PairCloud]
    seconds: dict
    pose_adjustment: PoseAdjustment | None = None

    def summary(self) -> dict:
        r = self.refinement
        return {
            "points": len(self.cloud), "success": self.coverage.success, "reason": self.coverage.reason,
            "coverage": self.coverage.to_dict(), "pairs": len(self.pairs),
            "pair_valid_fraction_median": float(np.median([p.valid_fraction for p in self.pairs])) if self.pairs else 0.0,
            "refinement": None if r is None else {
                "residual_before_mm": r.residual_before_m * 1e3, "residual_after_mm": r.residual_after_m * 1e3,
                "iterations": r.iterations,
                "rotation_deg": [float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))) for R in r.rotation],
                "shift_mm": (r.shift_m * 1e3).tolist()},
            "pose_adjustment": None if self.pose_adjustment is None else self.pose_adjustment.summary(),
            "seconds": self.seconds,
        }


def correct_rotations(images: np.ndarray, T_world_cam: np.ndarray, config: ArchConfig, camera,
                      params: ReconParams, min_inliers: int = 50, max_correction_deg: float = 2.0) -> np.ndarray:
    """Poses with each camera's orientation corrected so that the CNC travel (world +x) runs
    along the direction measured from feature matches between two of its stations (the
    middle ones, one pair baseline apart). Cameras with too few matches, or whose measured
    direction is implausibly far (> ``max_correction_deg``) from the nominal one (a degenerate
    feature set), keep the nominal orientation."""
    n_st, n_cam = images.shape[:2]
    k = max(1, min(n_st - 1, int(round(params.target_baseline_m / config.step_m))))
    i0 = max(0, (n_st - 1 - k) // 2)
    out = np.array(T_world_cam, dtype=float)
    travel = T_world_cam[i0 + k, 0, :3, 3] - T_world_cam[i0, 0, :3, 3]
    for j in range(n_cam):
        t, n_in = travel_direction(camera, images[i0, j], images[i0 + k, j])
        if n_in < min_inliers:
            continue
        R = rotation_from_travel(T_world_cam[i0, j, :3, :3], t, travel)
        dR = R @ T_world_cam[i0, j, :3, :3].T
        if np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) > max_correction_deg:
            continue
        out[:, j, :3, :3] = R
    return out


def _corrected(pc: PairCloud, ref: Refinement, poses: np.ndarray) -> PairCloud:
    j = pc.pair.cam_a
    if pc.pair.kind != "along" or not len(pc.p_world_m):
        return pc
    o = 0.5 * (poses[pc.pair.station_a, j, :3, 3] + poses[pc.pair.station_b, j, :3, 3])
    p = ref.correct_points(j, pc.p_world_m.astype(float), o[None])
    return replace(pc, p_world_m=p.astype(np.float32))


def reconstruct_rail(images: np.ndarray, T_world_cam: np.ndarray, config: ArchConfig, rig: ArchRig,
                     section: RailSection, length_m: float, *, params: ReconParams | None = None,
                     refine: bool = True, refine_poses: bool = False, workers: int = 0,
                     scheduler: str | None = None, progress: bool = True) -> RailReconstruction:
    """Reconstruct one configuration.

    Parameters
    ----------
    images : (n_stations, n_cameras, H, W) uint8.
    T_world_cam : (n_stations, n_cameras, 4, 4) nominal poses (``rail_arch.nominal_poses``).
    config, rig : the arch configuration and rig file (camera model, tolerances).
    section, length_m : the nominal rail on the bed (measurement volume, coverage reference).
    refine_poses : bundle-adjust the stations and mountings from feature tracks (step 1).
    """
    params = params or params_for_section(section)
    n_st, n_cam = images.shape[:2]
    if T_world_cam.shape[:2] != (n_st, n_cam):
        raise EstimationError(f"poses {T_world_cam.shape[:2]} do not match images {images.shape[:2]}")
    if n_st < 2:
        raise EstimationError(f"{config.label}: one station only; along-rail stereo needs two")
    x_range = (0.0, length_m)
    secs: dict = {}
    pairs = plan_pairs(config, n_st, params)
    poses = T_world_cam
    ref = adj = None
    t0 = time.perf_counter()
    if refine_poses:
        adj = refine_pose_bundle(images, T_world_cam, config, rig, workers, scheduler)
        poses = adj.T_world_cam
        secs["pose_adjustment_s"] = time.perf_counter() - t0
    elif refine:
        poses = correct_rotations(images, T_world_cam, config, rig.camera, params)
        secs["travel_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pcs = match_pairs(pairs, rig.camera, images, poses, x_range, params, workers, scheduler, progress)
    secs["stereo_s"] = time.perf_counter() - t0
    if refine and n_cam >= 2:
        t0 = time.perf_counter()
        pts, origins = camera_clouds(pcs, poses, n_cam)
        e = rig.errors
        ref = refine_cameras(pts, origins, config.angles_deg, dofs=(0, 4, 5),
                             sigma_rot_rad=np.deg2rad(max(1e-3, e.get("camera_rotation_sigma_deg", 0.2))),
                             sigma_pos_m=max(1e-5, e.get("camera_position_sigma_m", 3e-4)))
        pcs = [_corrected(pc, ref, poses) for pc in pcs]
        secs["refine_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    try:
        cloud, support = fuse(pcs, params)
    except EstimationError:
        cloud, support = Cloud(np.zeros((0, 3))), np.zeros(0, int)
    secs["fuse_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    raw = np.concatenate([p.p_world_m for p in pcs if len(p.p_world_m)] or [np.zeros((0, 3), np.float32)])
    if len(raw) > 2_000_000:
        raw = raw[np.random.default_rng(0).choice(len(raw), 2_000_000, replace=False)]
    cov = coverage_report(cloud.points_m, section, poses[0], config.angles_deg, length_m,
                          raw_points_m=raw.astype(float), min_support=params.min_support)
    secs["coverage_s"] = time.perf_counter() - t0
    return RailReconstruction(cloud, support, cov, ref, pcs, secs, adj)


def refine_pose_bundle(images: np.ndarray, T_world_cam: np.ndarray, config: ArchConfig, rig: ArchRig,
                       workers: int = 0, scheduler: str | None = None) -> PoseAdjustment:
    """Feature tracks over all views, then the station/mounting bundle adjustment."""
    from functools import partial

    from inspection.fanout import map_tasks

    mapper = partial(map_tasks, workers=workers, scheduler=scheduler, progress=False)
    tr = feature_tracks(images, T_world_cam, config, rig.camera, mapper=mapper)
    if tr.n_tracks < 50:
        raise EstimationError(f"{config.label}: only {tr.n_tracks} feature tracks; too few to adjust the poses")
    x0 = T_world_cam[0, 0, 0, 3]
    return adjust_poses(tr, T_world_cam, rig.arch_centre(x0), PosePriors.from_errors(rig.errors), rig.camera.fx)
