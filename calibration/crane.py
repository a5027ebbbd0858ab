"""Calibration step 4: the crane frame from two rotations of the tracked tip marker.

The calibrated stereo rig triangulates the tip marker while the crane slews (rotation about
its vertical slewing axis) and while the boom lifts (rotation about the horizontal lift axis).
A 3D circle is fitted to each trajectory (:func:`vision.fit.fit_circle_3d`, robust):

- crane z = the slewing circle's normal, oriented up (the world z of the cross is up);
- crane x = the boom's horizontal direction at slew 0 (the lift is recorded at the crane's
  slew home): the vertical plane through the slewing axis that best contains the lift
  trajectory (its normal is the lift axis direction y; the free normal of the lift circle is
  only reported, as the angle between the two circle normals);
- origin: on the slewing axis, either where it meets the floor plane ``z_world = floor_z_m``
  (``origin="floor"``, the rig-file convention) or at the foot of the perpendicular from the
  lift circle's centre (``origin="pivot"``, the seed's Fig. 9 construction).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hardware.rig import CraneArm
from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.fit import Circle3D, fit_circle_3d
from vision.gimbal import GimbalModel
from vision.transforms import apply_T, invert_T, make_T
from vision.triangulation import triangulate_rays


@dataclass(frozen=True)
class StereoTipObservation:
    """The tip marker centre seen by both cameras at (nearly) the same time, with encoder readings."""

    uv0_px: np.ndarray  # (2,)
    uv1_px: np.ndarray  # (2,)
    ticks0: tuple[float, float]  # gimbal 0 pan, tilt
    ticks1: tuple[float, float]
    t_ns: int = 0
    #: the crane joint value the operator set for this stop (crane display), NaN if unknown
    joint_rad: float = float("nan")


@dataclass
class CraneResult:
    T_world_crane: np.ndarray
    slew_circle: Circle3D
    lift_circle: Circle3D
    slew_points_m: np.ndarray
    lift_points_m: np.ndarray
    axes_angle_deg: float  # angle between the two circle normals (90 for a perfect crane)
    lift_axis_offset_m: float  # distance between the lift axis and the slewing axis


def triangulate_tip(cams: list[CameraModel], gimbals: list[GimbalModel],
                    obs: list[StereoTipObservation], *, backlash_rad=None,
                    approach: int = 0, tilt_flank=None) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) and ray-miss RMS (N,) [m] of stereo tip observations (midpoint).

    ``backlash_rad`` (per gimbal, (pan, tilt)) with ``approach`` (+1/-1: every stop approached
    from that side) corrects the encoder angles as the bundle does: θ − approach · b / 2.
    ``tilt_flank`` (per gimbal, None or a :class:`calibration.balance.FlankChange`): a preloaded
    tilt past its flank change is one dead band off its reading's angle (θ − step).
    """
    if not obs:
        return np.zeros((0, 3)), np.zeros(0)
    centres, dirs = [], []
    for c, (cam, g) in enumerate(zip(cams, gimbals, strict=True)):
        uv = np.array([o.uv0_px if c == 0 else o.uv1_px for o in obs], float)
        tk = np.array([o.ticks0 if c == 0 else o.ticks1 for o in obs], float)
        th_p, th_t = g.angles_from_ticks(tk[:, 0], tk[:, 1])
        if backlash_rad is not None and approach:
            th_p = th_p - approach * backlash_rad[c][0] / 2
            th_t = th_t - approach * backlash_rad[c][1] / 2
        fc = None if tilt_flank is None else tilt_flank[c]
        if fc is not None:
            th_t = th_t - np.where((tk[:, 1] > fc.ticks) == fc.home_below, fc.step_rad, 0.0)
        T = g.T_world_cam(th_p, th_t)
        rays = cam.unproject(uv)
        dirs.append(np.einsum("nij,nj->ni", T[:, :3, :3], rays))
        centres.append(T[:, :3, 3])
    return triangulate_rays(np.stack(centres), np.stack(dirs))


def estimate_crane_frame(slew_points_m: np.ndarray, lift_points_m: np.ndarray, *, origin: str = "floor",
                         floor_z_m: float = 0.0, up=(0.0, 0.0, 1.0), min_arc_deg: float = 20.0) -> CraneResult:
    """T_world_crane from the two tip trajectories (world frame, (N, 3) each) (step 4)."""
    slew_points_m = np.asarray(slew_points_m, float)
    lift_points_m = np.asarray(lift_points_m, float)
    for name, p in (("slewing", slew_points_m), ("boom lift", lift_points_m)):
        p = p[np.all(np.isfinite(p), 1)]
        if len(p) < 10:
            raise EstimationError(f"crane {name} rotation: only {len(p)} triangulated tip points; need >= 10")
    slew_points_m = slew_points_m[np.all(np.isfinite(slew_points_m), 1)]
    lift_points_m = lift_points_m[np.all(np.isfinite(lift_points_m), 1)]
    cs = fit_circle_3d(slew_points_m, robust="soft_l1")
    cl = fit_circle_3d(lift_points_m, robust="soft_l1")
    for name, c, p in (("slewing", cs, slew_points_m), ("boom lift", cl, lift_points_m)):
        v = p - c.center
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        # angular extent: the largest angle between any trajectory point and the mean direction
        mean = u.mean(0)
        mean /= np.linalg.norm(mean)
        arc = 2 * np.degrees(np.max(np.arccos(np.clip(u @ mean, -1, 1))))
        if arc < min_arc_deg:
            raise EstimationError(f"crane {name} rotation covers only {arc:.1f} deg of arc; need >= {min_arc_deg:g} deg")
    z = cs.normal * (1 if cs.normal @ np.asarray(up) >= 0 else -1)
    # x: the boom's horizontal direction. The lift plane contains the slewing axis, so fit that
    # plane through the axis (one angle, lever arm = the tip radius) rather than trusting the
    # lift circle's free normal, which tilts with small biases of the tip points along the arc.
    d = lift_points_m - cs.center
    dh = d - np.outer(d @ z, z)
    x = np.linalg.svd(dh, full_matrices=False)[2][0]
    x = x - z * (z @ x)
    x /= np.linalg.norm(x)
    if np.mean(dh @ x) < 0:
        x = -x
    y = np.cross(z, x)
    if origin == "floor":
        if abs(z[2]) < 1e-6:
            raise EstimationError("crane slewing axis is horizontal: cannot intersect it with the floor plane")
        s = (floor_z_m - cs.center[2]) / z[2]
        o = cs.center + s * z
    elif origin == "pivot":
        o = cs.center + z * (z @ (cl.center - cs.center))
    else:
        raise ValueError(f"origin must be 'floor' or 'pivot', got {origin!r}")
    d = cl.center - cs.center
    off = float(np.linalg.norm(d - z * (z @ d)))
    ang = float(np.degrees(np.arccos(np.clip(abs(cs.normal @ cl.normal), 0, 1))))
    return CraneResult(make_T(np.stack([x, y, z], 1), o), cs, cl, slew_points_m, lift_points_m, ang, off)


def estimate_crane_arm(crane: CraneResult, lift_obs: list[StereoTipObservation] | None = None) -> CraneArm:
    """The boom as one rigid arm (:class:`hardware.rig.CraneArm`) from step 4's lift rotation.

    Pivot (radius, height in the crane frame) = the lift circle's centre, arm length = its
    radius. The angle offset between the crane's boom-angle reading and the pivot->tip
    elevation is the circular mean of ``joint_rad - elevation`` over the lift stops whose boom
    reading the operator set (``StereoTipObservation.joint_rad``); without readings it is 0 and
    the reported boom angle is the elevation of the pivot->tip line.
    """
    T_crane_world = invert_T(crane.T_world_crane)
    c = apply_T(T_crane_world, crane.lift_circle.center)
    pivot_r, pivot_h = float(np.hypot(c[0], c[1])) * (1.0 if c[0] >= 0 else -1.0), float(c[2])
    offset = 0.0
    if lift_obs:
        b = np.array([o.joint_rad for o in lift_obs], float)
        p = apply_T(T_crane_world, crane.lift_points_m)
        if len(b) == len(p) and np.isfinite(b).sum() >= 3:
            ok = np.isfinite(b)
            elev = np.arctan2(p[ok, 2] - pivot_h, np.hypot(p[ok, 0], p[ok, 1]) - pivot_r)
            d = b[ok] - elev
            offset = float(np.arctan2(np.sin(d).mean(), np.cos(d).mean()))
    return CraneArm(pivot_radius_m=pivot_r, pivot_height_m=pivot_h, arm_length_m=float(crane.lift_circle.radius),
                    arm_angle_offset_rad=offset, source="calibration step 4 (lift circle, boom readings)")
