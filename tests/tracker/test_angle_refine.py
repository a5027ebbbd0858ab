"""Per-frame refinement of the four gimbal angles from the tip board in both views (synthetic)."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "calibration"))
import calib_synth as cs  # noqa: E402

from tracker.angle_refine import (  # noqa: E402
    angle_prior_sigma_rad,
    pair_residuals_and_jacobian,
    refine_pair_angles,
)
from vision.transforms import exp_so3, invert_T, make_T  # noqa: E402


def _board_points(n=6, pitch=0.06, size=0.045):
    """Corners of an n x n grid of square markers (board frame, z = 0 plane), (4 n^2, 3)."""
    out = []
    for r in range(n):
        for c in range(n):
            x, y = c * pitch - n * pitch / 2, r * pitch - n * pitch / 2
            out += [[x, y, 0], [x + size, y, 0], [x + size, y + size, 0], [x, y + size, 0]]
    return np.array(out, float)


def _scene(seed, n_cams=2):
    rng = np.random.default_rng(seed)
    cam = cs.camera()
    g = {"cam0": cs.gimbal_in_world([-1.5, -6.0, 0.0], 0.0, servo_ids=(1, 2)),
         "cam1": cs.gimbal_in_world([1.5, -6.0, 0.0], 0.0, servo_ids=(3, 4)),
         "cam2": cs.gimbal_in_world([0.2, -6.5, 0.9], 0.0, servo_ids=(5, 6))}
    g = dict(list(g.items())[:n_cams])
    target = np.array([0.0, 0.0, 1.2])
    T_wb = make_T(exp_so3([np.pi / 2 + 0.2, 0.1, 0.0]), target)  # the board facing the cameras
    P = _board_points()
    true_th, enc_th, pts = {}, {}, {}
    for c, m in g.items():
        tp, tt = cs.aim_ticks(m, target)
        th = np.array(m.angles_from_ticks(tp, tt))
        true_th[c] = th
        enc_th[c] = th + np.radians(rng.normal(0, 0.05, 2))  # encoder + play error, ~0.05 deg
        T_cb = invert_T(m.T_world_cam(*th)) @ T_wb
        uv = cam.project(P @ T_cb[:3, :3].T + T_cb[:3, 3])
        assert np.all(cam.in_image(uv, 5))
        pts[c] = (P, uv + rng.normal(0, 0.3, uv.shape))
    return {c: cam for c in g}, g, true_th, enc_th, pts, T_wb


@pytest.mark.parametrize("solver", ["gauss-newton", "scipy"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refinement_recovers_the_relative_pose_of_the_two_cameras(seed, solver):
    """One rigid board fixes the two cameras' relative pose: the differential angle errors go
    (pan and tilt of one camera against the other); a common tilt of both cameras about their
    parallel tilt axes is a rigid motion of the whole scene, which no image shows: it stays
    with the prior (it moves the tip as the board's apparent height, by the same angle)."""
    cams, g, true_th, enc_th, pts, T_wb = _scene(seed)
    sig = {c: (np.radians(0.06), np.radians(0.06)) for c in g}
    start = make_T(exp_so3([0.002, -0.001, 0.0]) @ T_wb[:3, :3], T_wb[:3, 3] + [0.003, -0.002, 0.004])
    r = refine_pair_angles(cams, g, enc_th, pts, start, sigma_rad=sig, solver=solver)

    def differential(th):
        e = {c: np.subtract(th[c], true_th[c]) for c in g}
        return np.degrees(e["cam0"] - e["cam1"])

    before, after = differential(enc_th), differential(r.angles_rad)
    assert np.linalg.norm(after) < 0.25 * np.linalg.norm(before) + 0.003, (before, after)
    assert r.rms_px < 0.6 and r.n_points == 2 * len(pts["cam0"][0])
    for c in g:
        assert all(0 < s < np.radians(0.06) for s in r.sigma_rad[c])  # the images added information
    # the refined board pose: consistent with both views at the refined angles
    e_pos = np.linalg.norm(r.T_world_board[:3, 3] - T_wb[:3, 3])
    common_tilt = np.mean([r.angles_rad[c][1] - true_th[c][1] for c in g])
    assert e_pos < 6.5 * abs(common_tilt) + 0.002  # the residual is the unobservable common tilt


def test_prior_sigma_from_the_rig_file_models():
    m = cs.true_gimbal()
    base = angle_prior_sigma_rad(m.pan)
    m.pan.encoder_fourier_sigma_ticks = [[0.5, 0.5]]
    m.pan.backlash_sigma_rad = np.radians(0.01)
    with_encoder = angle_prior_sigma_rad(m.pan)
    assert with_encoder > base > np.radians(0.03)
    m.pan.gear_fourier_sigma_ticks = [0.5, 0.5]  # the gimbal gear's once-per-turn term, where calibrated
    assert angle_prior_sigma_rad(m.pan) > with_encoder


@pytest.mark.parametrize("solver", ["gauss-newton", "scipy"])
def test_refinement_with_a_moving_board_needs_the_motion_compensated_centres(solver):
    """The cameras exposed 12 ms apart while the board moved 0.4 m/s sideways: one board pose at
    the pair time fits both views only with each camera centre shifted by -v (t_c - t_pair)
    (as the triangulation's motion compensation); without, the angles absorb the motion."""
    cams, g, true_th, _enc, pts, T_wb = _scene(3)
    v = np.array([0.4, 0.0, 0.0])
    dt = {"cam0": -0.006, "cam1": 0.006}  # exposure minus pair time [s]
    P = pts["cam0"][0]
    rng = np.random.default_rng(5)
    for c, m in g.items():  # each camera sees the board where it was at its own exposure
        T_cb = invert_T(m.T_world_cam(*true_th[c])) @ make_T(T_wb[:3, :3], T_wb[:3, 3] + v * dt[c])
        pts[c] = (P, cams[c].project(P @ T_cb[:3, :3].T + T_cb[:3, 3]) + rng.normal(0, 0.1, (len(P), 2)))
    sig = {c: (np.radians(0.06), np.radians(0.06)) for c in g}
    shift = {c: -v * dt[c] for c in g}

    def err_deg(r):  # the observable part: one camera's angles against the other's
        e = {c: np.subtract(r.angles_rad[c], true_th[c]) for c in g}
        return float(np.linalg.norm(np.degrees(e["cam0"] - e["cam1"])))

    with_shift = refine_pair_angles(cams, g, true_th, pts, T_wb, sigma_rad=sig, shift_m=shift, solver=solver)
    without = refine_pair_angles(cams, g, true_th, pts, T_wb, sigma_rad=sig, solver=solver)
    assert err_deg(with_shift) < 0.01 and with_shift.rms_px < 0.3  # measured 0.004 deg
    assert err_deg(without) > 4 * err_deg(with_shift)  # measured 0.042 deg: the motion went into the angles


def test_analytic_jacobian_matches_central_differences():
    """The live solver's Jacobian (OpenCV's projection derivative through the gimbal's screw axes
    and the board's left increment) against central differences of its own residuals, with a
    full 12-coefficient lens and shifted (motion-compensated) camera centres."""
    cams, g, _true, enc_th, pts, T_wb = _scene(4)
    for cam in cams.values():
        cam.dist = np.array([-0.08, 0.03, 4e-4, -6e-4, 0.01, 1e-3, 2e-3, 3e-3, 1e-3, -1e-3, 5e-4, 2e-4])
    order = list(g)
    th = np.array([enc_th[c] for c in order]).ravel()
    shift = {"cam0": np.array([0.003, -0.001, 0.002]), "cam1": np.array([-0.002, 0.0, 0.001])}

    def resid(d):
        T = make_T(exp_so3(d[4:7]) @ T_wb[:3, :3], T_wb[:3, 3] + d[7:10])
        return pair_residuals_and_jacobian(cams, g, order, th + d[:4], pts, T, shift)[0]

    r, J = pair_residuals_and_jacobian(cams, g, order, th, pts, T_wb, shift)
    assert J.shape == (len(r), 10) and np.all(np.isfinite(r))
    h = 1e-6
    J_num = np.column_stack([(resid(h * e) - resid(-h * e)) / (2 * h) for e in np.eye(10)])
    assert np.all(np.abs(J_num).max(axis=0) > 1.0)  # every unknown moves the image
    assert np.abs(J - J_num).max() < 1e-5 * np.abs(J_num).max(), np.abs(J - J_num).max()


def test_live_solver_agrees_with_the_scipy_reference():
    """Both solvers minimise the same MAP problem: the same angles to a small fraction of the
    posterior sigma, the same residual and sigmas (the reference's soft-L1 loss also bends the
    prior terms; the live one keeps the prior Gaussian: the two optima differ by that little)."""
    cams, g, _true, enc_th, pts, T_wb = _scene(1)
    sig = {c: (np.radians(0.06), np.radians(0.06)) for c in g}
    fast = refine_pair_angles(cams, g, enc_th, pts, T_wb, sigma_rad=sig)
    ref = refine_pair_angles(cams, g, enc_th, pts, T_wb, sigma_rad=sig, solver="scipy", max_nfev=200)
    for c in g:
        d = np.subtract(fast.angles_rad[c], ref.angles_rad[c])
        assert np.all(np.abs(d) < 0.3 * np.asarray(fast.sigma_rad[c])), (c, np.degrees(d))
        assert np.allclose(fast.sigma_rad[c], ref.sigma_rad[c], rtol=0.1)
    assert abs(fast.rms_px - ref.rms_px) < 0.01
    with pytest.raises(ValueError, match="solver"):
        refine_pair_angles(cams, g, enc_th, pts, T_wb, sigma_rad=sig, solver="newton")


def _balanced_gimbal(m, target, lever_m=0.05):
    """``m`` with its camera centre straight above the tilt axis when aimed at ``target``: the
    preloaded tilt at its gravity balance angle there (returns the aimed angles)."""
    from vision.gimbal import rotation_about

    for _ in range(3):  # moving the centre moves the aim a little: iterate
        th = np.array(m.angles_from_ticks(*cs.aim_ticks(m, target)))
        up_base = m.T_world_gimbal[:3, :3].T @ [0.0, 0.0, 1.0]
        R_t = rotation_about(m.tilt.omega, th[1])
        c = m.M_gimbal_cam[:3, 3] - m.tilt.q_m
        along = (c @ m.tilt.omega) * m.tilt.omega
        up_perp = up_base - (up_base @ m.tilt.omega) * m.tilt.omega
        m.M_gimbal_cam[:3, 3] = m.tilt.q_m + along + R_t.T @ (lever_m * up_perp / np.linalg.norm(up_perp))
    return np.array(m.angles_from_ticks(*cs.aim_ticks(m, target)))


def test_balance_flank_alternative_only_near_the_balance_angle():
    from tracker.angle_refine import balance_flank_alternative
    from tracker.play import gravity_torque_sign

    m = cs.gimbal_in_world([-1.5, -6.0, 0.0], 0.0, servo_ids=(1, 2))
    th_bal = _balanced_gimbal(m, np.array([0.0, 0.0, 1.2]))[1]
    b = np.radians(0.2)
    assert balance_flank_alternative(m, th_bal, np.radians(5)) is None  # a free tilt: no preload
    m.tilt.gravity_flank, m.tilt.backlash_rad = 1, b
    up = np.array([0.0, 0.0, 1.0])
    assert gravity_torque_sign(m, th_bal - 0.01, up) != gravity_torque_sign(m, th_bal + 0.01, up)
    for d in (-np.radians(3), np.radians(3)):
        alt = balance_flank_alternative(m, th_bal + d, np.radians(5))
        assert alt is not None and abs(abs(alt - (th_bal + d)) - b) < 1e-12
    assert balance_flank_alternative(m, th_bal + np.radians(8), np.radians(5)) is None
    assert balance_flank_alternative(m, th_bal, 0.0) is None


def test_refinement_picks_the_flank_near_the_balance_angle():
    """cam0's preloaded tilt at its balance angle, its gear on the flank the play model did not
    choose (one backlash, 0.2 deg, off). The board in both views fixes the two tilts' difference
    either way, but not their common part: with the prior on the wrong flank the fit splits the
    error between the cameras (a common tilt of b/2 is left, a rigid turn of the whole scene,
    ~9 mm at 5 m); the two-flank fit keeps the flank whose prior agrees, and both tilts are right."""
    from tracker.angle_refine import balance_flank_alternative, refine_measurement
    from tracker.board import BoardModel

    rng = np.random.default_rng(7)
    cam = cs.camera()
    g = {"cam0": cs.gimbal_in_world([-1.5, -6.0, 0.0], 0.0, servo_ids=(1, 2)),
         "cam1": cs.gimbal_in_world([1.5, -6.0, 0.0], 0.0, servo_ids=(3, 4))}
    target = np.array([0.0, 0.0, 1.2])
    true_th = {"cam0": _balanced_gimbal(g["cam0"], target),
               "cam1": np.array(g["cam1"].angles_from_ticks(*cs.aim_ticks(g["cam1"], target)))}
    b = np.radians(0.2)
    g["cam0"].tilt.backlash_rad = b
    T_wb = make_T(exp_so3([np.pi / 2 + 0.2, 0.1, 0.0]), target)
    P = _board_points(n=2, pitch=0.08, size=0.06)  # four markers, about as few as the tip board's five
    board = BoardModel(ids=np.arange(len(P) // 4), corners_board_m=P.reshape(-1, 4, 3), tip_point_m=np.zeros(3),
                       tracked_id=0)
    markers = {}
    for c, m in g.items():
        T_cb = invert_T(m.T_world_cam(*true_th[c])) @ T_wb
        uv = cam.project(P @ T_cb[:3, :3].T + T_cb[:3, 3]) + rng.normal(0, 0.3, (len(P), 2))
        markers[c] = (board.ids, uv.reshape(-1, 4, 2))
    # the play model's angle: the other flank, the one whose alternative is the truth (the flank
    # the load holds at home, gravity_flank, is the physics's: the one that makes this consistent)
    th_t = true_th["cam0"][1]
    for flank in (1, -1):
        g["cam0"].tilt.gravity_flank = flank
        wrong = [t for t in (th_t - b, th_t + b) if abs(balance_flank_alternative(g["cam0"], t, np.radians(5)) - th_t) < 1e-12]
        if wrong:
            break
    wrong = wrong[0]
    angles = {"cam0": (true_th["cam0"][0], wrong), "cam1": tuple(true_th["cam1"])}
    kw = dict(pair_markers=markers, angles_rad=angles, cameras={c: cam for c in g}, gimbals=g, board=board,
              T_world_board0=T_wb)

    def tilt_err_deg(r):  # both cameras' tilt errors
        return np.degrees([r.angles_rad[c][1] - true_th[c][1] for c in ("cam0", "cam1")])

    two = refine_measurement(**kw, balance_band_rad=np.radians(5))
    one = refine_measurement(**kw, balance_band_rad=0.0)
    assert np.all(np.abs(tilt_err_deg(two)) < 0.02), tilt_err_deg(two)
    e_one = tilt_err_deg(one)
    assert abs(e_one[0] - e_one[1]) < 0.02  # the difference is right without it too
    assert abs(np.mean(e_one)) > 0.07, e_one  # the common part is not: ~ b/2 = 0.1 deg
    assert two.cost < one.cost


def test_residuals_equal_the_camera_models_projection():
    """The stacked residuals of both cameras (one projectPoints per camera, the poses from the
    gimbal's cached pose basis) against CameraModel.project of each corner at the gimbal pose,
    shifted centres included; a corner behind a camera gives NaN (no residual)."""
    cams, g, _true, enc_th, pts, T_wb = _scene(3)
    order = list(g)
    th = np.array([enc_th[c] for c in order]).ravel()
    shift = {"cam0": np.array([0.003, -0.001, 0.002]), "cam1": np.array([-0.002, 0.0, 0.001])}
    pts = dict(pts)
    P, uv = pts["cam1"]
    pts["cam1"] = (P[:-3], uv[:-3])  # the cameras see different numbers of corners
    r, J = pair_residuals_and_jacobian(cams, g, order, th, pts, T_wb, shift)
    ref = []
    for k, c in enumerate(order):
        T_wc = g[c].T_world_cam(th[2 * k], th[2 * k + 1]).copy()
        T_wc[:3, 3] += shift[c]
        T_cb = invert_T(T_wc) @ T_wb
        P, uv = pts[c]
        ref.append((cams[c].project(P @ T_cb[:3, :3].T + T_cb[:3, 3]) - uv).ravel())
    ref = np.concatenate(ref)
    assert r.shape == ref.shape and J.shape == (len(r), 10)
    assert np.abs(r - ref).max() < 1e-9
    # a board point behind cam0: its two residuals are NaN, the rest unchanged
    T_wc0 = g["cam0"].T_world_cam(th[0], th[1])
    behind = invert_T(T_wb) @ np.r_[T_wc0[:3, 3] - 0.5 * T_wc0[:3, 2] + shift["cam0"], 1.0]
    P0, uv0 = pts["cam0"]
    pts["cam0"] = (np.vstack([P0, behind[:3]]), np.vstack([uv0, [800.0, 600.0]]))
    r2, _ = pair_residuals_and_jacobian(cams, g, order, th, pts, T_wb, shift)
    n0 = 2 * len(P0)
    assert np.isnan(r2[n0:n0 + 2]).all() and np.isfinite(np.delete(r2, [n0, n0 + 1])).all()
    assert np.abs(np.delete(r2, [n0, n0 + 1]) - r).max() < 1e-12


def test_three_cameras_jacobian_and_both_solvers():
    """N gimbal cameras (issue 15's rigs): 2 N angles and the board; the analytic Jacobian
    against central differences and the live solver against the SciPy reference."""
    cams, g, true_th, enc_th, pts, T_wb = _scene(5, n_cams=3)
    order = list(g)
    th = np.array([enc_th[c] for c in order]).ravel()
    shift = {c: np.zeros(3) for c in order}
    na = 2 * len(order)

    def resid(d):
        T = make_T(exp_so3(d[na:na + 3]) @ T_wb[:3, :3], T_wb[:3, 3] + d[na + 3:])
        return pair_residuals_and_jacobian(cams, g, order, th + d[:na], pts, T, shift)[0]

    r, J = pair_residuals_and_jacobian(cams, g, order, th, pts, T_wb, shift)
    assert J.shape == (len(r), na + 6)
    h = 1e-6
    J_num = np.column_stack([(resid(h * e) - resid(-h * e)) / (2 * h) for e in np.eye(na + 6)])
    assert np.abs(J - J_num).max() < 1e-5 * np.abs(J_num).max()
    sig = {c: (np.radians(0.06), np.radians(0.06)) for c in g}
    fast = refine_pair_angles(cams, g, enc_th, pts, T_wb, sigma_rad=sig)
    ref = refine_pair_angles(cams, g, enc_th, pts, T_wb, sigma_rad=sig, solver="scipy", max_nfev=200)
    assert set(fast.angles_rad) == set(order) and fast.n_points == sum(len(pts[c][0]) for c in order)
    for c in g:
        d = np.subtract(fast.angles_rad[c], ref.angles_rad[c])
        assert np.all(np.abs(d) < 0.3 * np.asarray(fast.sigma_rad[c])), (c, np.degrees(d))
    # the third view adds information: the differential errors shrink as with two cameras
    e = {c: np.subtract(fast.angles_rad[c], true_th[c]) for c in g}
    e0 = {c: np.subtract(enc_th[c], true_th[c]) for c in g}
    after = np.linalg.norm([e["cam0"] - e["cam1"], e["cam2"] - e["cam1"]])
    before = np.linalg.norm([e0["cam0"] - e0["cam1"], e0["cam2"] - e0["cam1"]])
    assert after < 0.25 * before + np.radians(0.003), (np.degrees(before), np.degrees(after))
