"""The dead band of a gravity-loaded (preloaded) tilt, from step-2 views on both sides of its balance angle.

A preloaded tilt rests on the flank gravity pushes it on whatever the approach, so the two
approach directions show no offset (:func:`calibration.axes.classify_play`). Where gravity's
torque about the axis changes sign (the camera's centre of mass passing over the axis, the
"balance angle") the load moves to the other flank: past it the output is one dead band away
from the reading's angle. A tilt sweep that crosses the balance angle shows that as a step in the
camera's rotation against the reading; its size is the dead band the live loop's
``gravity_balance`` model adds past the balance angle.

The step's place comes from the data (no gravity direction is known in step 2): the camera's
rotation about the tilt axis (PnP of every tilt-sweep view, relative to the first view of the same
board; a constant per board) is regressed on the reading with the periodic error of the horn
(two harmonics) and a step at each candidate place; the place with the smallest scatter wins.
Views within ``band_deg`` of it (where the hunting's accelerations beat gravity's small torque
and the flank chatters) are left out of step 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.gimbal import TICKS_PER_MOTOR_TURN
from vision.transforms import log_so3


@dataclass(frozen=True)
class FlankChange:
    """Where the tilt's loaded flank changes: the reading [ticks], which side home is on, and the fit."""

    ticks: float
    home_below: bool  # home (the start) at readings below ``ticks``
    step_rad: float  # rotation step at the change (signed, against increasing readings)
    sigma_rad: float
    rms_rad: float  # scatter with the step
    rms_without_rad: float  # scatter of the best fit without a step


def _design(x_ticks: np.ndarray, boards: np.ndarray) -> np.ndarray:
    names = sorted(set(boards))
    cols = [(boards == b).astype(float) for b in names]
    xs = (x_ticks - x_ticks.mean()) / max(np.ptp(x_ticks), 1.0)
    w = 2 * np.pi * x_ticks / TICKS_PER_MOTOR_TURN
    cols += [xs] + [f(n * w) for n in (1, 2) for f in (np.cos, np.sin)]
    return np.stack(cols, 1)


def find_flank_change(angles_rad: np.ndarray, ticks: np.ndarray, boards: np.ndarray, home_ticks: float, *,
                      ticks_per_deg: float, band_deg: float = 1.5, min_side: int = 4,
                      n_sigma: float = 5.0) -> FlankChange | None:
    """The flank change of a preloaded axis along one sweep, or None when the data show none.

    ``angles_rad`` (K,) rotation of each view about the axis relative to a reference view of its
    board, ``ticks`` (K,) its readings, ``boards`` (K,) which board. A change is accepted when the
    step is ``n_sigma`` times its uncertainty and at least ``min_side`` views lie beyond the band
    on each side.
    """
    ang = np.asarray(angles_rad, float)
    x = np.asarray(ticks, float)
    b = np.asarray(boards)
    if len(x) < 2 * min_side + 8:
        return None
    A0 = _design(x, b)
    r0 = ang - A0 @ np.linalg.lstsq(A0, ang, rcond=None)[0]
    rms0 = float(np.sqrt(np.sum(r0**2) / max(len(ang) - A0.shape[1], 1)))
    band = band_deg * ticks_per_deg
    xs = np.sort(np.unique(x))
    best = None
    for c in 0.5 * (xs[1:] + xs[:-1]):
        keep = np.abs(x - c) > band
        if np.sum(keep & (x < c)) < min_side or np.sum(keep & (x > c)) < min_side:
            continue
        A = np.column_stack([_design(x[keep], b[keep]), (x[keep] > c).astype(float)])
        if np.linalg.matrix_rank(A) < A.shape[1]:
            continue
        coef, *_ = np.linalg.lstsq(A, ang[keep], rcond=None)
        r = ang[keep] - A @ coef
        dof = max(int(keep.sum()) - A.shape[1], 1)
        s2 = float(np.sum(r**2) / dof)
        if best is None or s2 < best[0]:
            cov = s2 * np.linalg.pinv(A.T @ A)
            best = (s2, float(c), float(coef[-1]), float(np.sqrt(max(cov[-1, -1], 0.0))))
    if best is None:
        return None
    s2, c, step, sig = best
    if abs(step) < n_sigma * sig or np.sqrt(s2) > 0.5 * rms0:
        return None
    return FlankChange(c, bool(home_ticks < c), step, sig, float(np.sqrt(s2)), rms0)


def sweep_rotations(camera, views, patterns, axis_omega_cam: np.ndarray, sweep: str = "tilt"):
    """(indices into ``views``, angles [rad], readings of the swept axis, board names) of one sweep.

    Each angle is the camera's rotation about ``axis_omega_cam`` (camera frame; the tilt axis is
    fixed in it) relative to the first view of the same board."""
    from calibration.axes import solve_pnp

    geo = {p.name: p for p in patterns}
    col = 0 if sweep == "pan" else 1
    idx, ang, tk, bd, ref = [], [], [], [], {}
    for i, v in enumerate(views):
        if v.sweep != sweep or v.pattern not in geo:
            continue
        P, uv = geo[v.pattern].match(v.ids, v.corners_px)
        if len(P) < 8:
            continue
        R = solve_pnp(camera, P, uv)[0][:3, :3]
        Rr = ref.setdefault(v.pattern, R)
        idx.append(i)
        ang.append(float(log_so3(Rr @ R.T) @ axis_omega_cam))
        tk.append((v.pan_ticks, v.tilt_ticks)[col])
        bd.append(v.pattern)
    return np.array(idx, int), np.array(ang), np.array(tk, float), np.array(bd)


def tilt_flank_change(camera, views, patterns, home_ticks: float, ticks_per_deg: float,
                      band_deg: float = 1.5) -> tuple[FlankChange | None, list]:
    """(flank change of a preloaded tilt or None, the views for step 2): with a change, the views
    within ``band_deg`` of it are dropped and every view's tilt ``approach`` says its flank (0 on
    home's side, 2 past the change: the bundle's ``- approach * backlash / 2`` then puts the zero on
    home's flank and the far side one dead band away)."""
    import dataclasses

    from calibration.axes import fit_axis_from_poses, solve_pnp

    geo = {p.name: p for p in patterns}
    tv = [v for v in views if v.sweep == "tilt" and v.pattern in geo]
    if not tv:
        return None, views
    best = max({v.pattern for v in tv}, key=[v.pattern for v in tv].count)
    poses, tk = [], []
    for v in tv:
        if v.pattern != best:
            continue
        P, uv = geo[best].match(v.ids, v.corners_px)
        if len(P) >= 8:
            poses.append(solve_pnp(camera, P, uv)[0])
            tk.append(v.tilt_ticks)
    if len(poses) < 4:
        return None, views
    w = fit_axis_from_poses(poses, np.array(tk), name="tilt sweep", min_span_deg=0.0).omega_cam
    idx, ang, x, bd = sweep_rotations(camera, views, patterns, w, "tilt")
    fc = find_flank_change(ang, x, bd, home_ticks, ticks_per_deg=ticks_per_deg, band_deg=band_deg)
    if fc is None:
        return None, views
    out = []
    for v in views:
        d = v.tilt_ticks - fc.ticks
        if v.sweep == "tilt" and abs(d) <= band_deg * ticks_per_deg:
            continue
        past = (d > 0) == fc.home_below
        out.append(dataclasses.replace(v, approach=(v.approach[0], 2 if past else 0)))
    return fc, out
