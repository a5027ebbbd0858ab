"""Step 1 of the calibration procedure: intrinsics of one camera from views of a planar board.

Detection uses :mod:`vision.calib_boards`; the solver is OpenCV's ``calibrateCameraExtended``
(Zhang's method + Levenberg-Marquardt on reprojection error), which also gives the standard
deviations of the intrinsics. Also here: :func:`camera_pair_check`, a stereo calibration of two
already-calibrated cameras that reports how consistent the pair is (RMS, baseline, epipolar error).

This module reads image files (calibration/ may do I/O); the maths stays in vision/ and OpenCV.
"""

from __future__ import annotations

import glob as globlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vision.calib_boards import BoardDetection, CalibrationBoard, Chessboard
from vision.camera import CameraModel
from vision.errors import EstimationError, InputError

MODELS = {
    # OpenCV's default: k1, k2, p1, p2, k3.
    "standard": (0, ("k1", "k2", "p1", "p2", "k3")),
    # Rational radial model: k1, k2, p1, p2, k3, k4, k5, k6.
    "rational": (cv2.CALIB_RATIONAL_MODEL, ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    # Rational + thin prism (s1..s4: a tilted or decentred element): 12 coefficients.
    "thin_prism": (cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL,
                   ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")),
    # + tilted sensor (taux, tauy: Scheimpflug): 14 coefficients.
    "tilted": (cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL,
               ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "taux", "tauy")),
}
# Order of calibrateCameraExtended's stdDeviationsIntrinsics (OpenCV 5.1 docs).
_STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
              "s1", "s2", "s3", "s4", "taux", "tauy")
MIN_VIEWS = 3
# IntrinsicsResult.extras entries that go into the --json summary (JSON-able dicts).
_SUMMARY_EXTRAS = ("board_warp", "projection_uncertainty_px")


@dataclass(frozen=True)
class RejectedView:
    """A view that did not enter the calibration, and why."""

    path: str
    reason: str


@dataclass(frozen=True)
class ViewObservation:
    """Board features found in one image.

    Attributes
    ----------
    path : the image file (or a name for an in-memory image).
    ids : (N,) feature ids of the board.
    corners_px : (N, 2) detected corners, OpenCV pixels.
    object_points_m : (N, 3) the same features in the board frame [m].
    """

    path: str
    ids: np.ndarray
    corners_px: np.ndarray
    object_points_m: np.ndarray


@dataclass(frozen=True)
class IntrinsicsResult:
    """Outcome of :func:`calibrate_intrinsics`.

    Attributes
    ----------
    camera : the calibrated :class:`CameraModel` (K, dist of the chosen model, image size).
    model : "standard" (5 coefficients) or "rational" (8).
    rms_px : overall RMS reprojection error over all corners [px] (OpenCV's return value).
    per_view_rms_px : (V,) RMS reprojection error of each used view [px].
    views_used : (V,) image paths, in the order of the per-view arrays.
    views_rejected : images left out, with the reason.
    std_intrinsics : standard deviation of fx, fy, cx, cy [px] and of each distortion
        coefficient of the model, from OpenCV's covariance (scaled by the residual variance).
    residuals_px : V arrays (N_i, 2): detected minus reprojected corner [px].
    corners_px : V arrays (N_i, 2): the detected corners (for coverage maps).
    object_points_m : V arrays (N_i, 3): the matching board points [m].
    T_cam_board : (V, 4, 4) estimated board pose in each view.
    board_spec : the board used.
    """

    camera: CameraModel
    model: str
    rms_px: float
    per_view_rms_px: np.ndarray
    views_used: tuple[str, ...]
    views_rejected: tuple[RejectedView, ...]
    std_intrinsics: dict[str, float]
    residuals_px: tuple[np.ndarray, ...]
    corners_px: tuple[np.ndarray, ...]
    object_points_m: tuple[np.ndarray, ...]
    T_cam_board: np.ndarray
    board_spec: str = ""
    extras: dict = field(default_factory=dict)

    def summary(self) -> dict:
        """The JSON-able summary the command prints (``--json``)."""
        return {
            "rms_px": self.rms_px,
            "K": self.camera.K,
            "dist": self.camera.dist,
            "image_size": list(self.camera.image_size),
            "model": self.model,
            "board": self.board_spec,
            "views_used": len(self.views_used),
            "views_used_paths": list(self.views_used),
            "per_view_rms_px": [float(e) for e in self.per_view_rms_px],  # order of views_used_paths
            "std_intrinsics": self.std_intrinsics,
            "views_rejected": [{"path": r.path, "reason": r.reason} for r in self.views_rejected],
            **{k: v for k, v in self.extras.items() if k in _SUMMARY_EXTRAS},
        }


# ---------------------------------------------------------------------------------- inputs
def resolve_images(images: str | Sequence[str | Path]) -> list[str]:
    """A glob pattern or a list of paths -> sorted list of paths; error if nothing matches."""
    if isinstance(images, str | Path):
        pattern = str(images)
        paths = sorted(globlib.glob(pattern))
        if not paths:
            if Path(pattern).exists():  # a plain file name without glob characters
                return [pattern]
            raise InputError(f"no images match '{pattern}'")
        return paths
    paths = [str(p) for p in images]
    if not paths:
        raise InputError("no images given")
    return paths


def read_gray(path: str) -> np.ndarray:
    """Read an image file as uint8 grey; :class:`InputError` naming the file if it cannot be."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"image '{path}' does not exist or is not a file")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError(f"image '{path}' cannot be read: {exc.strerror or exc}") from None
    # imdecode instead of imread: same decoders, but no OpenCV warning lines on stderr.
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE) if data else None
    if img is None:
        raise InputError(f"image '{path}' is corrupt or not an image format OpenCV can decode")
    return img


def _detect(board: CalibrationBoard, image: np.ndarray, detector: str) -> BoardDetection | None:
    if isinstance(board, Chessboard):
        return board.detect_points(image, method=detector)
    return board.detect_points(image)


def detect_views(
    images: str | Sequence[str | Path],
    board: CalibrationBoard,
    *,
    detector: str = "classic",
    progress: bool = True,
) -> tuple[list[ViewObservation], list[RejectedView], tuple[int, int], str]:
    """Detect ``board`` in every image.

    Returns
    -------
    views, rejected, image_size (width, height), description of the input (for messages).
    """
    paths = resolve_images(images)
    where = images if isinstance(images, str | Path) else f"{len(paths)} listed images"
    views: list[ViewObservation] = []
    rejected: list[RejectedView] = []
    sizes: list[tuple[int, int]] = []
    from tqdm import tqdm

    # disable=None: a bar only when stderr is a terminal, so logs and error output stay clean.
    with tqdm(paths, desc="detecting board", unit="img", leave=False,
              disable=None if progress else True) as iterator:
        for path in iterator:
            _detect_one(path, board, detector, views, rejected, sizes)
    return views, rejected, sizes[0], str(where)


def _detect_one(path, board, detector, views, rejected, sizes) -> None:
    img = read_gray(path)
    size = (img.shape[1], img.shape[0])
    if not sizes:
        sizes.append(size)
    elif size != sizes[0]:
        raise InputError(
            f"image '{path}' is {size[0]}x{size[1]} but the earlier images are "
            f"{sizes[0][0]}x{sizes[0][1]}; one calibration needs one image size"
        )
    det = _detect(board, img, detector)
    if det is None:
        rejected.append(RejectedView(path, f"board {board.spec()} not found"))
        return
    views.append(ViewObservation(path, det.ids, det.corners_px, det.object_points_m))


# ---------------------------------------------------------------------------------- solver
def _rt_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).reshape(3)
    return T


def solve_opencv(views: Sequence[ViewObservation], image_size: tuple[int, int], model: str,
                 where: str = "the images"):
    """OpenCV's calibration of ``views`` with ``model``: (rms, K, dist, rvecs, tvecs, std, per_view_rms).

    The raw solve (any key of :data:`MODELS`, the 14-coefficient tilted model included, which
    :class:`CameraModel` does not hold); :func:`calibrate_views` wraps it."""
    flags, dist_names = MODELS[model]
    obj = [np.ascontiguousarray(v.object_points_m, np.float32).reshape(-1, 1, 3) for v in views]
    img = [np.ascontiguousarray(v.corners_px, np.float32).reshape(-1, 1, 2) for v in views]
    try:
        rms, K, dist, rvecs, tvecs, std_int, _std_ext, per_view = cv2.calibrateCameraExtended(
            obj, img, tuple(int(s) for s in image_size), None, None, flags=flags,
            # OpenCV's default stops after 30 iterations; the rational model sometimes needs more.
            criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, np.finfo(float).eps),
        )
    except cv2.error as exc:
        raise EstimationError(f"OpenCV calibration failed on '{where}': {exc.err}") from None
    return rms, K, np.asarray(dist, float).ravel()[: len(dist_names)], rvecs, tvecs, std_int, per_view


def calibrate_views(
    views: Sequence[ViewObservation],
    image_size: tuple[int, int],
    *,
    model: str = "standard",
    rejected: Sequence[RejectedView] = (),
    board_spec: str = "",
    where: str = "the images",
    board_warp: bool = False,
    uncertainty_distance_m: float | None = None,
    with_uncertainty: bool = False,
) -> IntrinsicsResult:
    """Calibrate from detections already made (e.g. of rendered, in-memory images).

    Parameters
    ----------
    views : detections, one per image, at least :data:`MIN_VIEWS`.
    image_size : (width, height) [px].
    model : "standard" (k1, k2, p1, p2, k3) or "rational" (k1..k6, p1, p2).
    board_warp : also estimate the board's deflection (two parabolic terms, mrcal's model; see
        :mod:`calibration.intrinsics_refine`) jointly with everything else, starting from
        OpenCV's flat-board solution; the result (camera, residuals, RMS, standard deviations)
        is then the warped one and ``extras["board_warp"]`` holds the deflection and the flat RMS.
    with_uncertainty : compute the projection uncertainty over the image (mrcal's mean-frames
        method) at ``uncertainty_distance_m`` (default: the median range of the board corners)
        and at infinity: ``extras["projection_uncertainty_px"]`` (summary figures) and
        ``extras["projection_uncertainty"]`` (the maps).
    """
    if model not in MODELS or len(MODELS[model][1]) > 12:
        raise InputError(f"model must be one of {sorted(m for m in MODELS if len(MODELS[m][1]) <= 12)}, got {model!r}")
    if len(views) < MIN_VIEWS:
        tried = len(views) + len(rejected)
        if not views:
            raise InputError(f"no calibration board found in any of the {tried} image(s) of '{where}'")
        raise EstimationError(
            f"the board was found in only {len(views)} of {tried} image(s) of '{where}'; "
            f"intrinsic calibration needs at least {MIN_VIEWS} views"
        )
    dist_names = MODELS[model][1]
    rms, K, dist, rvecs, tvecs, std_int, per_view = solve_opencv(views, image_size, model, where)
    camera = CameraModel(K=K, dist=dist, image_size=tuple(image_size))
    std = np.asarray(std_int, float).ravel()
    std_intrinsics = {n: float(s) for n, s in zip(_STD_NAMES, std, strict=False) if n in ("fx", "fy", "cx", "cy") + dist_names}
    residuals, Ts = [], []
    for v, rv, tv in zip(views, rvecs, tvecs, strict=True):
        proj = cv2.projectPoints(v.object_points_m.astype(float), rv, tv, K, dist)[0].reshape(-1, 2)
        residuals.append(v.corners_px - proj)
        Ts.append(_rt_to_T(rv, tv))
    per_view = np.asarray(per_view, float).ravel()
    extras: dict = {}
    if board_warp or with_uncertainty:
        from calibration.intrinsics_refine import fit_lens, uncertainty_extras

        fit = fit_lens([v.object_points_m for v in views], [v.corners_px for v in views], camera, np.array(Ts),
                       board_warp=board_warp)
        if board_warp:
            extras["board_warp"] = {
                "deflection_mm": [float(c * 1e3) for c in fit.warp_m],
                "deflection_std_mm": [float(c * 1e3) for c in fit.warp_std_m],
                "rms_px_flat": float(rms),
                "rms_px_warped": fit.rms_px,
            }
            camera, rms, Ts = fit.camera, fit.rms_px, list(fit.T_cam_board)
            residuals = list(fit.residuals_px)
            per_view = np.array([np.sqrt(np.mean(np.sum(r**2, 1))) for r in residuals])
            std = fit.std()
            std_intrinsics = {n: float(s) for n, s in zip(("fx", "fy", "cx", "cy") + dist_names, std, strict=False)}
        if with_uncertainty:
            extras.update(uncertainty_extras(fit, uncertainty_distance_m))
    return IntrinsicsResult(
        camera=camera,
        model=model,
        rms_px=float(rms),
        per_view_rms_px=per_view,
        views_used=tuple(v.path for v in views),
        views_rejected=tuple(rejected),
        std_intrinsics=std_intrinsics,
        residuals_px=tuple(residuals),
        corners_px=tuple(v.corners_px for v in views),
        object_points_m=tuple(v.object_points_m for v in views),
        T_cam_board=np.array(Ts),
        board_spec=board_spec,
        extras=extras,
    )


def calibrate_intrinsics(
    image_paths: str | Sequence[str | Path],
    board: CalibrationBoard,
    model: str = "standard",
    progress: bool = True,
    *,
    detector: str = "classic",
    board_warp: bool = False,
    with_uncertainty: bool = False,
    uncertainty_distance_m: float | None = None,
) -> IntrinsicsResult:
    """Calibrate one camera's intrinsics from images of a planar board.

    Parameters
    ----------
    image_paths : a glob pattern (e.g. ``"data/left*.jpg"``) or a list of image files.
    board : :class:`vision.calib_boards.Chessboard` or :class:`~vision.calib_boards.CharucoBoard`.
    model : "standard" (OpenCV's 5 coefficients) or "rational" (``CALIB_RATIONAL_MODEL``, 8).
    progress : show a tqdm bar on stderr during detection.
    detector : chessboard corner detector, "classic" or "sb" (see ``Chessboard.detect``).
    board_warp, with_uncertainty, uncertainty_distance_m : see :func:`calibrate_views`.

    Raises
    ------
    InputError : no file matches, an image is unreadable or corrupt (named), images differ in
        size, or the board is found in none of them (the glob and the count are named).
    EstimationError : fewer than 3 usable views, or OpenCV's solver fails.
    """
    views, rejected, size, where = detect_views(image_paths, board, detector=detector, progress=progress)
    return calibrate_views(views, size, model=model, rejected=rejected, board_spec=board.spec(), where=where,
                           board_warp=board_warp, with_uncertainty=with_uncertainty,
                           uncertainty_distance_m=uncertainty_distance_m)


# ---------------------------------------------------------------------------------- stereo pair
@dataclass(frozen=True)
class PairCheck:
    """Consistency of two calibrated cameras seeing the same board views.

    Attributes
    ----------
    rms_px : stereo reprojection RMS over both cameras with the intrinsics held fixed [px].
    per_view_rms_px : (V, 2) per view, (left, right) [px].
    T_right_left : (4, 4) pose of the left camera in the right camera frame.
    baseline_m : distance between the camera centres [m] (in units of the board's square size).
    epipolar_rms_px : RMS distance of each corner from the epipolar line of its partner [px].
    views_used : (V,) pairs of (left path, right path).
    views_rejected : pairs where either image gave no detection.
    """

    rms_px: float
    per_view_rms_px: np.ndarray
    T_right_left: np.ndarray
    baseline_m: float
    epipolar_rms_px: float
    views_used: tuple[tuple[str, str], ...]
    views_rejected: tuple[RejectedView, ...]

    def summary(self) -> dict:
        return {
            "rms_px": self.rms_px,
            "baseline_m": self.baseline_m,
            "epipolar_rms_px": self.epipolar_rms_px,
            "T_right_left": self.T_right_left,
            "per_view_rms_px": self.per_view_rms_px,
            "views_used": len(self.views_used),
            "views_rejected": [{"path": r.path, "reason": r.reason} for r in self.views_rejected],
        }


def _common(a: ViewObservation, b: ViewObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    return a.object_points_m[ia], a.corners_px[ia], b.corners_px[ib]


def camera_pair_check(
    left_images: str | Sequence[str | Path],
    right_images: str | Sequence[str | Path],
    board: CalibrationBoard,
    camera_left: CameraModel,
    camera_right: CameraModel,
    *,
    progress: bool = True,
    detector: str = "classic",
) -> PairCheck:
    """Stereo calibration of a camera pair with each camera's intrinsics held fixed.

    Images pair up by sorted order (``left01`` with ``right01``); both lists must be equally
    long. Pairs where either camera misses the board are rejected.

    Raises
    ------
    InputError : different numbers of left and right images, or image sizes that do not match
        the cameras.
    EstimationError : fewer than 3 usable pairs.
    """
    lv, _, lsize, lwhere = detect_views(left_images, board, detector=detector, progress=progress)
    rv, _, rsize, rwhere = detect_views(right_images, board, detector=detector, progress=progress)
    for size, cam, where in ((lsize, camera_left, lwhere), (rsize, camera_right, rwhere)):
        if tuple(size) != tuple(cam.image_size):
            raise InputError(f"images '{where}' are {size[0]}x{size[1]} but the camera model is "
                             f"{cam.image_size[0]}x{cam.image_size[1]}")
    lpaths = resolve_images(left_images)
    rpaths = resolve_images(right_images)
    if len(lpaths) != len(rpaths):
        raise InputError(f"'{lwhere}' has {len(lpaths)} images but '{rwhere}' has {len(rpaths)}; "
                         "pairs need one right image per left image")
    lmap = {v.path: v for v in lv}
    rmap = {v.path: v for v in rv}
    obj, il, ir, used, rejected = [], [], [], [], []
    for lp, rp in zip(lpaths, rpaths, strict=True):
        if lp not in lmap or rp not in rmap:
            missing = lp if lp not in lmap else rp
            rejected.append(RejectedView(f"{lp} + {rp}", f"board not found in {missing}"))
            continue
        o, a, b = _common(lmap[lp], rmap[rp])
        if len(o) < 6:
            rejected.append(RejectedView(f"{lp} + {rp}", f"only {len(o)} corners seen by both"))
            continue
        obj.append(o.astype(np.float32).reshape(-1, 1, 3))
        il.append(a.astype(np.float32).reshape(-1, 1, 2))
        ir.append(b.astype(np.float32).reshape(-1, 1, 2))
        used.append((lp, rp))
    if len(used) < MIN_VIEWS:
        raise EstimationError(f"only {len(used)} image pairs of '{lwhere}' / '{rwhere}' show the board "
                              f"in both cameras; the pair check needs at least {MIN_VIEWS}")
    R0, T0 = np.eye(3), np.zeros((3, 1))
    rms, _, _, _, _, R, T, E, F, _, _, per_view = cv2.stereoCalibrateExtended(
        obj, il, ir, camera_left.K, camera_left.dist, camera_right.K, camera_right.dist,
        tuple(camera_left.image_size), R0, T0, flags=cv2.CALIB_FIX_INTRINSIC,
    )
    T_rl = np.eye(4)
    T_rl[:3, :3] = R
    T_rl[:3, 3] = np.ravel(T)
    # Epipolar check on undistorted pixels: distance of each right corner from the line F x_left.
    errs = []
    for a, b in zip(il, ir, strict=True):
        ua = cv2.undistortPoints(a, camera_left.K, camera_left.dist, P=camera_left.K).reshape(-1, 2)
        ub = cv2.undistortPoints(b, camera_right.K, camera_right.dist, P=camera_right.K).reshape(-1, 2)
        lines_r = cv2.computeCorrespondEpilines(ua.reshape(-1, 1, 2), 1, F).reshape(-1, 3)
        lines_l = cv2.computeCorrespondEpilines(ub.reshape(-1, 1, 2), 2, F).reshape(-1, 3)
        errs.append(np.abs(np.sum(lines_r[:, :2] * ub, 1) + lines_r[:, 2]))
        errs.append(np.abs(np.sum(lines_l[:, :2] * ua, 1) + lines_l[:, 2]))
    e = np.concatenate(errs)
    return PairCheck(
        rms_px=float(rms),
        per_view_rms_px=np.asarray(per_view, float).reshape(-1, 2),
        T_right_left=T_rl,
        baseline_m=float(np.linalg.norm(T)),
        epipolar_rms_px=float(np.sqrt(np.mean(e**2))),
        views_used=tuple(used),
        views_rejected=tuple(rejected),
    )
