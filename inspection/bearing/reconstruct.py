"""Point cloud of a bearing from a pseudo-stereo sweep, in metres, in the rail frame.

Stages (each a function; :func:`reconstruct` chains them):

1. :func:`inspection.bearing.poses.refine_positions`: camera positions along the rail from the
   step counts, refined against backlash by a 1-D bundle adjustment of SIFT tracks.
2. Dense stereo of image pairs ``(i, i + pair_step)``: rectification of the known-pose pair,
   OpenCV StereoSGBM with a left-right check (:mod:`vision.dense_stereo`).
3. Fusion: the pairs' points in the common rail frame (the camera frame at home, ``T_rail_cam_i
   = [I | s_i e]``) are merged on a voxel grid: each voxel keeps the mean position and colour of
   its points and how many pairs saw it; voxels seen by fewer than ``min_views`` pairs are
   dropped (isolated mismatches rarely repeat across pairs).

Before fusion every pair drops the points it sees at grazing incidence (the angle between the
surface normal, from its own depth map, and the viewing ray beyond ``max_incidence_deg``). Block
matching on a surface that steep (foreshortened 3x and more within the block) is biased
outward: on the plates' sides of a 30 deg landing the points beyond 70 deg sat +0.34 mm
(70-80 deg) and +1.6 mm (80-90 deg) outside the true circle, against <= 0.08 mm below 70 deg,
and as they cluster at the ends of the seen arc they pulled the circle fits (the one Table III
run 0.63 mm off, seed 35007).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from inspection.bearing.capture import Capture
from inspection.bearing.poses import PoseRefinement, refine_positions
from inspection.cloud_io import Cloud
from vision.dense_stereo import DenseResult, RectifiedPair, SgbmParams, match_pair, rectify_pair
from vision.errors import EstimationError
from vision.transforms import make_T


@dataclass(frozen=True)
class ReconstructionSettings:
    """Knobs of :func:`reconstruct` (defaults used by every command and experiment)."""

    pair_step: int = 1
    depth_min_m: float = 0.05
    depth_max_m: float = 0.45
    voxel_m: float = 0.0015
    min_views: int = 2
    refine_poses: bool = True
    sgbm: SgbmParams = field(default_factory=lambda: SgbmParams(block_size=5, uniqueness_ratio=8))
    min_texture_dn: float = 2.0
    max_incidence_deg: float = 70.0
    normal_step_px: int = 3


@dataclass(frozen=True)
class Reconstruction:
    """A fused cloud and how it was made."""

    cloud: Cloud
    positions_m: np.ndarray
    poses: PoseRefinement | None
    pair_points: list[int]
    seconds: dict


def pose_of(position_m: float, rail_dir_cam: np.ndarray) -> np.ndarray:
    """T_rail_cam of the camera at a rail position (the camera translates only)."""
    return make_T(np.eye(3), position_m * np.asarray(rail_dir_cam, float))


def incidence_deg(pair: RectifiedPair, res: DenseResult, step_px: int = 3) -> np.ndarray:
    """Angle [deg] between each point's surface normal and its viewing ray (N,), NaN where the
    depth map has no valid neighbours ``step_px`` away (holes, image border).

    The normal is the cross product of central differences of the left rectified camera's point
    map over ``2 step_px`` pixels (a wider stencil than SGBM's sub-pixel noise needs)."""
    w, h = pair.size
    u, v = np.rint(res.uv_rect_px).astype(int).T
    z = res.depth_m
    P = np.full((h, w, 3), np.nan)
    P[v, u] = np.c_[(u - pair.cx_px) * z / pair.f_px, (v - pair.cy_px) * z / pair.f_px, z]
    k = int(step_px)
    du = np.full_like(P, np.nan)
    dv = np.full_like(P, np.nan)
    du[:, k:-k] = P[:, 2 * k:] - P[:, :-2 * k]
    dv[k:-k] = P[2 * k:] - P[:-2 * k]
    n = np.cross(du[v, u], dv[v, u])
    p = P[v, u]
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.abs(np.einsum("ij,ij->i", n, p)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(p, axis=1))
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def fuse_voxels(points: list[np.ndarray], colours: list[np.ndarray], voxel_m: float, min_views: int) -> Cloud:
    """Merge per-pair clouds on a voxel grid (mean position and colour, >= min_views pairs)."""
    if not points or sum(len(p) for p in points) == 0:
        raise EstimationError("fusion: no stereo pair produced any point")
    P = np.concatenate(points)
    C = np.concatenate(colours).astype(float)
    src = np.concatenate([np.full(len(p), i) for i, p in enumerate(points)])
    ijk = np.floor(P / voxel_m).astype(np.int64)
    ijk -= ijk.min(0)
    span = ijk.max(0) + 1
    # One integer per voxel: a 1-D unique is ~10x faster than np.unique(axis=0).
    key = (ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    nv = len(counts)
    mean_p = np.zeros((nv, 3))
    mean_c = np.zeros((nv, 3))
    for d in range(3):
        mean_p[:, d] = np.bincount(inv, P[:, d], nv) / counts
        mean_c[:, d] = np.bincount(inv, C[:, d], nv) / counts
    # Distinct pairs per voxel.
    pair_key = np.unique(inv * (len(points) + 1) + src)
    views = np.bincount(pair_key // (len(points) + 1), minlength=nv)
    keep = views >= min_views
    return Cloud(mean_p[keep], np.clip(np.round(mean_c[keep]), 0, 255).astype(np.uint8))


def reconstruct(capture: Capture, settings: ReconstructionSettings = ReconstructionSettings(),
                progress: bool = False) -> Reconstruction:
    """Images + step counts + calibration -> fused metric cloud in the rail frame."""
    from tqdm import tqdm

    sec = {}
    t0 = time.perf_counter()
    nominal = capture.nominal_positions_m
    poses = None
    if settings.refine_poses:
        poses = refine_positions(capture.images, capture.camera, capture.rail_dir_cam, nominal,
                                 names=[str(capture.directory / n) for n in capture.names])
        positions = poses.positions_m
    else:
        positions = nominal
    sec["poses_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    n = len(positions)
    k = settings.pair_step
    pairs = [(i, i + k) for i in range(n - k)]
    if not pairs:
        raise EstimationError(f"{capture.directory}: {n} images cannot form pairs {k} apart")
    pts, cols, counts = [], [], []
    for i, j in tqdm(pairs, desc="stereo", disable=not progress):
        pr = rectify_pair(capture.camera, pose_of(positions[i], capture.rail_dir_cam),
                          capture.camera, pose_of(positions[j], capture.rail_dir_cam))
        res = match_pair(pr, capture.images[i], capture.images[j], depth_min_m=settings.depth_min_m,
                         depth_max_m=settings.depth_max_m, params=settings.sgbm,
                         min_texture=settings.min_texture_dn)
        keep = ~(incidence_deg(pr, res, settings.normal_step_px) > settings.max_incidence_deg)
        pts.append(res.p_world_m[keep])
        cols.append(res.colour[keep])
        counts.append(int(keep.sum()))
    sec["stereo_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cloud = fuse_voxels(pts, cols, settings.voxel_m, settings.min_views)
    sec["fusion_s"] = time.perf_counter() - t0
    return Reconstruction(cloud, positions, poses, counts, sec)
