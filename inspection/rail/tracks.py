"""Feature tracks over the arch's views for the pose bundle adjustment (``inspection.rail.bundle``).

SIFT (OpenCV) on every view, reduced ``downscale`` times (the rendered rail texture gives
~1500 stable features per reduced view in ~0.1 s); matched between

* the same camera at stations ``k`` apart, for every ``k`` whose baseline is at most
  ``max_baseline_m`` (1-2 cm on a 1 cm grid: the parallax that fixes the station positions);
* neighbouring cameras at one station whose arch angles differ by at most ``max_angle_deg``
  (30 deg on the seed's arch: what ties the cameras' mountings to each other);

with Lowe's ratio test and a RANSAC fundamental matrix on undistorted pixels (model-free: the
nominal poses may be off by the error the adjustment is there to find). The matches are joined
into tracks (connected components of the match graph); a track that meets one view twice is
dropped, and at most ``max_tracks`` of the longest are kept (the adjustment's cost grows with
the observations; 6000 tracks of group 10 leave ~700 observations per station). Every track is triangulated with the nominal poses (least-squares ray intersection),
and observations beyond ``max_reprojection_px`` of it are dropped.

Units: m; observations are undistorted normalised image coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.rail_arch import ArchConfig


@dataclass(frozen=True, eq=False)
class Tracks:
    """Observations of triangulated feature tracks."""

    view: np.ndarray  # (n_obs, 2) int: (station, camera) of each observation
    point: np.ndarray  # (n_obs,) int: track index of each observation
    xy_n: np.ndarray  # (n_obs, 2) undistorted normalised coordinates
    p_world_m: np.ndarray  # (n_tracks, 3) triangulated with the nominal poses
    pairs: int  # view pairs that gave matches

    @property
    def n_tracks(self) -> int:
        return len(self.p_world_m)


def _features(task):
    """(image, n_features, downscale) -> (pixels (N, 2) at full resolution, descriptors)."""
    import cv2

    img, n, f = task
    small = cv2.resize(img, (img.shape[1] // f, img.shape[0] // f), interpolation=cv2.INTER_AREA) if f > 1 else img
    kp, des = cv2.SIFT_create(nfeatures=n).detectAndCompute(small, None)
    # Pixel centres of the reduced image back to full resolution: u = f u_small + (f - 1) / 2.
    uv = np.array([k.pt for k in kp], float).reshape(-1, 2) * f + (f - 1) / 2
    return uv, (des if des is not None else np.zeros((0, 128), np.float32))


def view_pairs(config: ArchConfig, n_stations: int, max_baseline_m: float = 0.02,
               max_angle_deg: float = 45.0) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """((station, camera), (station, camera)) pairs to match (see the module docstring)."""
    ks = [k for k in range(1, n_stations) if k * config.step_m <= max_baseline_m + 1e-9] or [1]
    out = []
    for j in range(config.n_cameras):
        out += [((s, j), (s + k, j)) for k in ks for s in range(n_stations - k)]
    for j in range(config.n_cameras - 1):
        if config.angles_deg[j + 1] - config.angles_deg[j] <= max_angle_deg:
            out += [((s, j), (s, j + 1)) for s in range(n_stations)]
    return out


def _match(da, db, ua, ub, ratio: float, ransac_px: float, min_matches: int):
    import cv2

    if len(da) < min_matches or len(db) < min_matches:
        return np.zeros((0, 2), int)
    m = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = np.array([(p[0].queryIdx, p[0].trainIdx) for p in m if len(p) == 2 and p[0].distance < ratio * p[1].distance],
                    int).reshape(-1, 2)
    if len(good) < min_matches:
        return np.zeros((0, 2), int)
    _, inl = cv2.findFundamentalMat(ua[good[:, 0]], ub[good[:, 1]], cv2.FM_RANSAC, ransac_px, 0.999)
    if inl is None:
        return np.zeros((0, 2), int)
    good = good[inl.ravel() > 0]
    return good if len(good) >= min_matches else np.zeros((0, 2), int)


def triangulate(rays_world: np.ndarray, centres_m: np.ndarray, point: np.ndarray, n_points: int) -> np.ndarray:
    """Least-squares intersection of rays (unit directions, centres) grouped by ``point``."""
    P = np.eye(3)[None] - rays_world[:, :, None] * rays_world[:, None, :]
    A = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(A, point, P)
    np.add.at(b, point, np.einsum("nij,nj->ni", P, centres_m))
    A += 1e-12 * np.eye(3)
    return np.linalg.solve(A, b[..., None])[..., 0]


def feature_tracks(images: np.ndarray, T_world_cam: np.ndarray, config: ArchConfig, camera, *,
                   n_features: int = 1500, downscale: int = 2, ratio: float = 0.8, ransac_px: float = 1.5,
                   min_matches: int = 30, max_reprojection_px: float = 8.0, max_tracks: int = 6000,
                   seed: int = 0, mapper=None) -> Tracks:
    """Tracks over all views of one configuration; ``images`` (n_stations, n_cameras, H, W).

    ``mapper(fn, tasks)`` runs the feature extraction (default: in order in this process)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_st, n_cam = images.shape[:2]
    tasks = [(images[s, j], n_features, downscale) for s in range(n_st) for j in range(n_cam)]
    feats = mapper(_features, tasks) if mapper is not None else [_features(t) for t in tasks]
    xy = [camera.undistort_normalized(uv) if len(uv) else np.zeros((0, 2)) for uv, _ in feats]
    und = [x @ camera.K[:2, :2].T + camera.K[:2, 2] for x in xy]  # undistorted pixels, for RANSAC
    offs = np.cumsum([0] + [len(x) for x in xy])
    rows, cols, n_pairs = [], [], 0
    for (sa, ja), (sb, jb) in view_pairs(config, n_st):
        a, b = sa * n_cam + ja, sb * n_cam + jb
        m = _match(feats[a][1], feats[b][1], und[a], und[b], ratio, ransac_px, min_matches)
        if len(m):
            n_pairs += 1
            rows.append(offs[a] + m[:, 0])
            cols.append(offs[b] + m[:, 1])
    n_nodes = int(offs[-1])
    empty = Tracks(np.zeros((0, 2), int), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), n_pairs)
    if not rows:
        return empty
    r, c = np.concatenate(rows), np.concatenate(cols)
    _, label = connected_components(coo_matrix((np.ones(len(r)), (r, c)), shape=(n_nodes, n_nodes)), directed=False)
    img_of = np.repeat(np.arange(len(xy)), np.diff(offs))
    size = np.bincount(label)
    # A track that meets one view twice is an ambiguous match chain.
    dup = np.unique(label * len(xy) + img_of, return_counts=True)
    bad = np.zeros(len(size), bool)
    bad[dup[0][dup[1] > 1] // len(xy)] = True
    good = np.flatnonzero((size >= 2) & ~bad)
    rng = np.random.default_rng(seed)
    if len(good) > max_tracks:  # the longest tracks (most constraints per unknown point), ties at random
        good = np.sort(good[np.argsort(-(size[good] + rng.random(len(good))))[:max_tracks]])
    remap = np.full(len(size), -1)
    remap[good] = np.arange(len(good))
    nodes = np.flatnonzero(remap[label] >= 0)
    point = remap[label[nodes]]
    view = np.stack([img_of[nodes] // n_cam, img_of[nodes] % n_cam], 1)
    xyn = np.concatenate(xy)[nodes]
    return _triangulated(view, point, xyn, T_world_cam, camera.fx, max_reprojection_px, n_pairs)


def _triangulated(view, point, xyn, T_world_cam, f_px: float, max_px: float, n_pairs: int) -> Tracks:
    """Triangulate, drop observations beyond ``max_px`` and tracks left with < 2 views (twice)."""
    for _ in range(2):
        T = T_world_cam[view[:, 0], view[:, 1]]
        d = np.einsum("nij,nj->ni", T[:, :3, :3], np.c_[xyn, np.ones(len(xyn))])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        n_p = int(point.max()) + 1 if len(point) else 0
        X = triangulate(d, T[:, :3, 3], point, n_p)
        pc = np.einsum("nji,nj->ni", T[:, :3, :3], X[point] - T[:, :3, 3])  # R^T (X - C)
        with np.errstate(divide="ignore", invalid="ignore"):
            err = f_px * np.linalg.norm(pc[:, :2] / pc[:, 2:3] - xyn, axis=1)
        ok = (pc[:, 2] > 0) & (err < max_px)
        cnt = np.bincount(point[ok], minlength=n_p)
        ok &= cnt[point] >= 2
        keep_pts = np.flatnonzero(np.bincount(point[ok], minlength=n_p) >= 2)
        remap = np.full(n_p, -1)
        remap[keep_pts] = np.arange(len(keep_pts))
        view, point, xyn = view[ok], remap[point[ok]], xyn[ok]
        if not len(point):
            break
    T = T_world_cam[view[:, 0], view[:, 1]]
    d = np.einsum("nij,nj->ni", T[:, :3, :3], np.c_[xyn, np.ones(len(xyn))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n_p = int(point.max()) + 1 if len(point) else 0
    return Tracks(view, point, xyn, triangulate(d, T[:, :3, 3], point, n_p), n_pairs)
