"""Synthetic camera images of planar textured targets, by inverse mapping.

Every image pixel centre is traced back through the full distortion model (the undistorted
normalised coordinates of all pixels are computed once per camera model and cached), then through
the plane of each target to its texture, which ``cv2.remap`` samples. The geometry is therefore
exact to float32 precision: a texture feature appears where ``CameraModel.project`` puts the
corresponding board point.

Conventions
-----------
* A :class:`PlanarTarget` texture covers ``x in [0, width_m]``, ``y in [0, height_m]`` of the plane
  ``z = 0`` of its own frame; texture columns run along +x, rows along +y, and z = x cross y points
  INTO the board (a viewer facing the board looks along +z). Texel ``(c, r)`` covers
  ``[c, c + 1] * texel_m`` in x, so its centre is at ``(c + 0.5) * texel_m`` - the same
  "integer = pixel centre" convention as OpenCV image pixels.
* Texture values are 0 (black ink) .. 255 (white paper). The renderer maps them linearly onto
  ``black_dn .. white_dn`` of the camera (defaults 20 and 230 DN), so sensor noise is not clipped.
* Only the front face is drawn: a target seen from behind (camera on its +z side) is skipped.
  Overlapping targets are resolved per pixel with an inverse-depth buffer, so a 3D cross made of
  several patches occludes itself correctly, and a label 0.5 mm in front of a face wins.

Anti-aliasing: each target keeps a cached ``cv2.pyrDown`` chain of its texture; the level used is
the finest one with at most :data:`MAX_TEXELS_PER_PIXEL` texels per image pixel, sampled with
bicubic interpolation (linear interpolation of a pyrDown level moves a step edge by up to 0.05
texel; bicubic keeps it under 0.01 texel, measured in tests/vision/test_render.py).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from vision.camera import CameraModel
from vision.errors import InputError

#: Coarsest sampling accepted before switching to the next mip level [texture px / image px].
MAX_TEXELS_PER_PIXEL = 1.5
#: Labels and decals are placed this far in front of the surface they are stuck on [m].
DECAL_OFFSET_M = 5e-4
_Z_NEAR_M = 1e-3
_ROI_MARGIN_PX = 3
_EDGE_SAMPLES = 16


@dataclass(frozen=True, eq=False)
class PlanarTarget:
    """A textured rectangle: what one printed sheet or painted face looks like.

    Attributes
    ----------
    texture : (rows, cols) uint8, 255 = white paper, 0 = black ink. Row 0 is at y = 0.
    size_m : (width_m, height_m) of the plane region the texture covers [m].
    T_board_target : (4, 4) pose of this patch in its board frame (a 3D cross has several patches).
    """

    texture: np.ndarray
    size_m: tuple[float, float]
    T_board_target: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        tex = np.asarray(self.texture)
        if tex.ndim != 2 or tex.dtype != np.uint8 or min(tex.shape) < 1:
            raise InputError(f"PlanarTarget.texture must be a non-empty 2D uint8 array, got {tex.dtype} {tex.shape}")
        w, h = (float(v) for v in self.size_m)
        if not (w > 0 and h > 0 and np.isfinite(w) and np.isfinite(h)):
            raise InputError(f"PlanarTarget.size_m must be two positive lengths [m], got {self.size_m}")
        T = np.asarray(self.T_board_target, dtype=float)
        if T.shape != (4, 4):
            raise InputError(f"PlanarTarget.T_board_target must be 4x4, got shape {T.shape}")
        object.__setattr__(self, "texture", np.ascontiguousarray(tex))
        object.__setattr__(self, "size_m", (w, h))
        object.__setattr__(self, "T_board_target", T)

    @property
    def texel_m(self) -> tuple[float, float]:
        """Size of one texel along x and y [m]."""
        rows, cols = self.texture.shape
        return self.size_m[0] / cols, self.size_m[1] / rows

    def texture_uv(self, p_target_m: np.ndarray) -> np.ndarray:
        """Points (N, 2|3) in the target frame [m] -> texture coordinates (N, 2) (col, row; centre convention)."""
        p = np.asarray(p_target_m, dtype=float)
        sx, sy = self.texel_m
        return np.stack([p[..., 0] / sx - 0.5, p[..., 1] / sy - 0.5], -1)


def board_items(board, T_cam_board: np.ndarray, px_per_m: float = 4000.0) -> list[tuple[PlanarTarget, np.ndarray]]:
    """``[(target, T_cam_target)]`` of every patch of ``board`` seen from a camera at ``T_cam_board``."""
    T = np.asarray(T_cam_board, dtype=float)
    return [(t, T @ t.T_board_target) for t in board.targets(px_per_m)]


# ---------------------------------------------------------------------------- caches
_LOCK = threading.Lock()
_GRID_CACHE: OrderedDict[tuple, tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]] = OrderedDict()
_MIP_CACHE: OrderedDict[int, tuple[np.ndarray, list[np.ndarray]]] = OrderedDict()
_NOISE_CACHE: dict[int, np.ndarray] = {}
_MAX_GRIDS = 8
_MAX_MIPS = 256


def _camera_key(camera: CameraModel) -> tuple:
    return (camera.K.tobytes(), camera.dist.tobytes(), tuple(camera.image_size))


def undistorted_grid(camera: CameraModel) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]:
    """Undistorted normalised coordinates of every pixel centre, cached per camera model.

    Returns
    -------
    a, b : (height, width) float32, ``x/z`` and ``y/z`` of the ray through each pixel centre.
    box : (a_min, a_max, b_min, b_max), the normalised-coordinate box containing all of them.
    """
    key = _camera_key(camera)
    with _LOCK:
        hit = _GRID_CACHE.get(key)
        if hit is not None:
            _GRID_CACHE.move_to_end(key)
            return hit
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    xy = camera.undistort_normalized(np.stack([u.ravel(), v.ravel()], -1))
    a = np.ascontiguousarray(xy[:, 0].reshape(h, w), dtype=np.float32)
    b = np.ascontiguousarray(xy[:, 1].reshape(h, w), dtype=np.float32)
    box = (float(a.min()), float(a.max()), float(b.min()), float(b.max()))
    entry = (a, b, box)
    with _LOCK:
        _GRID_CACHE[key] = entry
        while len(_GRID_CACHE) > _MAX_GRIDS:
            _GRID_CACHE.popitem(last=False)
    return entry


def _mip_levels(texture: np.ndarray, level: int) -> list[np.ndarray]:
    """The pyrDown chain of ``texture`` down to at least ``level`` (or to 1 px), cached by identity."""
    key = id(texture)
    with _LOCK:
        hit = _MIP_CACHE.get(key)
        if hit is not None and hit[0] is texture:
            _MIP_CACHE.move_to_end(key)
            levels = hit[1]
        else:
            levels = [texture]
    while len(levels) <= level and min(levels[-1].shape) > 1:
        levels = levels + [cv2.pyrDown(levels[-1])]
    with _LOCK:
        # The tuple keeps the texture alive, so its id cannot be reused while cached.
        _MIP_CACHE[key] = (texture, levels)
        _MIP_CACHE.move_to_end(key)
        while len(_MIP_CACHE) > _MAX_MIPS:
            _MIP_CACHE.popitem(last=False)
    return levels


def _noise_bank(n: int) -> np.ndarray:
    """A fixed bank of N(0, 1) float32 samples, longer than one frame.

    Drawing 2 Mpx of Gaussian noise costs 11 ms (cv2.randn) to 37 ms (NumPy) per frame on this
    machine, more than the rest of the render; a frame instead takes a random contiguous window
    of this bank with a random sign. Windows of different frames are shifted copies of one
    pattern, which no detector can exploit; ``exact_noise=True`` draws fresh samples.
    """
    with _LOCK:
        bank = _NOISE_CACHE.get(n)
    if bank is None:
        extra = max(n // 2, 1 << 16)
        bank = np.random.default_rng(0x5EED).standard_normal(n + extra, dtype=np.float32)
        with _LOCK:
            _NOISE_CACHE.clear()  # one image size at a time is the normal case
            _NOISE_CACHE[n] = bank
    return bank


# ---------------------------------------------------------------------------- geometry helpers
def _clip_polygon(poly: np.ndarray, coord: int, limit: float, keep_greater: bool) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (N, D) against ``poly[:, coord] >= limit`` (or <=)."""
    if len(poly) == 0:
        return poly
    s = (poly[:, coord] - limit) if keep_greater else (limit - poly[:, coord])
    out = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        pi, pj, si, sj = poly[i], poly[j], s[i], s[j]
        if si >= 0:
            out.append(pi)
        if (si >= 0) != (sj >= 0):
            out.append(pi + (pj - pi) * (si / (si - sj)))
    return np.array(out) if out else np.zeros((0, poly.shape[1]))


def _merge_boxes(boxes: list[list[int]]) -> list[list[int]]:
    """Merge overlapping [x0, y0, x1, y1) boxes until they are disjoint."""
    boxes = [list(b) for b in boxes]
    merged = True
    while merged:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    boxes[i] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return boxes


class Renderer:
    """Renders what one camera sees of planar targets.

    Parameters
    ----------
    camera : the camera model (intrinsics, distortion, image size).

    Notes
    -----
    Construction computes (or fetches from a module cache shared by all renderers of an identical
    camera model) the undistorted normalised coordinates of every pixel, about 1.6 s for
    1626x1236. A Renderer keeps scratch buffers, so one instance must not render from two
    threads at once; use one per camera thread. Textures' mip chains are cached by identity,
    so pass the same :class:`PlanarTarget` objects frame after frame (boards cache theirs).

    Examples
    --------
    >>> cam = CameraModel.from_fov(640, 480, 800.0)
    >>> img = Renderer(cam).render([])        # doctest: +SKIP
    """

    def __init__(self, camera: CameraModel):
        self.camera = camera
        self._a, self._b, self._box = undistorted_grid(camera)
        w, h = camera.image_size
        self._canvas = np.empty((h, w), np.float32)
        self._wbuf = np.empty((h, w), np.float32)
        #: Per-render statistics of the last call (levels used, ROIs), for benchmarks and tests.
        self.last_info: dict = {}

    # ------------------------------------------------------------------ public
    def render(
        self,
        items: list[tuple[PlanarTarget, np.ndarray]],
        *,
        background_dn: float = 60.0,
        noise_sigma_dn: float = 2.0,
        blur_sigma_px: float = 0.7,
        motion: list[list[np.ndarray] | None] | None = None,
        rng: np.random.Generator | None = None,
        white_dn: float = 230.0,
        black_dn: float = 20.0,
        exact_noise: bool = False,
    ) -> np.ndarray:
        """Render one frame.

        Parameters
        ----------
        items : ``[(target, T_cam_target)]``; ``T_cam_target`` (4, 4) maps target-frame points to
            the camera frame [m].
        background_dn : grey level of everything that is not a target [DN].
        noise_sigma_dn : standard deviation of additive Gaussian sensor noise [DN].
        blur_sigma_px : Gaussian optical blur [px] (0 = none).
        motion : optional, one entry per item: ``None`` (static) or a list of ``T_cam_target``
            poses sampled over the exposure; the frame is the average of the renders at the
            samples (motion blur). Items with fewer samples are resampled by nearest index.
        rng : random generator of the noise (default: a fresh unseeded one).
        white_dn, black_dn : image levels of texture values 255 and 0 [DN].
        exact_noise : draw fresh Gaussian noise for every pixel instead of a window of the
            cached noise bank (slower: +11..37 ms per frame).

        Returns
        -------
        (height, width) uint8 image.
        """
        if white_dn <= black_dn:
            raise InputError(f"white_dn ({white_dn}) must exceed black_dn ({black_dn})")
        if noise_sigma_dn < 0 or blur_sigma_px < 0:
            raise InputError(f"noise_sigma_dn and blur_sigma_px must be >= 0, got {noise_sigma_dn}, {blur_sigma_px}")
        rng = np.random.default_rng() if rng is None else rng
        poses = [np.asarray(T, dtype=float) for _, T in items]
        for i, T in enumerate(poses):
            if T.shape != (4, 4):
                raise InputError(f"items[{i}]: T_cam_target must be 4x4, got shape {T.shape}")
        n_samples = 1
        if motion is not None:
            if len(motion) != len(items):
                raise InputError(f"motion must have one entry per item ({len(items)}), got {len(motion)}")
            n_samples = max([len(m) for m in motion if m] or [1])

        gain = (white_dn - black_dn) / 255.0
        bg_tex = (background_dn - black_dn) / gain
        canvas = self._canvas
        boxes: list[list[int]] = []
        levels_used: list[int] = []
        acc = None
        for s in range(n_samples):
            canvas.fill(bg_tex)
            self._wbuf.fill(0.0)
            for i, (target, _) in enumerate(items):
                T = poses[i]
                if motion is not None and motion[i]:
                    m = motion[i]
                    T = np.asarray(m[min(len(m) - 1, (s * len(m)) // n_samples)], dtype=float)
                info = self._draw(target, T, canvas)
                if info is not None:
                    boxes.append(info[0])
                    levels_used.append(info[1])
            if n_samples > 1:
                if acc is None:
                    acc = canvas.copy()
                else:
                    cv2.add(acc, canvas, dst=acc)
        if acc is not None:
            canvas = acc
            canvas *= np.float32(1.0 / n_samples)

        if blur_sigma_px > 0 and boxes:
            # The background is uniform, so only the neighbourhood of the targets needs blurring.
            r = int(np.ceil(4 * blur_sigma_px)) + 1
            h, w = canvas.shape
            grown = [[max(0, b[0] - r), max(0, b[1] - r), min(w, b[2] + r), min(h, b[3] + r)] for b in boxes]
            for x0, y0, x1, y1 in _merge_boxes(grown):
                canvas[y0:y1, x0:x1] = cv2.GaussianBlur(
                    canvas[y0:y1, x0:x1], (0, 0), blur_sigma_px, borderType=cv2.BORDER_REPLICATE
                )

        h, w = canvas.shape
        if noise_sigma_dn > 0:
            if exact_noise:
                noise = rng.standard_normal((h, w), dtype=np.float32)
                sign = 1.0
            else:
                bank = _noise_bank(h * w)
                off = int(rng.integers(0, len(bank) - h * w + 1))
                noise = bank[off : off + h * w].reshape(h, w)
                sign = 1.0 if rng.random() < 0.5 else -1.0
            out = cv2.addWeighted(canvas, gain, noise, sign * noise_sigma_dn, black_dn, dtype=cv2.CV_8U)
        else:
            out = cv2.addWeighted(canvas, gain, canvas, 0.0, black_dn, dtype=cv2.CV_8U)
        self.last_info = {"boxes": boxes, "levels": levels_used, "samples": n_samples}
        return out

    # ------------------------------------------------------------------ internals
    def _roi(self, corners_cam: np.ndarray) -> list[int] | None:
        """Pixel box [x0, y0, x1, y1) that contains the image of a quad given in the camera frame."""
        poly = _clip_polygon(corners_cam, 2, _Z_NEAR_M, True)
        if len(poly) < 3:
            return None
        ab = poly[:, :2] / poly[:, 2:3]
        a0, a1, b0, b1 = self._box
        da, db = 0.02 * (a1 - a0), 0.02 * (b1 - b0)
        # Clip in the normalised plane to (a little more than) what the sensor sees, so the
        # distortion polynomial is only evaluated where it is monotonic.
        ab = _clip_polygon(ab, 0, a0 - da, True)
        ab = _clip_polygon(ab, 0, a1 + da, False)
        ab = _clip_polygon(ab, 1, b0 - db, True)
        ab = _clip_polygon(ab, 1, b1 + db, False)
        if len(ab) < 3:
            return None
        s = np.linspace(0.0, 1.0, _EDGE_SAMPLES, endpoint=False)[:, None]
        dense = np.concatenate([ab[i] + s * (ab[(i + 1) % len(ab)] - ab[i]) for i in range(len(ab))])
        uv = self.camera.normalized_to_pixels(self.camera.distort_normalized(dense))
        w, h = self.camera.image_size
        x0 = max(0, int(np.floor(uv[:, 0].min())) - _ROI_MARGIN_PX)
        y0 = max(0, int(np.floor(uv[:, 1].min())) - _ROI_MARGIN_PX)
        x1 = min(w, int(np.ceil(uv[:, 0].max())) + _ROI_MARGIN_PX + 1)
        y1 = min(h, int(np.ceil(uv[:, 1].max())) + _ROI_MARGIN_PX + 1)
        if x1 <= x0 or y1 <= y0:
            return None
        return [x0, y0, x1, y1]

    def _draw(self, target: PlanarTarget, T_cam_target: np.ndarray, canvas: np.ndarray):
        R, t = T_cam_target[:3, :3], T_cam_target[:3, 3]
        if float(R[:, 2] @ t) <= 0.0:
            return None  # the camera is on the +z side: it sees the back of the sheet
        wm, hm = target.size_m
        quad = np.array([[0, 0], [wm, 0], [wm, hm], [0, hm]], float)
        corners_cam = quad @ R[:, :2].T + t
        box = self._roi(corners_cam)
        if box is None:
            return None
        x0, y0, x1, y1 = box

        # Homography from undistorted normalised coords to level-0 texture coords.
        M = np.column_stack([R[:, 0], R[:, 1], t])
        try:
            Minv = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            return None  # plane through the camera centre: seen edge-on
        rows, cols = target.texture.shape
        sx, sy = target.texel_m
        S0 = np.array([[1 / sx, 0, -0.5], [0, 1 / sy, -0.5], [0, 0, 1.0]])
        H0 = S0 @ Minv

        # Mip level from the largest texture-px per image-px stretch at the visible outline.
        poly = _clip_polygon(corners_cam, 2, _Z_NEAR_M, True)
        ab = poly[:, :2] / poly[:, 2:3]
        hom = np.column_stack([ab, np.ones(len(ab))]) @ H0.T
        wv = hom[:, 2]
        uvt = hom[:, :2] / wv[:, None]
        ratio = 0.0
        f_px = np.sqrt(self.camera.fx * self.camera.fy)
        for k in range(len(ab)):
            J = (H0[:2, :2] - np.outer(uvt[k], H0[2, :2])) / wv[k]
            ratio = max(ratio, float(np.linalg.svd(J, compute_uv=False)[0]) / f_px)
        level = max(0, int(np.ceil(np.log2(max(ratio, 1e-12) / MAX_TEXELS_PER_PIXEL))))
        levels = _mip_levels(target.texture, level)
        level = min(level, len(levels) - 1)
        tex = levels[level]
        scale = 1.0 / (1 << level)
        H = np.diag([scale, scale, 1.0]) @ H0
        h = H.astype(np.float32)

        a = self._a[y0:y1, x0:x1]
        b = self._b[y0:y1, x0:x1]
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            w = a * h[2, 0]
            w += b * h[2, 1]
            w += h[2, 2]
            u = a * h[0, 0]
            u += b * h[0, 1]
            u += h[0, 2]
            u /= w
            v = a * h[1, 0]
            v += b * h[1, 1]
            v += h[1, 2]
            v /= w
            lo_u, hi_u = -0.5 * scale, (cols - 0.5) * scale
            lo_v, hi_v = -0.5 * scale, (rows - 0.5) * scale
            wbuf = self._wbuf[y0:y1, x0:x1]
            # w = 1/depth: nearer surfaces have larger w; w <= 0 means the plane is behind.
            mask = w > wbuf
            mask &= u >= lo_u
            mask &= u <= hi_u
            mask &= v >= lo_v
            mask &= v <= hi_v
        if not mask.any():
            return None
        np.copyto(u, np.float32(-10.0), where=~mask)
        np.copyto(v, np.float32(-10.0), where=~mask)
        sampled = cv2.remap(tex, u, v, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        np.copyto(canvas[y0:y1, x0:x1], sampled, where=mask)
        np.copyto(wbuf, w, where=mask)
        return box, level
