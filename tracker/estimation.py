"""Per-stereo-frame estimation: triangulated markers, the boom configuration, the regions of
interest predicted for the next detection, and image-space helpers of the control.

Pure computation on the tracker's data (no threads, no I/O); :func:`tracker.measure.measure_pair`
calls these with the detections of a frame pair and the camera poses interpolated from the
encoders. The board and its pose fit: :mod:`tracker.board`.

Frames: ``world`` (calibration cross), ``cam*`` (OpenCV), ``crane`` (z = slewing axis, x = the
boom at slew 0). Units: m, rad, px.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from hardware.rig import CraneArm
from vision.camera import CameraModel
from vision.transforms import apply_T, invert_T


# ---------------------------------------------------------------------------- markers
@dataclass(frozen=True)
class MarkerTriangulation:
    """Markers seen by both cameras, triangulated corner by corner.

    Attributes
    ----------
    ids : (M,) marker ids, ascending.
    corners_world_m : (M, 4, 3) corner positions in the world frame [m], OpenCV corner order.
    ray_gap_m : (M, 4) per corner: the sum of the distances of the point from the two
        back-projected rays [m] (for the midpoint method exactly the length of the common
        perpendicular of the rays, seed 002 eq. 5).
    reproj_err_px : (M, 4) per corner: the larger reprojection error of the two views [px].
    """

    ids: np.ndarray
    corners_world_m: np.ndarray
    ray_gap_m: np.ndarray
    reproj_err_px: np.ndarray

    @classmethod
    def empty(cls) -> MarkerTriangulation:
        return cls(np.zeros(0, np.int64), np.zeros((0, 4, 3)), np.zeros((0, 4)), np.zeros((0, 4)))

    def __len__(self) -> int:
        return len(self.ids)


def common_markers(
    ids_a: np.ndarray, corners_a_px: np.ndarray, ids_b: np.ndarray, corners_b_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Markers detected in both views: (ids (M,), corners_a (M, 4, 2), corners_b (M, 4, 2)).

    A marker id detected twice in one view (a mis-decoding) is ambiguous and is left out.
    """
    ids_a = np.asarray(ids_a, dtype=np.int64).ravel()
    ids_b = np.asarray(ids_b, dtype=np.int64).ravel()
    ca_px = np.asarray(corners_a_px, dtype=float).reshape(-1, 4, 2)
    cb_px = np.asarray(corners_b_px, dtype=float).reshape(-1, 4, 2)
    # a handful of markers per frame: plain Python beats numpy's set routines (sorts, many calls)
    la, lb = ids_a.tolist(), ids_b.tolist()
    first_a, first_b = {}, {}
    dup: set[int] = set()
    for first, lst in ((first_a, la), (first_b, lb)):
        for k, i in enumerate(lst):
            if i in first:
                dup.add(i)
            else:
                first[i] = k
    ids = sorted(i for i in first_a if i in first_b and i not in dup)
    if not ids:
        return np.zeros(0, np.int64), np.zeros((0, 4, 2)), np.zeros((0, 4, 2))
    ia = [first_a[i] for i in ids]
    ib = [first_b[i] for i in ids]
    return np.asarray(ids, dtype=np.int64), ca_px[ia], cb_px[ib]


_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-15)


def fast_undistort_normalized(camera: CameraModel, uv_px: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> undistorted normalised coordinates (N, 2), as
    :meth:`CameraModel.undistort_normalized` but ~10x cheaper on the hot path.

    OpenCV's fixed-point iteration run to convergence (eps 1e-15) matches the Gauss-Newton
    polished result to ~1e-12 px for usual lenses; one forward distortion checks every point,
    and any whose round trip misses by more than 1e-10 (a strongly distorted image corner) is
    redone with the exact method.
    """
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    if len(uv) == 0:
        return uv.copy()
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), camera.K, camera.dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    # the round trip in pixels (one OpenCV call), the miss in normalised units as before
    xy1 = np.empty((len(xy), 3))
    xy1[:, :2], xy1[:, 2] = xy, 1.0
    with np.errstate(invalid="ignore"):
        miss = np.abs(camera.project_opencv(xy1) - uv) / (camera.K[0, 0], camera.K[1, 1])
        bad = ~(miss.max(axis=1) <= 1e-10)
    if bad.any():
        xy[bad] = camera.undistort_normalized(uv[bad])
    return xy


def _ray_distance_m(camera: CameraModel, T_world_cam: np.ndarray, uv_px: np.ndarray, p_world_m: np.ndarray) -> np.ndarray:
    """Distance (N,) of points (N, 3) from the back-projected rays of pixels (N, 2) [m]."""
    d = camera.unproject(uv_px) @ T_world_cam[:3, :3].T
    r = p_world_m - T_world_cam[:3, 3]
    return np.linalg.norm(np.cross(r, d), axis=-1)


def _midpoint(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`vision.triangulation.triangulate_midpoint` for centres (3,) and rays (N, 3), with
    dot products instead of cross products (|d1 x d2|^2 = |d1|^2 |d2|^2 - (d1.d2)^2): the same
    points and gaps to rounding, a third of the numpy calls."""
    from vision.triangulation import PARALLEL_SIN

    w = c1 - c2
    a = (d1 * d1).sum(1)
    b = (d1 * d2).sum(1)
    c = (d2 * d2).sum(1)
    d = d1 @ w
    e = d2 @ w
    den = a * c - b * b
    parallel = ~(den > PARALLEL_SIN**2 * a * c)  # also catches NaN input
    den = np.where(parallel, 1.0, den)
    g1 = (b * e - c * d) / den
    g2 = (a * e - b * d) / den
    p1 = c1 + g1[:, None] * d1
    p2 = c2 + g2[:, None] * d2
    p = 0.5 * (p1 + p2)
    gap = np.sqrt(((p1 - p2) ** 2).sum(1))
    p[parallel] = np.nan
    gap[parallel] = np.inf
    return p, gap


@dataclass(frozen=True)
class StereoCorners:
    """The corners of the markers both views see, and their undistorted normalised coordinates:
    pose-independent, so computed once per pair although the angle refinement triangulates the
    same pixels again at its refined poses (:func:`tracker.angle_refine.remeasure`).

    ids : (M,) ; uv_px : per view (4 M, 2) ; xy : per view (4 M, 2) normalised, undistorted."""

    ids: np.ndarray
    uv_px: tuple[np.ndarray, np.ndarray]
    xy: tuple[np.ndarray, np.ndarray]


def stereo_corners(cameras: list[CameraModel], detections: list[tuple[np.ndarray, np.ndarray]]) -> StereoCorners:
    """:class:`StereoCorners` of two views' detections (:func:`common_markers`,
    :func:`fast_undistort_normalized`)."""
    if len(cameras) != 2 or len(detections) != 2:
        raise ValueError("stereo_corners works on exactly two views")
    ids, ca, cb = common_markers(*detections[0], *detections[1])
    uv = (ca.reshape(-1, 2), cb.reshape(-1, 2))
    if not len(ids):
        return StereoCorners(ids, uv, uv)
    return StereoCorners(ids, uv, (fast_undistort_normalized(cameras[0], uv[0]), fast_undistort_normalized(cameras[1], uv[1])))


def triangulate_markers(
    cameras: list[CameraModel],
    T_world_cams: list[np.ndarray],
    detections: list[tuple[np.ndarray, np.ndarray]],
    method: str = "midpoint",
    *,
    corners: StereoCorners | None = None,
) -> MarkerTriangulation:
    """Triangulate every corner of every marker seen in both views.

    Parameters
    ----------
    cameras : the two camera models.
    T_world_cams : their (4, 4) poses at the frames' exposure times.
    detections : per view (ids (K,), corners_px (K, 4, 2)) in full-image OpenCV pixels.
    method : "midpoint" (seed 002 eq. 5-6) or "optimal" (Lindstrom), or any method of
        :func:`vision.triangulation.triangulate_pixels`.
    corners : :func:`stereo_corners` of these detections, when already computed (the
        midpoint method then does not undistort again).
    """
    from vision.triangulation import triangulate_pixels

    if len(cameras) != 2 or len(T_world_cams) != 2 or len(detections) != 2:
        raise ValueError("triangulate_markers works on exactly two views")
    if method == "midpoint" and corners is None:
        corners = stereo_corners(cameras, detections)
    if corners is not None:
        ids, (uv_a, uv_b) = corners.ids, corners.uv_px
    else:
        ids, ca, cb = common_markers(*detections[0], *detections[1])
        uv_a, uv_b = ca.reshape(-1, 2), cb.reshape(-1, 2)
    if not len(ids):
        return MarkerTriangulation.empty()
    M = len(ids)
    if method == "midpoint":
        # the hot path of the loop: the same closed form as triangulate_pixels (seed eq. 5-6),
        # without its general V-view bookkeeping
        Ts = [np.asarray(T, dtype=float) for T in T_world_cams]
        dirs = [xy @ T[:3, :2].T + T[:3, 2] for xy, T in zip(corners.xy, Ts, strict=True)]  # R @ (x, y, 1)
        p, gap = _midpoint(Ts[0][:3, 3], dirs[0], Ts[1][:3, 3], dirs[1])
        err = np.full(len(p), -np.inf)
        with np.errstate(invalid="ignore"):
            for cam, T, uv in ((cameras[0], Ts[0], uv_a), (cameras[1], Ts[1], uv_b)):
                p_cam = (p - T[:3, 3]) @ T[:3, :3]
                e = np.sqrt(((cam.project_opencv(p_cam) - uv) ** 2).sum(-1))
                # behind a camera (or no projection): inf
                np.maximum(err, np.where((p_cam[:, 2] > 0) & np.isfinite(e), e, np.inf), out=err)
        err[~np.isfinite(p).all(1)] = np.nan
    else:
        tri = triangulate_pixels(list(cameras), list(T_world_cams), [uv_a, uv_b], method=method)
        p = tri.p_world_m
        err = tri.reproj_err_px
        if tri.residual_kind == "ray_gap_m":
            gap = tri.residual
        else:
            with np.errstate(invalid="ignore"):
                gap = _ray_distance_m(cameras[0], T_world_cams[0], uv_a, p) + _ray_distance_m(
                    cameras[1], T_world_cams[1], uv_b, p
                )
    ok = np.all(np.isfinite(p.reshape(M, 4, 3)), axis=(1, 2))
    return MarkerTriangulation(
        ids=ids[ok],
        corners_world_m=p.reshape(M, 4, 3)[ok],
        ray_gap_m=np.asarray(gap, float).reshape(M, 4)[ok],
        reproj_err_px=np.asarray(err, float).reshape(M, 4)[ok],
    )


# ---------------------------------------------------------------------------- crane
def boom_configuration(
    tip_world_m: np.ndarray, T_world_crane: np.ndarray, arm: CraneArm | None = None
) -> dict[str, float]:
    """Slew and boom angles from the tip position.

    Returns ``{"slew_rad", "boom_rad", "radius_m", "height_m"}``: slew = atan2(y, x) of the tip in
    the crane frame (0 = crane +x), radius = distance from the slewing axis, height = crane z;
    boom = the lift angle of the arm about its pivot (NaN without an arm model).
    """
    p = apply_T(invert_T(np.asarray(T_world_crane, float)), np.asarray(tip_world_m, float).reshape(3))
    radius = float(math.hypot(p[0], p[1]))
    slew = float(math.atan2(p[1], p[0]))
    boom = float("nan")
    if arm is not None:
        boom = float(math.atan2(p[2] - arm.pivot_height_m, radius - arm.pivot_radius_m) + arm.arm_angle_offset_rad)
    return {"slew_rad": slew, "boom_rad": boom, "radius_m": radius, "height_m": float(p[2])}


# ---------------------------------------------------------------------------- regions of interest
def predict_roi(
    camera: CameraModel,
    T_world_cam: np.ndarray,
    points_world_m: np.ndarray,
    *,
    margin_px: float = 40.0,
    sigma_m: float = 0.0,
    min_size_px: int = 64,
) -> tuple[int, int, int, int] | None:
    """Region of interest (x, y, w, h) that contains the projections of ``points_world_m``.

    The box around the projected points grows by ``margin_px`` plus three times ``sigma_m``
    (the predicted position uncertainty) converted to pixels at the points' depth, and is
    clipped to the image. Returns None (search the full frame) when a point is behind the
    camera or the box misses the image, or when the box covers most of the image anyway.
    """
    p = np.asarray(points_world_m, dtype=float).reshape(-1, 3)
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    p_cam = (p - t) @ R  # = R.T (p - t): the points in the camera frame
    if p_cam[:, 2].min() <= 0.05:
        return None
    # per frame on the capture threads under the interpreter lock: the one-call projection
    uv = camera.project_opencv(p_cam)
    if not np.isfinite(uv).all():
        return None
    z = float(p_cam[:, 2].min())
    m = margin_px + 3.0 * sigma_m * max(camera.fx, camera.fy) / z
    w_img, h_img = camera.image_size
    x0, y0 = uv.min(axis=0) - m
    x1, y1 = uv.max(axis=0) + m
    # enforce a minimum size around the centre
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_w = max((x1 - x0) / 2, min_size_px / 2)
    half_h = max((y1 - y0) / 2, min_size_px / 2)
    x0, x1, y0, y1 = cx - half_w, cx + half_w, cy - half_h, cy + half_h
    xi0, yi0 = max(0, int(math.floor(x0))), max(0, int(math.floor(y0)))
    xi1, yi1 = min(w_img, int(math.ceil(x1)) + 1), min(h_img, int(math.ceil(y1)) + 1)
    if xi1 - xi0 < 16 or yi1 - yi0 < 16:
        return None
    if (xi1 - xi0) * (yi1 - yi0) > 0.6 * w_img * h_img:
        return None
    return (xi0, yi0, xi1 - xi0, yi1 - yi0)


def project_point(camera: CameraModel, T_world_cam: np.ndarray, p_world_m: np.ndarray) -> np.ndarray:
    """Pixel (2,) of one world point; NaN if behind the camera."""
    return camera.project_world(invert_T(T_world_cam), np.asarray(p_world_m, float).reshape(1, 3))[0]


def dead_band_error(uv_px: np.ndarray, set_point_px: tuple[float, float], dead_band_px: tuple[float, float]) -> np.ndarray:
    """Image error outside a dead band: the target may sit anywhere within ±dead_band of the
    set point without the gimbal moving (the seed: it need not be centred).

    Continuous: ``sign(e) · max(|e| − band, 0)`` per axis, so leaving the band gives no kick.
    """
    e = np.asarray(uv_px, float).reshape(2) - np.asarray(set_point_px, float)
    band = np.asarray(dead_band_px, float)
    return np.sign(e) * np.maximum(np.abs(e) - band, 0.0)
