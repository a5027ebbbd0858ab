"""Calibration step 3: the base pose of each gimbal in the world (the calibration cross).

Each gimbal's camera views the 3D cross (coded markers at known world positions) at one or a
few gimbal poses. Per view ``solvePnP`` gives ``T_cam_world``; with the encoder readings and
the step-2 model, ``T_world_gimbal = T_cam_world⁻¹ · T_gimbal_cam(θ)⁻¹``. The views' estimates
are averaged and then refined together on the reprojection error of every cross corner with
the gimbal model held fixed (the joint refinement frees it later).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.axes import PatternGeometry, drop_grazing, solve_pnp
from calibration.bundle import WORLD, Bundle, GimbalState, Observations, to_camera_home_base
from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.gimbal import GimbalModel
from vision.transforms import invert_T, make_T


@dataclass(frozen=True)
class CrossView:
    """One frame of the calibration cross by one gimbal's camera with its encoder readings."""

    pan_ticks: float
    tilt_ticks: float
    ids: np.ndarray  # (M,)
    corners_px: np.ndarray  # (M, 4, 2)
    approach: tuple[int, int] = (0, 0)


@dataclass
class ExtrinsicsResult:
    """Step 3 result for one gimbal."""

    model: GimbalModel  # input model with T_world_gimbal set
    rms_px: float
    per_view_rms_px: list[float]
    per_view_position_spread_mm: float  # spread of the single-view base positions
    residuals_px: np.ndarray  # (N, 2)
    uv_px: np.ndarray  # (N, 2)
    n_views: int
    n_points: int
    cov: np.ndarray | None = None
    views: list = None  # the views as used (grazing markers removed)


def average_poses(Ts: list[np.ndarray]) -> np.ndarray:
    """Chordal mean of rotations, arithmetic mean of translations."""
    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    return make_T(R, np.mean([T[:3, 3] for T in Ts], 0))


def estimate_extrinsics(camera: CameraModel, model: GimbalModel, views: list[CrossView],
                        cross: PatternGeometry, *, name: str = "gimbal", refine: bool = True,
                        backlash_rad: np.ndarray | None = None,
                        max_view_angle_deg: float | None = 70.0) -> ExtrinsicsResult:
    """Base pose ``T_world_gimbal`` of one gimbal from views of the cross (step 3).

    ``model`` is the step-2 gimbal model (any base-frame convention); the result keeps it.
    Markers seen more obliquely than ``max_view_angle_deg`` are left out (biased corners);
    ``result.views`` holds the views as used.

    Raises EstimationError when no view shows enough cross markers.
    """
    home = to_camera_home_base(model)
    M = model.M_gimbal_cam
    singles, P_all, uv_all, used = [], [], [], []
    kept = []
    for k, v in enumerate(views):
        if max_view_angle_deg is not None:
            ids, cor = drop_grazing(camera, cross, v.ids, v.corners_px, max_view_angle_deg)
            v = CrossView(v.pan_ticks, v.tilt_ticks, ids, cor, v.approach)
        kept.append(v)
        P, uv = cross.match(v.ids, v.corners_px)
        if len(P) < 8:
            continue
        T_cam_world, _ = solve_pnp(camera, P, uv)
        th = home.angles_from_ticks(v.pan_ticks, v.tilt_ticks)
        singles.append(invert_T(T_cam_world) @ invert_T(home.T_gimbal_cam(*th)))
        P_all.append(P)
        uv_all.append(uv)
        used.append(k)
    if not singles:
        raise EstimationError(f"{name}: the calibration cross was not seen (need >= 2 markers) in any of {len(views)} views")
    T0 = average_poses(singles)
    spread = float(np.max(np.linalg.norm([T[:3, 3] - T0[:3, 3] for T in singles], axis=1)) * 1e3)
    home.T_world_gimbal = T0
    obs = Observations.empty()
    for j, k in enumerate(used):
        v = kept[k]
        obs.add_frame(cam=0, gimbal=0, obj=0, kind=WORLD, P_obj_m=P_all[j], uv_px=uv_all[j],
                      ticks=(v.pan_ticks, v.tilt_ticks), approach=v.approach)
    state = GimbalState(home, 0, np.zeros(2) if backlash_rad is None else np.asarray(backlash_rad, float))
    b = Bundle([camera], [state], [np.eye(4)], obs, refine_axes=False, refine_base=refine,
               fixed_objects={0})
    cov = None
    if refine:
        res = b.solve()
        (home_ref, _), = [b.gimbal_at(res.x, 0)]
        resid = res.residuals_px
        cov = res.cov
    else:
        home_ref = home
        resid = b.residuals(np.zeros(b.n)).reshape(-1, 2)
    rn = np.linalg.norm(resid, axis=1)
    per_view = [float(np.sqrt(np.mean(rn[obs.frame == j] ** 2))) for j in range(len(used))]
    out = GimbalModel(model.camera, model.pan, model.tilt, M, home_ref.T_world_gimbal @ invert_T(M))
    return ExtrinsicsResult(out, float(np.sqrt(np.mean(rn**2))), per_view, spread, resid, obs.uv_px.copy(),
                            len(used), len(obs.frame), cov, [kept[k] for k in used])
