"""Per-frame refinement of the four gimbal angles from the tip board seen in both views.

The encoders give each axis angle to within their residual periodic error, the unmodelled part
of the gear play and a tick; the board's many markers in both images constrain the two
cameras' poses relative to one rigid board much better than that. One small MAP problem per
stereo pair: unknowns the board pose ``T_world_board`` (6) and a correction ``δ`` of each of
the four axis angles; residuals every board corner's reprojection in both cameras (``σ_px``)
and the prior ``δ / σ_θ`` of each axis (encoder and play uncertainty: the rig file's sigmas).
A robust loss keeps a mismatched corner from pulling. The result is the refined angles with
their posterior standard deviations (Gauss-Newton covariance), and the board pose.

Pure computation, called from :func:`tracker.measure.measure_pair` when
``MeasureConfig.refine_angles`` is on (the default): a few iteratively reweighted Gauss-Newton
steps with an analytic Jacobian (:func:`pair_residuals_and_jacobian`), a few ms per pair; SciPy's
``least_squares`` with a numerical Jacobian is kept as the reference (``solver="scipy"``;
``python -m experiments.refine_bench`` times both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from vision.transforms import exp_so3, invert_T, make_T

_ZERO3 = np.zeros(3)  # rvec, tvec of points already in the camera frame
#: v @ _LEVI_CIVITA reshaped (3, 3) is the cross-product matrix [v]x (one matmul for many vectors)
_LEVI_CIVITA = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0],
                         [0, -1, 0, 1, 0, 0, 0, 0, 0]], float)


@dataclass
class RefinedAngles:
    angles_rad: dict  # {camera: (pan, tilt)} refined
    sigma_rad: dict  # {camera: (pan, tilt)} posterior standard deviations
    delta_rad: dict  # {camera: (pan, tilt)} refined minus encoder
    T_world_board: np.ndarray
    rms_px: float
    n_points: int
    cost: float = 0.0  # the MAP objective at the solution (robust image terms + prior), for comparing fits


def angle_prior_sigma_rad(axis, *, unmodelled_rad: float = np.radians(0.03)) -> float:
    """Prior standard deviation of one axis angle from its rig-file models [rad]: the encoder
    model's uncertainty, the tick quantisation (1/sqrt 12) and the servo's +-1 tick hunting, half
    the backlash's uncertainty (the flank offset is +-b/2), and ``unmodelled_rad`` for what no
    model holds (the gimbal gear's eccentricity, 0.01-0.04 deg; a flank change under load)."""
    # the horn's harmonics and, where the rig file has it, the gimbal gear's once-per-turn term
    enc = [float(v) for v in np.ravel(axis.encoder_fourier_sigma_ticks)]
    enc += [float(v) for v in np.ravel(getattr(axis, "gear_fourier_sigma_ticks", []))]
    enc_rad = math.sqrt(sum(v * v for v in enc)) * axis.rad_per_tick
    ticks = axis.rad_per_tick * math.sqrt(1 / 12 + 2 / 3)
    return math.sqrt(enc_rad**2 + ticks**2 + (axis.backlash_sigma_rad / 2) ** 2 + unmodelled_rad**2)


def refine_pair_angles(cameras: dict, gimbals: dict, angles_rad: dict, board_points: dict,
                       T_world_board0: np.ndarray, *, sigma_rad: dict, sigma_px: float = 0.3,
                       f_scale: float = 3.0, shift_m: dict | None = None, solver: str = "gauss-newton",
                       max_iter: int = 3, max_nfev: int = 30) -> RefinedAngles:
    """MAP correction of both gimbals' angles (module docstring).

    cameras / gimbals : {camera: CameraModel} / {camera: GimbalModel} (world base poses).
    angles_rad : {camera: (pan, tilt)} from the encoders (and the play model).
    board_points : {camera: (P_board_m (N, 3), uv_px (N, 2))} matched board corners.
    T_world_board0 : start of the board pose (the triangulated fit).
    sigma_rad : {camera: (σ_pan, σ_tilt)} prior standard deviations of the angles.
    shift_m : {camera: (3,)} added to each camera centre (the motion compensation of
        :func:`tracker.measure.motion_compensated`: one board pose at the pair time although the
        cameras exposed a few ms apart while the board moved); None: no shift.
    solver : "gauss-newton" (the live one: analytic Jacobian, iteratively reweighted
        Gauss-Newton, ``max_iter`` steps from the encoder angles) or "scipy" (SciPy's
        ``least_squares`` with a numerical Jacobian, ``max_nfev`` evaluations: the reference the
        fast one is benchmarked and tested against; ~100x slower).
    """
    cams = list(angles_rad)
    th0 = np.array([angles_rad[c] for c in cams], float).reshape(-1)
    sig = np.array([sigma_rad[c] for c in cams], float).reshape(-1)
    shift = {c: np.zeros(3) if shift_m is None or c not in shift_m else np.asarray(shift_m[c], float) for c in cams}
    if solver == "gauss-newton":
        x, T_wb, r_img, J, cost = _gauss_newton(cameras, gimbals, cams, th0, sig, board_points, T_world_board0, shift,
                                          sigma_px=sigma_px, f_scale=f_scale, max_iter=max_iter)
    elif solver == "scipy":
        x, T_wb, r_img, J, cost = _scipy_fit(cameras, gimbals, cams, th0, sig, board_points, T_world_board0, shift,
                                       sigma_px=sigma_px, f_scale=f_scale, max_nfev=max_nfev)
    else:
        raise ValueError(f"solver must be 'gauss-newton' or 'scipy', got {solver!r}")
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(J.T @ J)
    na = len(th0)
    sd = np.sqrt(np.maximum(np.diag(cov)[:na], 0.0))
    n_pts = sum(len(board_points[c][0]) for c in cams)
    ang = th0 + x[:na]
    return RefinedAngles(
        angles_rad={c: (float(ang[2 * k]), float(ang[2 * k + 1])) for k, c in enumerate(cams)},
        sigma_rad={c: (float(sd[2 * k]), float(sd[2 * k + 1])) for k, c in enumerate(cams)},
        delta_rad={c: (float(x[2 * k]), float(x[2 * k + 1])) for k, c in enumerate(cams)},
        T_world_board=T_wb, rms_px=float(np.sqrt(np.nanmean(r_img**2) * 2)), n_points=n_pts, cost=float(cost))


def _camera_pose(gimbal, pan_rad: float, tilt_rad: float, shift: np.ndarray):
    """The (shifted) camera pose and both axes in the world: (T_world_cam, ω (2, 3), q (2, 3))."""
    T_wc, om, q = gimbal.pose_and_axes(pan_rad, tilt_rad)
    T_wc[:3, 3] += shift
    return T_wc, om, q + shift


def pair_residuals_and_jacobian(cameras: dict, gimbals: dict, cams: list, th: np.ndarray, board_points: dict,
                                T_world_board: np.ndarray, shift: dict) -> tuple[np.ndarray, np.ndarray]:
    """Image residuals [px] (2 N,) of every board corner in every camera at the angles ``th``
    (pan, tilt per camera, in ``cams`` order) and the board pose, and their analytic Jacobian
    (2 N, 2 C + 6) with respect to the 2 C angles of C cameras and the board's left increment (rotation
    vector, then translation, world frame). The projection's Jacobian is OpenCV's
    (``projectPoints`` of the camera-frame points: its derivative by ``tvec``); the gimbal's is the
    screw axes' (a point moves by ω × (p - q) per radian about an axis through q).

    One ``projectPoints`` per camera into one preallocated Jacobian, cross products as matrix
    products, the board's columns for all cameras' rows at once (a few dozen corners per camera:
    the cost is the number of NumPy calls, not the arithmetic)."""
    R_b, t_b = T_world_board[:3, :3], T_world_board[:3, 3]
    ns = [len(board_points[c][0]) for c in cams]
    a = np.concatenate([board_points[c][0] for c in cams]) @ R_b.T  # board points rotated into the world
    p_w = a + t_b
    n = len(a)
    na = 2 * len(cams)
    J = np.zeros((n, 2, na + 6))
    e = np.empty((n, 2))
    z = np.empty(n)
    i = 0
    for k, c in enumerate(cams):
        j = i + ns[k]
        T_wc, om, q = _camera_pose(gimbals[c], th[2 * k], th[2 * k + 1], shift[c])
        R_wc = T_wc[:3, :3]
        pw = p_w[i:j]
        p_c = (pw - T_wc[:3, 3]) @ R_wc  # R_cw (p - t)
        cam = cameras[c]
        proj, J_cv = cv2.projectPoints(p_c, _ZERO3, _ZERO3, cam.K, cam.dist)
        G = (J_cv[:, 3:6] @ R_wc.T).reshape(-1, 2, 3)  # d uv / d p_world
        J[i:j, :, na + 3:] = G
        # this camera's pan and tilt: the camera turns, the points turn back by ω × (p - q)
        W = (om @ _LEVI_CIVITA).reshape(2, 3, 3)  # [ω]x of each axis
        V = pw @ W.transpose(0, 2, 1) - np.einsum("akm,am->ak", W, q)[:, None, :]  # (2 axes, n, 3)
        J[i:j, :, 2 * k:2 * k + 2] = -np.einsum("nim,anm->nia", G, V)
        e[i:j] = proj.reshape(-1, 2) - board_points[c][1]
        z[i:j] = p_c[:, 2]
        i = j
    # board increment: d p_w = w × a + dt, so d uv_i / dw = a × g_i for each row g_i of G
    S = (a @ _LEVI_CIVITA).reshape(n, 3, 3)  # [a]x per row
    J[:, :, na:na + 3] = np.matmul(J[:, :, na + 3:], S.transpose(0, 2, 1))  # g^T [a]x^T = (a × g)^T
    e[z <= 0] = np.nan  # behind the camera: no residual (weight 0)
    return e.ravel(), J.reshape(2 * n, na + 6)


def _gauss_newton(cameras, gimbals, cams, th0, sig, board_points, T_wb0, shift, *, sigma_px, f_scale, max_iter):
    """Iteratively reweighted Gauss-Newton on the MAP problem (the soft-L1 loss of the image
    residuals as IRLS weights, as SciPy's; the angle prior Gaussian). Returns (x, T_world_board,
    image residuals [px], the weighted Jacobian whose J^T J is the information at the solution)."""
    na = len(th0)
    prior = np.zeros((na, na + 6))
    prior[:, :na] = np.diag(1.0 / sig)

    def system(x, T_wb):
        r, J = pair_residuals_and_jacobian(cameras, gimbals, cams, th0 + x, board_points, T_wb, shift)
        n = len(r)
        fin = np.isfinite(r)
        z = np.where(fin, r, 0.0) / sigma_px
        w = np.where(fin, (1.0 + (z / f_scale) ** 2) ** -0.25, 0.0)  # sqrt of soft-L1's rho'
        Jw, rw = np.empty((n + na, na + 6)), np.empty(n + na)
        np.multiply(J, (w / sigma_px)[:, None], out=Jw[:n])
        Jw[n:] = prior
        np.multiply(z, w, out=rw[:n])
        rw[n:] = x / sig
        return r, Jw, rw

    x = np.zeros(na)
    T_wb = np.array(T_wb0, float)
    for _ in range(max_iter):
        _r, Jw, rw = system(x, T_wb)
        scale = 1.0 / np.linalg.norm(Jw, axis=0)  # columns in rad, rad and m: equilibrate the normal equations
        Js = Jw * scale
        step = np.linalg.solve(Js.T @ Js, -(Js.T @ rw)) * scale
        x = x + step[:na]
        T_wb = make_T(cv2.Rodrigues(step[na:na + 3])[0] @ T_wb[:3, :3], T_wb[:3, 3] + step[na + 3:])
        if np.all(np.abs(step[:na]) < 1e-3 * sig) and np.linalg.norm(step[na:]) < 1e-7:
            break
    r, Jw, _rw = system(x, T_wb)
    z = np.where(np.isfinite(r), r, 0.0) / sigma_px
    cost = float(np.sum(f_scale**2 * (np.sqrt(1.0 + (z / f_scale) ** 2) - 1.0)) + 0.5 * np.sum((x / sig) ** 2))
    return x, T_wb, r, Jw, cost


def _scipy_fit(cameras, gimbals, cams, th0, sig, board_points, T_wb0, shift, *, sigma_px, f_scale, max_nfev):
    """The reference solver: SciPy's robust least squares, numerical Jacobian."""
    R0, t0 = T_wb0[:3, :3], T_wb0[:3, 3]
    na = len(th0)

    def board(x):
        return make_T(exp_so3(x[na:na + 3]) @ R0, t0 + x[na + 3:])

    def resid(x):
        T_wb = board(x)
        out = []
        for k, c in enumerate(cams):
            T_wc = gimbals[c].T_world_cam(th0[2 * k] + x[2 * k], th0[2 * k + 1] + x[2 * k + 1]).copy()
            T_wc[:3, 3] += shift[c]
            T_cb = invert_T(T_wc) @ T_wb
            P, uv = board_points[c]
            out.append(((cameras[c].project(P @ T_cb[:3, :3].T + T_cb[:3, 3]) - uv) / sigma_px).ravel())
        out.append(x[:na] / sig)
        return np.nan_to_num(np.concatenate(out), nan=1e3)

    res = least_squares(resid, np.zeros(na + 6), loss="soft_l1", f_scale=f_scale, max_nfev=max_nfev,
                        x_scale=np.r_[sig, [1e-3] * 3, [1e-3] * 3])
    n2 = len(res.fun) - na
    return res.x[:na], board(res.x), res.fun[:n2] * sigma_px, res.jac, res.cost


def balance_flank_alternative(gimbal, tilt_rad: float, band_rad: float,
                              up_world: np.ndarray = (0.0, 0.0, 1.0)) -> float | None:
    """The tilt angle on the other flank [rad] when ``tilt_rad`` lies within ``band_rad`` of a
    preloaded tilt's gravity balance angle, else None.

    There gravity's torque is too small to hold the gear against the axis's own acceleration
    (the servo's profile accelerates and brakes within every 33 ms goal: up to ~10 rad/s² at the
    output on the virtual rig, against gravity's ~120 rad/s² per radian from the balance, so
    +-5 deg), and the gear sits on either flank, one backlash apart: the play model's choice
    (:meth:`tracker.play.PlayModel.output_rad`: the home flank unless gravity's torque has the
    other sign) or the other one. Needs the axis's backlash in the rig file."""
    from tracker.play import gravity_torque_coefficients, gravity_torque_sign

    t = gimbal.tilt
    if not getattr(t, "gravity_flank", 0) or t.backlash_rad <= 0 or band_rad <= 0:
        return None
    ab = gravity_torque_coefficients(gimbal, up_world)
    if gravity_torque_sign(gimbal, tilt_rad - band_rad, up_world, ab) == gravity_torque_sign(gimbal, tilt_rad + band_rad, up_world, ab):
        return None
    home = gravity_torque_sign(gimbal, 0.0, up_world, ab)
    jump = t.sign * t.gravity_flank * t.backlash_rad
    # the play model chose the home flank (the encoder angle) where gravity's sign is home's
    return tilt_rad + jump if gravity_torque_sign(gimbal, tilt_rad, up_world, ab) in (0, home) else tilt_rad - jump


def refine_measurement(pair_markers: dict, angles_rad: dict, cameras: dict, gimbals: dict, board,
                       T_world_board0: np.ndarray, *, min_markers: int = 4, sigma_px: float = 0.3,
                       shift_m: dict | None = None, solver: str = "gauss-newton", balance_band_rad: float = 0.0):
    """The measure hook: matched board corners of both cameras -> :class:`RefinedAngles`, or
    None when a camera sees fewer than ``min_markers`` board markers. A preloaded tilt within
    ``balance_band_rad`` of its balance angle (:func:`balance_flank_alternative`) is fitted on
    both flanks, the prior centred on each, and the fit with the lower MAP cost is kept (the
    images decide the flank; the two flanks equally likely there)."""
    pts = {}
    for c in angles_rad:
        ids, corners = pair_markers[c]
        on = board.on_board(ids)
        if on.sum() < min_markers:
            return None
        pts[c] = (board.corners_of(ids[on]).reshape(-1, 3), np.asarray(corners, float)[on].reshape(-1, 2))
    sig = {c: (angle_prior_sigma_rad(gimbals[c].pan), angle_prior_sigma_rad(gimbals[c].tilt)) for c in angles_rad}
    starts = [dict(angles_rad)]
    for c, (pan, tilt) in angles_rad.items():
        alt = balance_flank_alternative(gimbals[c], tilt, balance_band_rad)
        if alt is not None:
            starts += [{**s, c: (pan, alt)} for s in starts]
    fits = [refine_pair_angles(cameras, gimbals, s, pts, T_world_board0, sigma_rad=sig, sigma_px=sigma_px,
                               shift_m=shift_m, solver=solver) for s in starts]
    return min(fits, key=lambda r: r.cost)


def remeasure(pair, T_world_cam: dict, tri, pose, *, cameras: dict, gimbals: dict, board, config, corners=None):
    """The hook of :func:`tracker.measure.measure_pair`: refine the angles of a pair with a board
    fit, then triangulate and fit again at the refined camera poses. Returns (T_world_cam, tri,
    pose), unchanged when the refinement has too few markers or does not converge. ``corners``:
    the pair's :class:`tracker.estimation.StereoCorners` if the first triangulation made them."""
    from tracker.board import fit_board
    from tracker.measure import motion_compensated, triangulate_views

    cams = [c for c in cameras if c in T_world_cam]  # the views with a pose (fresh encoders)
    shift = None
    if config.motion_compensation and pair.velocity_m_s is not None:
        shift = {c: -np.asarray(pair.velocity_m_s, float) * ((pair.t_exposure_ns[c] - pair.t_pair_ns) * 1e-9) for c in cams}
    try:
        r = refine_measurement(pair.markers, {c: tuple(pair.angles_rad[c]) for c in cams}, cameras, gimbals, board,
                               pose.T_world_board, shift_m=shift, balance_band_rad=config.balance_band_rad)
    except (ValueError, np.linalg.LinAlgError):
        return T_world_cam, tri, pose
    if r is None:
        return T_world_cam, tri, pose
    T_new = {c: gimbals[c].T_world_cam(*r.angles_rad[c]) for c in cams}
    T_tri = T_new
    if config.motion_compensation and pair.velocity_m_s is not None:
        T_tri = motion_compensated(T_new, pair.t_exposure_ns, pair.t_pair_ns, pair.velocity_m_s)
    tri2 = triangulate_views(cameras, T_tri, pair.markers, cams, config.method, corners=corners)
    pose2 = fit_board(board, tri2) if len(tri2) else None
    if pose2 is None or pose2.rms_m > config.max_fit_rms_m:
        return T_world_cam, tri, pose
    return T_new, tri2, pose2
