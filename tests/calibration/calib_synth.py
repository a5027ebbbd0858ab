"""Synthetic observations for the calibration tests: a true gimbal, patterns, projected corners.

Everything here is test truth; the estimators only receive the PatternView / CrossView lists.
"""

from __future__ import annotations

import numpy as np

from calibration.axes import PatternGeometry, PatternView
from calibration.tick_history import TickHistory
from vision.camera import CameraModel
from vision.gimbal import AxisModel, GimbalModel
from vision.transforms import exp_so3, make_T


class ManualClock:
    """A timebase (``monotonic``, ``monotonic_ns``, ``sleep``) that moves only when slept on, for
    the capture's waits without real time."""

    def __init__(self, t0_s: float = 0.0):
        self.t = float(t0_s)

    def monotonic(self):
        return self.t

    def monotonic_ns(self):
        return int(round(self.t * 1e9))

    def sleep(self, s):
        self.t += s


def camera(f_px: float = 2727.0, dist=(-0.08, 0.06, 3e-4, -2e-4, 0.0)) -> CameraModel:
    K = np.array([[f_px, 0, 812.0], [0, f_px * 1.0005, 619.0], [0, 0, 1]])
    return CameraModel(K, np.array(dist, float), (1626, 1236))


def true_gimbal(*, sign=(1, -1), zero=(4096 * 3 // 2 + 137, 4096 * 3 // 2 - 211), servo_ids=(1, 2),
                T_world_gimbal=None) -> GimbalModel:
    """A gimbal with the imperfections step 2 must find (base frame: z up along the nominal pan axis)."""
    w_p = exp_so3(np.radians([0.3, -0.2, 0])) @ [0, 0, 1.0]
    w_t = exp_so3(np.radians([0, 0.25, 0.4])) @ [1.0, 0, 0]  # not perpendicular to pan
    q_p = np.array([0.002, -0.0015, 0.0])
    q_t = np.array([0.0, 0.004, 0.065])  # 4 mm off the pan axis: axes do not intersect
    # camera 30 mm in front of and 25 mm above the tilt axis, looking along base +y
    R = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # columns: cam x, y, z in base
    M = make_T(exp_so3(np.radians([0.5, -0.3, 0.2])) @ R, [0.003, 0.034, 0.09])
    pan = AxisModel(servo_ids[0], w_p, q_p, zero[0], sign[0], 3.0)
    tilt = AxisModel(servo_ids[1], w_t, q_t, zero[1], sign[1], 3.0)
    return GimbalModel("cam", pan, tilt, M, np.eye(4) if T_world_gimbal is None else T_world_gimbal)


def big_pattern(cols: int = 12, rows: int = 8, pitch_m: float = 0.17, marker_m: float = 0.12, first_id: int = 0):
    """A flat grid of square markers (OpenCV corner order TL, TR, BR, BL in the x-y plane)."""
    corners = {}
    k = first_id
    for r in range(rows):
        for c in range(cols):
            x0, y0 = c * pitch_m, r * pitch_m
            corners[k] = np.array([[x0, y0, 0], [x0 + marker_m, y0, 0], [x0 + marker_m, y0 + marker_m, 0],
                                   [x0, y0 + marker_m, 0]], float)
            k += 1
    return PatternGeometry("large", corners)


def pattern_in_front(model: GimbalModel, distance_m: float = 2.6) -> np.ndarray:
    """T_gimbal_pattern: the pattern centred on the home optical axis, facing the camera."""
    geo_w, geo_h = 12 * 0.17, 8 * 0.17
    M = model.M_gimbal_cam
    T_cam_pat = make_T(np.eye(3), [-geo_w / 2, -geo_h / 2, distance_m])
    return M @ T_cam_pat


def observe(cam: CameraModel, T_cam_obj: np.ndarray, geo: PatternGeometry, noise_px: float, rng,
            margin_px: float = 5.0):
    ids, corners = [], []
    for i, c in geo.corners_m.items():
        p = c @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
        if np.any(p[:, 2] <= 0):
            continue
        uv = cam.project(p)
        if not np.all(cam.in_image(uv, margin_px)):
            continue
        ids.append(i)
        corners.append(uv + rng.normal(0, noise_px, uv.shape))
    return np.array(ids, int), np.array(corners).reshape(-1, 4, 2)


def axis_views(cam: CameraModel, model: GimbalModel, geo: PatternGeometry, T_gimbal_pat: np.ndarray, *,
               pan_deg=(-14, 14), tilt_deg=(-10, 10), n_stops: int = 15, noise_px: float = 0.2,
               backlash_rad=(0.0, 0.0), both_directions: bool = True, rng=None, grid: int = 3,
               hunting: bool = False, preloaded: tuple[bool, bool] = (False, True)):
    """Pan sweep (tilt at home), tilt sweep (pan at home), both directions, and a few grid poses.

    ``hunting``: each view has an encoder history (:class:`TickHistory`): the final approach,
    then a static error of -2..2 ticks and +-1 tick hunting at rest; a free axis's output stays
    at the extreme reading minus the approach's half play, a ``preloaded`` one follows the
    reading at the exposure. The view's own readings are then the LAST of the history (after
    the exposure), as a capture that reads once would have them.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    views = []

    def shoot(pan_rad, tilt_rad, sweep, approach):
        pt = int(model.pan.rad_to_ticks(pan_rad))
        tt = int(model.tilt.rad_to_ticks(tilt_rad))
        hist, t_exp, eff = None, 0, np.array([pt, tt], float)
        if hunting:
            cols = []
            for a, g in enumerate((pt, tt)):
                move = np.round(np.linspace(g - approach[a] * 30, g, 8))
                rest = g + rng.integers(-2, 3) + np.clip(np.cumsum(rng.integers(-1, 2, 16)), -1, 1)
                cols.append(np.concatenate([move, rest]))
            tk = np.stack(cols, 1).astype(float)
            t = np.arange(len(tk), dtype=np.int64) * 5_000_000
            t_exp = int(t[-4])
            hist = TickHistory(t, tk)
            eff = hist.effective(t_exp, approach, (not preloaded[0], not preloaded[1]))
            pt, tt = tk[-1]
        th_p = model.pan.ticks_to_rad(eff[0]) - approach[0] * backlash_rad[0] / 2
        th_t = model.tilt.ticks_to_rad(eff[1]) - approach[1] * backlash_rad[1] / 2
        T_cam_pat = np.linalg.inv(model.T_gimbal_cam(th_p, th_t)) @ T_gimbal_pat
        ids, corners = observe(cam, T_cam_pat, geo, noise_px, rng)
        views.append(PatternView(pt, tt, ids, corners, sweep, geo.name, approach, t_exp, hist))

    dirs = (1, -1) if both_directions else (1,)
    for d in dirs:
        for a in np.radians(np.linspace(*pan_deg, n_stops))[:: d]:
            shoot(a, 0.0, "pan", (d, 1))
        for a in np.radians(np.linspace(*tilt_deg, n_stops))[:: d]:
            shoot(0.0, a, "tilt", (1, d))
    if grid:
        for a in np.radians(np.linspace(pan_deg[0] * 0.6, pan_deg[1] * 0.6, grid)):
            for b in np.radians(np.linspace(tilt_deg[0] * 0.6, tilt_deg[1] * 0.6, grid)):
                shoot(a, b, "grid", (1, 1))
    return views


def cross_geometry(arm_m: float = 1.5, marker_m: float = 0.15, first_id: int = 200) -> PatternGeometry:
    """A 3D cross: markers along three perpendicular arms on vertical and horizontal faces (world frame)."""
    corners = {}
    k = first_id
    s = marker_m / 2
    for d in np.linspace(-arm_m, arm_m, 9):
        # horizontal arm along x, markers on the face towards -y (vertical plane y = 0)
        corners[k] = np.array([[d - s, 0, 0.3 + s], [d + s, 0, 0.3 + s], [d + s, 0, 0.3 - s], [d - s, 0, 0.3 - s]])
        k += 1
        # arm along y on the floor plane z = 0
        corners[k] = np.array([[-s, d + s, 0], [s, d + s, 0], [s, d - s, 0], [-s, d - s, 0]])
        k += 1
        # vertical arm: plane x = 0.2, markers up the z direction
        z = 0.3 + 0.5 * (d + arm_m)
        corners[k] = np.array([[0.2, -s, z + s], [0.2, s, z + s], [0.2, s, z - s], [0.2, -s, z - s]])
        k += 1
    return PatternGeometry("cross", corners)


def gimbal_in_world(position, yaw_deg: float, **kw) -> GimbalModel:
    """True gimbal placed in the world, base z up, base y towards the world origin (roughly)."""
    from vision.transforms import exp_so3 as _e

    R = _e(np.radians([0.3, -0.2, 0])) @ _e([0, 0, np.radians(yaw_deg)])
    return true_gimbal(T_world_gimbal=make_T(R, position), **kw)


def aim_ticks(model: GimbalModel, p_world) -> tuple[int, int]:
    """Encoder readings that point the camera roughly at a world point (small-angle inverse)."""
    from scipy.optimize import least_squares

    def f(th):
        T = model.T_world_cam(th[0], th[1])
        pc = np.linalg.inv(T) @ np.append(p_world, 1.0)
        return pc[:2] / pc[2]

    th = least_squares(f, [0.0, 0.0]).x
    return int(model.pan.rad_to_ticks(th[0])), int(model.tilt.rad_to_ticks(th[1]))


def cross_views(cam, model, geo, targets, noise_px=0.2, rng=None):
    from calibration.extrinsics import CrossView

    rng = np.random.default_rng(0) if rng is None else rng
    views = []
    for p in targets:
        tp, tt = aim_ticks(model, np.asarray(p, float))
        th = model.angles_from_ticks(tp, tt)
        T_cam_world = np.linalg.inv(model.T_world_cam(*th))
        ids, corners = observe(cam, T_cam_world, geo, noise_px, rng)
        views.append(CrossView(tp, tt, ids, corners))
    return views


def crane_points(T_world_crane, *, n=60, noise_m=0.001, rng=None, boom_deg=77.0, pivot_r=-0.2402,
                 pivot_h=2.6, arm=4.0721, off_deg=77.146):
    rng = np.random.default_rng(0) if rng is None else rng
    b = np.radians(boom_deg)
    r = pivot_r + arm * np.cos(b - np.radians(off_deg))
    h = pivot_h + arm * np.sin(b - np.radians(off_deg))
    s = np.radians(np.linspace(-60, 60, n))
    slew = np.stack([r * np.cos(s), r * np.sin(s), np.full(n, h)], 1)
    bb = np.radians(np.linspace(45, 125, n)) - np.radians(off_deg)
    lift = np.stack([pivot_r + arm * np.cos(bb), np.zeros(n), pivot_h + arm * np.sin(bb)], 1)
    tr = lambda p: p @ T_world_crane[:3, :3].T + T_world_crane[:3, 3]  # noqa: E731
    return tr(slew) + rng.normal(0, noise_m, slew.shape), tr(lift) + rng.normal(0, noise_m, lift.shape)


def board_views(cam: CameraModel, n: int = 12, noise_px: float = 0.2, rng=None):
    """Chessboard-like views (11 x 8 inner corners, 60 mm) at varied tilts for the intrinsics."""
    from calibration.refine import BoardView
    from vision.transforms import look_at

    rng = np.random.default_rng(0) if rng is None else rng
    gx, gy = np.meshgrid(np.arange(11) * 0.06, np.arange(8) * 0.06)
    P = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1) - [0.3, 0.21, 0]
    out = []
    while len(out) < n:
        eye = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), -rng.uniform(1.1, 1.8)])
        T_board_cam = look_at(eye, rng.uniform(-0.25, 0.25, 3) * [1, 1, 0], up=(0, -1, 0))
        T_cam_board = np.linalg.inv(T_board_cam)
        pc = P @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
        uv = cam.project(pc)
        if not np.all(cam.in_image(uv, 5)):
            continue
        out.append(BoardView(P, uv + rng.normal(0, noise_px, uv.shape), T_cam_board))
    return out


def perturbed_camera(cam: CameraModel, df=0.004, dc=(3.0, -2.0), dk1=0.01) -> CameraModel:
    K = cam.K.copy()
    K[0, 0] *= 1 + df
    K[1, 1] *= 1 + df
    K[0, 2] += dc[0]
    K[1, 2] += dc[1]
    d = cam.dist.copy()
    d[0] += dk1
    return CameraModel(K, d, cam.image_size)
