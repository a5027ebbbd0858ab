"""Live capture of intrinsic-calibration views (step 1) with guidance for the technician.

:class:`IntrinsicsCapture` takes frames one at a time (from a camera, a video, a folder), keeps
the ones that add something - corners in image cells not covered yet, or a board tilt not seen
yet - recalibrates after each kept view, and reports :class:`calibration.guidance.CaptureGuidance`
so the technician knows where to move the board next and when to stop. Pure computation: the
command line (``stereotrack calibrate capture``) owns the frame source and the files.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.guidance import CaptureGuidance, board_tilts_deg, capture_guidance, coverage_cells
from calibration.intrinsics import MIN_VIEWS, IntrinsicsResult, ViewObservation, calibrate_views
from vision.calib_boards import CalibrationBoard, Chessboard
from vision.camera import CameraModel
from vision.errors import EstimationError

#: A view whose tilt is within this of a kept view's and that covers no new cell adds little [deg].
NOVEL_TILT_DEG = 8.0


@dataclass(frozen=True)
class CaptureUpdate:
    """What happened to one offered frame.

    Attributes
    ----------
    kept : the view was added to the calibration set.
    reason : why it was kept or skipped ("board not found", "new cells: 3", ...).
    guidance : guidance over the kept views (after this frame).
    n_kept : number of kept views.
    """

    kept: bool
    reason: str
    guidance: CaptureGuidance | None
    n_kept: int


class IntrinsicsCapture:
    """Incremental calibration-view collector.

    Parameters
    ----------
    board : the calibration board.
    image_size : (width, height) of the camera [px].
    camera_guess : model used for board poses until the views calibrate themselves; default a
        centred pinhole with f = image width (about 53 deg horizontal field of view).
    model : distortion model of the running calibration ("standard" or "rational").
    """

    def __init__(self, board: CalibrationBoard, image_size: tuple[int, int], *,
                 camera_guess: CameraModel | None = None, model: str = "standard") -> None:
        self.board = board
        self.image_size = (int(image_size[0]), int(image_size[1]))
        w, h = self.image_size
        self.camera = camera_guess or CameraModel.from_fov(w, h, float(w))
        self.model = model
        self.views: list[ViewObservation] = []
        self.result: IntrinsicsResult | None = None
        self.guidance: CaptureGuidance | None = None

    def _tilt(self, view: ViewObservation) -> np.ndarray | None:
        import cv2

        ok, rvec, _ = cv2.solvePnP(view.object_points_m, view.corners_px, self.camera.K, self.camera.dist)
        if not ok:
            return None
        tx, ty = board_tilts_deg(cv2.Rodrigues(rvec)[0][None])
        return np.array([tx[0], ty[0]])

    def offer(self, image: np.ndarray, name: str) -> CaptureUpdate:
        """Detect the board in ``image`` (uint8 grey) and keep the view if it adds something."""
        if (image.shape[1], image.shape[0]) != self.image_size:
            return CaptureUpdate(False, f"image is {image.shape[1]}x{image.shape[0]}, expected "
                                 f"{self.image_size[0]}x{self.image_size[1]}", self.guidance, len(self.views))
        det = self.board.detect_points(image) if not isinstance(self.board, Chessboard) else \
            self.board.detect_points(image, method="classic")
        if det is None:
            return CaptureUpdate(False, "board not found", self.guidance, len(self.views))
        view = ViewObservation(name, det.ids, det.corners_px, det.object_points_m)
        old_cells = coverage_cells([v.corners_px for v in self.views], self.image_size) > 0
        new_cells = int(np.sum((coverage_cells([view.corners_px], self.image_size) > 0) & ~old_cells))
        tilt = self._tilt(view)
        kept_tilts = [t for t in (self._tilt(v) for v in self.views) if t is not None]
        novel_tilt = tilt is not None and (
            not kept_tilts or np.min(np.linalg.norm(np.array(kept_tilts) - tilt, axis=1)) > NOVEL_TILT_DEG
        )
        if self.views and new_cells == 0 and not novel_tilt:
            return CaptureUpdate(False, "nothing new (same cells, similar tilt)", self.guidance, len(self.views))
        self.views.append(view)
        reason = f"kept: {new_cells} new cell(s)" + (", new tilt" if novel_tilt else "")
        self._update()
        return CaptureUpdate(True, reason, self.guidance, len(self.views))

    def _update(self) -> None:
        fx_std = None
        if len(self.views) >= MIN_VIEWS:
            try:
                self.result = calibrate_views(self.views, self.image_size, model=self.model,
                                              board_spec=self.board.spec(), where="captured views")
                self.camera = self.result.camera
                fx_std = self.result.std_intrinsics.get("fx")
            except EstimationError:
                self.result = None  # too few or degenerate views so far: keep the guess
        self.guidance = capture_guidance([v.object_points_m for v in self.views],
                                         [v.corners_px for v in self.views], self.camera, fx_std_px=fx_std)

    @property
    def good_enough(self) -> bool:
        return bool(self.guidance is not None and self.guidance.good_enough)
