"""Step 1's board poses: the default plan reaches further into the image and tilts more than the old one."""

import numpy as np

from calibration.procedure import NOMINAL_F_PX, ProcedureSettings, _chessboard_poses
from vision.calib_boards import Chessboard
from vision.camera import CameraModel


def _plan(s: ProcedureSettings):
    board = Chessboard(11, 8, 0.05)
    Ts = _chessboard_poses(s.intrinsics_views, board, np.random.default_rng(0), max_tilt_deg=s.intrinsics_tilt_deg,
                           spread=s.intrinsics_spread, distances_m=s.intrinsics_distances_m)
    cam = CameraModel.from_fov(1626, 1236, NOMINAL_F_PX)
    P = board.object_points()
    uv = np.vstack([cam.project(P @ T[:3, :3].T + T[:3, 3]) for T in Ts])
    tilt = np.degrees([np.arccos(T[2, 2]) for T in Ts])
    return Ts, uv, tilt, cam


def test_default_plan_covers_the_image_corners_within_the_image():
    new = ProcedureSettings()
    old = ProcedureSettings(intrinsics_views=14, intrinsics_tilt_deg=28.0, intrinsics_spread=1.0,
                            intrinsics_distances_m=(1.55, 1.85))  # the plan of runs 1-8
    Ts, uv, tilt, cam = _plan(new)
    assert len(Ts) == new.intrinsics_views
    assert np.all(cam.in_image(uv, 40.0))
    _, uv_old, tilt_old, _ = _plan(old)
    c = np.array(cam.image_size) / 2
    r, r_old = np.linalg.norm(uv - c, axis=1), np.linalg.norm(uv_old - c, axis=1)
    # many more corners far out (where the distortion centre shows) and steeper tilts
    assert np.sum(r > 650) > 3 * np.sum(r_old > 650)
    assert tilt.max() > tilt_old.max()
    # but not so steep that the corner finder errs (module doc of calibration.procedure settings)
    assert tilt.max() < 55
