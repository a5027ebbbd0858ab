"""Recovered-versus-true comparison of calibrated rigs (for ``--sim`` runs and tests only).

Gimbal models with different base frames or home conventions describe the same physics, so
they are compared through quantities that do not depend on those choices: the axis lines in
the camera frame at the same encoder readings, the camera poses in the world at the same
encoder readings, and the crane frame applied to points of the crane's working volume.
"""

from __future__ import annotations

import numpy as np

from vision.gimbal import GimbalModel
from vision.transforms import adjoint, exp_se3, invert_T, log_so3


def _line_in_cam(model: GimbalModel, pan_ticks: float, tilt_ticks: float, which: str):
    th_p, th_t = model.angles_from_ticks(pan_ticks, tilt_ticks)
    T_gc = model.T_gimbal_cam(th_p, th_t)
    S = model.pan.screw if which == "pan" else adjoint(exp_se3(model.pan.screw * th_p)) @ model.tilt.screw
    S_cam = adjoint(invert_T(T_gc)) @ S
    w = S_cam[:3] / np.linalg.norm(S_cam[:3])
    q = np.cross(w, S_cam[3:])  # point of the line closest to the camera centre
    # orient the direction by the motion of increasing ticks
    sign = (model.pan if which == "pan" else model.tilt).sign
    return w * sign, q


def axis_errors(est: GimbalModel, true: GimbalModel, ticks: np.ndarray) -> dict:
    """Axis direction [deg] and point [mm] errors, in the camera frame, at encoder readings ``ticks`` (K, 2).

    The point error is the distance from the true axis point nearest the camera centre to the
    estimated line.
    """
    out = {"pan_direction_deg": 0.0, "tilt_direction_deg": 0.0, "pan_point_mm": 0.0, "tilt_point_mm": 0.0}
    for tp, tt in np.atleast_2d(ticks):
        for which in ("pan", "tilt"):
            we, qe = _line_in_cam(est, tp, tt, which)
            wt, qt = _line_in_cam(true, tp, tt, which)
            ang = np.degrees(np.arccos(np.clip(we @ wt, -1, 1)))
            d = qt - qe
            dist = np.linalg.norm(d - we * (we @ d)) * 1e3
            out[f"{which}_direction_deg"] = max(out[f"{which}_direction_deg"], float(ang))
            out[f"{which}_point_mm"] = max(out[f"{which}_point_mm"], float(dist))
    return out


def camera_pose_errors(est: GimbalModel, true: GimbalModel, ticks: np.ndarray, *, world: bool = True) -> dict:
    """Camera centre [mm] and orientation [deg] errors at the same encoder readings (max over ``ticks``).

    With ``world`` the poses are ``T_world_cam`` (includes the base pose); otherwise the
    motion relative to the first reading (independent of base frame and world).
    Also splits the orientation error into components about the tilt and pan axes (the
    physically meaningful encoder zero errors).
    """
    ticks = np.atleast_2d(ticks)

    def poses(m: GimbalModel):
        th = np.array([m.angles_from_ticks(*t) for t in ticks])
        T = m.T_world_cam(th[:, 0], th[:, 1]) if world else m.T_gimbal_cam(th[:, 0], th[:, 1])
        if not world:
            T = invert_T(T[0]) @ T
        return T

    Te, Tt = poses(est), poses(true)
    pos = np.linalg.norm(Te[:, :3, 3] - Tt[:, :3, 3], axis=1) * 1e3
    rv = log_so3(np.einsum("kji,kjl->kil", Te[:, :3, :3], Tt[:, :3, :3]))  # R_est^T R_true, camera frame
    rot = np.degrees(np.linalg.norm(rv, axis=1))
    zt, zp = [], []
    for k, (tp, tt) in enumerate(ticks):
        wt, _ = _line_in_cam(true, tp, tt, "tilt")
        wp, _ = _line_in_cam(true, tp, tt, "pan")
        zt.append(rv[k] @ wt)
        zp.append(rv[k] @ wp)
    return {
        "position_mm": float(pos.max()),
        "rotation_deg": float(rot.max()),
        "pan_zero_deg": float(np.degrees(np.abs(np.mean(zp)))),
        "tilt_zero_deg": float(np.degrees(np.abs(np.mean(zt)))),
    }


def crane_frame_error_mm(T_est: np.ndarray, T_true: np.ndarray, radius_m: float = 4.0) -> float:
    """Largest displacement [mm] of points of the crane's working volume mapped by the two frames."""
    g = np.array([[x, y, z] for x in (-radius_m, 0, radius_m) for y in (-radius_m, 0, radius_m) for z in (0.0, 2.0)])
    pe = g @ T_est[:3, :3].T + T_est[:3, 3]
    pt = g @ T_true[:3, :3].T + T_true[:3, 3]
    return float(np.linalg.norm(pe - pt, axis=1).max() * 1e3)


def ray_errors(est: GimbalModel, est_cam, true: GimbalModel, true_cam, ticks: np.ndarray) -> dict:
    """Pointing error [deg]: angle between the world rays of the same pixels at the same readings.

    Each rig with its own intrinsics: this is what triangulation uses. Orientation of the
    camera frame alone trades against the principal point (a yaw of δ and a cx shift of
    fx·δ give the same rays), so this is the physically meaningful rotation error.
    Pixels: the image centre and 9 points over 80 % of the image.
    """
    w, h = true_cam.image_size
    uv = np.array([[w * a, h * b] for a in (0.1, 0.5, 0.9) for b in (0.1, 0.5, 0.9)])
    worst = 0.0
    for tp, tt in np.atleast_2d(ticks):
        Te = est.T_world_cam(*est.angles_from_ticks(tp, tt))
        Tt = true.T_world_cam(*true.angles_from_ticks(tp, tt))
        re = est_cam.unproject(uv) @ Te[:3, :3].T
        rt = true_cam.unproject(uv) @ Tt[:3, :3].T
        ang = np.degrees(np.arccos(np.clip(np.sum(re * rt, 1), -1, 1)))
        worst = max(worst, float(ang.max()))
    return {"ray_deg": worst}


def true_periodic_error_ticks(servo_truth: dict, offset_ticks: float, n_max: int = 2) -> list[list[float]]:
    """The simulator's once-per-horn-turn error as ``AxisModel.encoder_fourier_ticks`` (scoring only).

    ``servo_truth``: one servo of ``VirtualRig.imperfections_truth()``; ``offset_ticks``: Present
    Position minus the physical motor position. The encoder's harmonics (reading minus horn) and
    the pinion's eccentricity (output ahead of the horn: it enters with the opposite sign) are
    both periodic in the horn angle; the model of the reading sees their sum.
    """
    ratio = float(servo_truth["gear_ratio"])
    rpt = 2 * np.pi / (4096 * ratio)
    terms = [(h["n"], h["amplitude_ticks"], h["phase_rad"]) for h in servo_truth.get("encoder_harmonics", [])]
    terms += [(1, -e["amplitude_rad"] / rpt, e["phase_rad"]) for e in servo_truth.get("eccentricity", [])
              if abs(e["cycles_per_output_turn"] - ratio) < 1e-9]
    out = np.zeros((n_max, 2))
    w_off = 2 * np.pi * offset_ticks / 4096
    for n, a, ph in terms:
        if 1 <= n <= n_max:  # A sin(n (w_p - w_off) + ph) = c cos(n w_p) + s sin(n w_p)
            out[n - 1] += (a * np.sin(ph - n * w_off), a * np.cos(ph - n * w_off))
    return out.tolist()


def true_gear_error_ticks(servo_truth: dict, offset_ticks: float) -> list[float]:
    """The simulator's gimbal-gear eccentricity (once per output turn) as ``AxisModel.gear_fourier_ticks``
    (scoring only); ``[]`` when it has none. The output runs ahead of the horn by it: it enters
    the reading's model with the opposite sign, as the pinion's does."""
    ratio = float(servo_truth["gear_ratio"])
    rpt = 2 * np.pi / (4096 * ratio)
    out = np.zeros(2)
    w_off = 2 * np.pi * offset_ticks / (4096 * ratio)
    terms = [e for e in servo_truth.get("eccentricity", []) if abs(e["cycles_per_output_turn"] - 1.0) < 1e-9]
    for e in terms:
        a, ph = -e["amplitude_rad"] / rpt, e["phase_rad"]
        out += (a * np.sin(ph - w_off), a * np.cos(ph - w_off))
    return out.tolist() if terms else []


def error_model_errors(rig, truth, imperfections: dict, *, span_deg=(25.0, 20.0)) -> dict:
    """Backlash and periodic-error recovery (``backlash_error_deg``, ``encoder_error_residual_deg``).

    ``truth`` must carry the true periodic error (:func:`true_periodic_error_ticks`) and the gear's
    eccentricity (:func:`true_gear_error_ticks`). A free axis's backlash is compared with the
    truth (``backlash_error_deg``); a preloaded one (gravity) has no play at rest, and its rig file
    gives its dead band only when the calibration saw the flank change (``gravity_balance``):
    that is ``preloaded_backlash_error_deg`` (None when no preloaded axis has one). The periodic
    error is compared over the calibrated span around home, its constant removed (that is the
    zero's): ``encoder_error_residual_deg`` the horn's terms (encoder and pinion, as before the
    gear model), ``encoder_gear_error_residual_deg`` with the gimbal gear's eccentricity too.
    """
    import dataclasses

    per_axis, back_err, pre_err, enc_res, all_res = {}, [], [], [], []

    def resid(a, t, ticks):
        d = (a.encoder_error_ticks(ticks) - t.encoder_error_ticks(ticks)) * t.rad_per_tick
        return float(np.degrees(np.sqrt(np.mean((d - d.mean()) ** 2))))

    for name, g in rig.gimbals.items():
        tg = truth.gimbals[name]
        for nm, span in (("pan", span_deg[0]), ("tilt", span_deg[1])):
            a, t = getattr(g, nm), getattr(tg, nm)
            st = imperfections["servos"][str(t.servo_id)]
            preloaded = bool(st.get("gravity_preload"))
            ticks = t.zero_ticks + np.linspace(-span, span, 201) / np.degrees(t.rad_per_tick)
            res = resid(dataclasses.replace(a, gear_fourier_ticks=[]), dataclasses.replace(t, gear_fourier_ticks=[]), ticks)
            res_all = resid(a, t, ticks)
            enc_res.append(res)
            all_res.append(res_all)
            true_b = float(np.degrees(st["backlash_rad"]))
            row = {"backlash_deg": float(np.degrees(a.backlash_rad)), "backlash_sigma_deg": float(np.degrees(a.backlash_sigma_rad)),
                   "true_backlash_deg": true_b, "preloaded_true": preloaded, "gravity_flank": a.gravity_flank,
                   "encoder_residual_deg": res, "encoder_gear_residual_deg": res_all,
                   "gear_model": bool(a.gear_fourier_ticks),
                   "encoder_uncorrected_deg": float(np.degrees(np.std(t.encoder_error_ticks(ticks)) * t.rad_per_tick))}
            if not preloaded:
                row["backlash_error_deg"] = abs(row["backlash_deg"] - true_b)
                back_err.append(row["backlash_error_deg"])
            elif a.backlash_rad > 0:
                row["backlash_error_deg"] = abs(row["backlash_deg"] - true_b)
                pre_err.append(row["backlash_error_deg"])
            per_axis[f"{name}.{nm}"] = row
    return {"backlash_error_deg": max(back_err) if back_err else None,
            "preloaded_backlash_error_deg": max(pre_err) if pre_err else None,
            "encoder_error_residual_deg": max(enc_res), "encoder_gear_error_residual_deg": max(all_res),
            "error_models": per_axis}
