"""The tracked board: its model (marker corners in the board frame, the tip point), the rigid fit
of its pose to triangulated corners (with outlier rejection), and the model from a rig file.

Pure computation. Frames: ``board`` (the board's own frame, in which the rig file gives its
marker corners and ``tip_point_m``), ``world``. Units: m.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from tracker.estimation import MarkerTriangulation
from vision.transforms import apply_T


@dataclass(frozen=True)
class BoardModel:
    """The geometry of a coded-marker board in its own frame (from the rig file).

    Attributes
    ----------
    ids : (K,) marker ids on the board.
    corners_board_m : (K, 4, 3) their corners in the board frame [m], OpenCV order.
    tip_point_m : (3,) the crane-tip point in the board frame [m].
    tracked_id : the id of the tracked marker (the seed's "lowest marker on the board").
    dictionary : OpenCV dictionary name of its markers.
    """

    ids: np.ndarray
    corners_board_m: np.ndarray
    tip_point_m: np.ndarray
    tracked_id: int
    dictionary: str = "DICT_4X4_250"

    @classmethod
    def from_board(cls, board) -> BoardModel:
        """From a :class:`vision.boards.MarkerBoard` (``all_corners()``, ``tip_point_m``).

        The tracked marker is the board's ``tracked_id`` if it has one, else the lowest marker
        (largest mean y in the board frame: texture rows run downwards).
        """
        ids, corners = board.all_corners()
        ids = np.asarray(ids, dtype=np.int64)
        corners = np.asarray(corners, dtype=float).reshape(-1, 4, 3)
        tracked = getattr(board, "tracked_id", None)
        if tracked is None:
            tracked = int(ids[np.argmax(corners[:, :, 1].mean(axis=1))])
        return cls(ids=ids, corners_board_m=corners, tip_point_m=np.asarray(board.tip_point_m, float).reshape(3),
                   tracked_id=int(tracked), dictionary=str(getattr(board, "dictionary", "DICT_4X4_250")))

    @cached_property
    def _row_of(self) -> dict[int, int]:
        return {int(i): k for k, i in enumerate(self.ids.tolist())}

    def corners_of(self, ids: np.ndarray) -> np.ndarray:
        idx = self._row_of
        return self.corners_board_m[[idx[i] for i in np.asarray(ids).tolist()]]

    def on_board(self, ids: np.ndarray) -> np.ndarray:
        """Boolean mask of ``ids`` that are this board's markers (``np.isin`` costs ~20 us per call
        on the hot path; a handful of ids are looked up in a dict)."""
        idx = self._row_of
        return np.array([i in idx for i in np.asarray(ids).tolist()], dtype=bool)

    @property
    def centre_m(self) -> np.ndarray:
        return self.corners_board_m.reshape(-1, 3).mean(axis=0)


@dataclass(frozen=True)
class BoardPose:
    """Rigid fit of a board's triangulated corners to its model.

    Attributes
    ----------
    T_world_board : (4, 4) board pose in the world.
    tip_world_m : (3,) ``T_world_board @ tip_point_m`` [m].
    ids : (K,) markers used in the fit (after outlier rejection).
    rms_m : RMS distance of the used corners from the fitted model [m].
    rejected_ids : markers left out as outliers.
    """

    T_world_board: np.ndarray
    tip_world_m: np.ndarray
    ids: np.ndarray
    rms_m: float
    rejected_ids: np.ndarray


def _rigid_fit(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """T_world_board (4, 4) with B (world) ~ T A (board): Kabsch, as
    :func:`vision.fit.rigid_transform` without its input checks (a few numpy calls on the hot
    path); collinear corners (cannot happen with >= 1 whole marker) raise ValueError."""
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    H = (A - ca).T @ (B - cb)
    U, s, Vt = np.linalg.svd(H)
    if not s[1] > 1e-9 * max(s[0], 1e-300):
        raise ValueError("board fit: the corners are collinear; the rotation is undetermined")
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:  # a reflection: flip the axis of the smallest singular value
        Vt = Vt.copy()
        Vt[2] = -Vt[2]
        R = Vt.T @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def fit_board(
    board: BoardModel,
    markers: MarkerTriangulation,
    *,
    min_markers: int = 1,
    outlier_m: float = 0.01,
) -> BoardPose | None:
    """Tip-board pose from all of its triangulated corners (Kabsch), with outlier rejection.

    A single marker already fixes the pose (4 non-collinear corners); more markers spread over
    the board make the rotation, and so the tip point away from the markers, far more precise.
    Markers whose corners miss the fitted model by more than ``outlier_m`` (a mis-detection, a
    corner refined onto the wrong edge) are dropped one at a time, worst first, and the fit is
    repeated.

    Returns None when fewer than ``min_markers`` markers of the board were triangulated.
    """
    on_board = board.on_board(markers.ids)
    ids = markers.ids[on_board]
    if len(ids) < max(1, min_markers):
        return None
    world = markers.corners_world_m[on_board]
    model = board.corners_of(ids)
    keep = np.ones(len(ids), dtype=bool)
    rejected: list[int] = []
    model_pts, world_pts = model.reshape(-1, 3), world.reshape(-1, 3)
    while True:
        T = _rigid_fit(model[keep].reshape(-1, 3), world[keep].reshape(-1, 3))
        # the distances of every corner from the fitted model (apply_T and norm, inlined)
        res = np.sqrt(((model_pts @ T[:3, :3].T + T[:3, 3] - world_pts) ** 2).sum(-1)).reshape(-1, 4)
        worst_per_marker = res.max(axis=1)
        worst_per_marker[~keep] = -1.0
        k = int(np.argmax(worst_per_marker))
        if worst_per_marker[k] <= outlier_m or keep.sum() <= max(1, min_markers):
            break
        keep[k] = False
        rejected.append(int(ids[k]))
    rms = float(np.sqrt(np.mean(res[keep] ** 2)))
    return BoardPose(
        T_world_board=T,
        tip_world_m=apply_T(T, board.tip_point_m),
        ids=ids[keep],
        rms_m=rms,
        rejected_ids=np.array(rejected, dtype=np.int64),
    )


def board_model_from_rig(rig, name: str = "tip_board") -> BoardModel:
    """The tip board from the rig file's ``boards`` section (default: the standard crane-tip board)."""
    from vision import boards as vb

    d = (rig.boards or {}).get(name)
    board = vb.board_from_dict(d, f"rig boards.{name}") if d else vb.crane_tip_board()
    return BoardModel.from_board(board)
