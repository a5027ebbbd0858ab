"""The one camera model of every job: pinhole K + OpenCV distortion + image size.

Pixels follow OpenCV: ``uv_px`` = (x right, y down), (0, 0) the centre of the top-left pixel.
The camera frame is OpenCV's (x right, y down, z forward).

Distortion vectors of length 4, 5, 8 or 12 are OpenCV's ``(k1, k2, p1, p2[, k3[, k4, k5, k6[,
s1, s2, s3, s4]]])``; the tilted-sensor model (14 coefficients) is not supported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.errors import InputError

_DIST_LENGTHS = (4, 5, 8, 12)


def _full_dist(dist: np.ndarray) -> np.ndarray:
    d = np.zeros(12)
    d[: len(dist)] = dist
    return d


@dataclass
class CameraModel:
    """Intrinsics of one camera.

    Attributes
    ----------
    K : (3, 3) camera matrix [px].
    dist : (n,) OpenCV distortion coefficients, n in {4, 5, 8, 12}.
    image_size : (width, height) [px].
    """

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    image_size: tuple[int, int] = (1626, 1236)

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=float).reshape(3, 3)
        self.dist = np.asarray(self.dist, dtype=float).ravel()
        if len(self.dist) not in _DIST_LENGTHS:
            raise InputError(f"dist must have 4, 5, 8 or 12 coefficients, got {len(self.dist)}")
        if not (self.K[0, 0] > 0 and self.K[1, 1] > 0):
            raise InputError(f"K must have positive focal lengths, got fx={self.K[0, 0]}, fy={self.K[1, 1]}")
        if abs(self.K[0, 1]) > 1e-12 or np.any(self.K[2] != [0, 0, 1]) or self.K[1, 0] != 0:
            # OpenCV's projection ignores skew; accepting it would make the two disagree.
            raise InputError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {self.K.tolist()}")
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise InputError(f"image_size must be positive (width, height), got {self.image_size}")
        self.image_size = (w, h)

    # ------------------------------------------------------------------ projection
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply the distortion to normalised image coordinates (N, 2) -> (N, 2)."""
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = _full_dist(self.dist)
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        return np.stack([xd, yd], -1)

    def normalized_to_pixels(self, xyd: np.ndarray) -> np.ndarray:
        K = self.K
        u = K[0, 0] * xyd[..., 0] + K[0, 2]
        v = K[1, 1] * xyd[..., 1] + K[1, 2]
        return np.stack([u, v], -1)

    def project(self, p_cam_m: np.ndarray) -> np.ndarray:
        """Project points in the camera frame (N, 3) [m] to pixels (N, 2) with distortion.

        Points at or behind the camera (z <= 0) give NaN.
        """
        p = np.asarray(p_cam_m, dtype=float)
        z = p[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[..., :2] / z[..., None]
        xy = np.where((z > 0)[..., None], xy, np.nan)
        return self.normalized_to_pixels(self.distort_normalized(xy))

    def project_opencv(self, p_cam_m: np.ndarray) -> np.ndarray:
        """:meth:`project` in one ``cv2.projectPoints`` call (~35 instead of ~230 us for a few
        points, for per-frame use), without its NaN for points behind the camera: callers check
        the depth themselves."""
        p = np.ascontiguousarray(p_cam_m, dtype=float).reshape(-1, 3)
        return cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, self.dist)[0].reshape(-1, 2)

    def project_world(self, T_cam_world: np.ndarray, p_world_m: np.ndarray) -> np.ndarray:
        """Project world points (N, 3) seen by a camera at ``T_cam_world`` to pixels (N, 2)."""
        p = np.asarray(p_world_m, dtype=float)
        return self.project(p @ T_cam_world[:3, :3].T + T_cam_world[:3, 3])

    def undistort_normalized(self, uv_px: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Pixels (N, 2) -> undistorted normalised coordinates (N, 2).

        OpenCV's fixed-point ``undistortPoints`` gives the start; Gauss-Newton steps on the
        forward model then make the round trip exact to ~1e-12 even in the corners, where the
        fixed-point iteration alone stops early.
        """
        uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
        if len(uv) == 0:
            return uv.copy()
        xy = cv2.undistortPoints(
            uv.reshape(-1, 1, 2), self.K, self.dist,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10),
        ).reshape(-1, 2)
        Kinv = np.linalg.inv(self.K)
        target = uv @ Kinv[:2, :2].T + Kinv[:2, 2]  # distorted normalised coords
        h = 1e-7
        for _ in range(iterations):
            f = self.distort_normalized(xy)
            r = f - target
            if np.nanmax(np.abs(r), initial=0.0) < 1e-14:
                break
            fx = (self.distort_normalized(xy + [h, 0.0]) - f) / h
            fy = (self.distort_normalized(xy + [0.0, h]) - f) / h
            a, c = fx[:, 0], fx[:, 1]
            b, d = fy[:, 0], fy[:, 1]
            det = a * d - b * c
            dx = (d * r[:, 0] - b * r[:, 1]) / det
            dy = (-c * r[:, 0] + a * r[:, 1]) / det
            xy = xy - np.stack([dx, dy], -1)
        return xy.reshape(np.shape(uv_px))

    def unproject(self, uv_px: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) -> unit rays (N, 3) in the camera frame."""
        xy = self.undistort_normalized(uv_px)
        rays = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)

    def pixel_rays(self) -> np.ndarray:
        """Unit ray of every pixel centre, (height, width, 3) in the camera frame (row, col)."""
        w, h = self.image_size
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        return self.unproject(np.stack([u, v], -1).reshape(-1, 2)).reshape(h, w, 3)

    def five_coefficient_equivalent(self, grid: tuple[int, int] = (41, 31)) -> CameraModel:
        """The same camera with OpenCV's plain ``(k1, k2, p1, p2, k3)`` fitted to this model's
        distortion over the image (the ablation of a richer lens model).

        Cutting a rational model to its first five terms is not a lens: its k1-k3 are balanced
        by the denominator's k4-k6 and alone can move the edge by metres. The plain model is
        linear in its coefficients given the undistorted coordinates, so one least-squares solve
        over a pixel grid gives the best plain model of the same lens.
        """
        if len(self.dist) <= 5:
            return CameraModel(self.K.copy(), _full_dist(self.dist)[:5], self.image_size)
        w, h = self.image_size
        u, v = np.meshgrid(np.linspace(0, w - 1, grid[0]), np.linspace(0, h - 1, grid[1]))
        uv = np.stack([u.ravel(), v.ravel()], -1)
        x, y = self.undistort_normalized(uv).T
        Kinv = np.linalg.inv(self.K)
        xd, yd = (uv @ Kinv[:2, :2].T + Kinv[:2, 2]).T
        r2 = x * x + y * y
        # rows: x_d - x and y_d - y as linear in (k1, k2, p1, p2, k3)
        ax = np.stack([x * r2, x * r2**2, 2 * x * y, r2 + 2 * x * x, x * r2**3], -1)
        ay = np.stack([y * r2, y * r2**2, r2 + 2 * y * y, 2 * x * y, y * r2**3], -1)
        A = np.concatenate([ax, ay])
        b = np.concatenate([xd - x, yd - y])
        d5 = np.linalg.lstsq(A, b, rcond=None)[0]
        return CameraModel(self.K.copy(), d5, self.image_size)

    def undistort_maps(self, new_K: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``cv2.remap`` maps that produce the undistorted image with camera matrix ``new_K``."""
        return cv2.initUndistortRectifyMap(
            self.K, self.dist, None, self.K if new_K is None else new_K, self.image_size, cv2.CV_32FC1
        )

    def in_image(self, uv_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Boolean mask (N,) of pixels inside the image with a margin."""
        w, h = self.image_size
        uv = np.asarray(uv_px, dtype=float)
        with np.errstate(invalid="ignore"):
            return (
                (uv[..., 0] >= -0.5 + margin_px)
                & (uv[..., 0] <= w - 0.5 - margin_px)
                & (uv[..., 1] >= -0.5 + margin_px)
                & (uv[..., 1] <= h - 0.5 - margin_px)
            )

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        return {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "image_size": list(self.image_size),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> CameraModel:
        if not isinstance(d, dict):
            raise InputError(f"{where}: expected a mapping with K, dist, image_size, got {type(d).__name__}")
        for key in ("K", "dist", "image_size"):
            if key not in d:
                raise InputError(f"{where}: missing field '{key}'")
        try:
            K = np.asarray(d["K"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}.K: not a 3x3 matrix of numbers ({exc})") from None
        if K.shape != (3, 3):
            raise InputError(f"{where}.K: expected a 3x3 matrix, got shape {K.shape}")
        try:
            return cls(K=K, dist=np.asarray(d["dist"], dtype=float), image_size=tuple(d["image_size"]))
        except InputError as exc:
            raise InputError(f"{where}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise InputError(f"{where}: {exc}") from None

    def to_yaml(self) -> str:
        import yaml

        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    @classmethod
    def from_yaml(cls, text: str, where: str = "camera") -> CameraModel:
        import yaml

        return cls.from_dict(yaml.safe_load(text), where)

    @classmethod
    def from_fov(cls, width: int, height: int, f_px: float, dist=None) -> CameraModel:
        """A centred camera with square pixels and focal length ``f_px``."""
        K = np.array([[f_px, 0, (width - 1) / 2], [0, f_px, (height - 1) / 2], [0, 0, 1.0]])
        return cls(K=K, dist=np.zeros(5) if dist is None else dist, image_size=(width, height))
