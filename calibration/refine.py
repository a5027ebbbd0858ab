"""Joint refinement: one bundle adjustment over the data of every calibration step.

Parameters: the intrinsics of both cameras (fx, fy, cx, cy and every coefficient of the lens
model step 1 chose: the principal point trades against the camera's orientation together with
the tangential and thin-prism r^2 terms, so all must move; only the distortion centre tells
them apart, weakly, and the step-2 views over the whole image see it best), both gimbal
models (two screw axes each, backlash where both approach directions were observed), both
base poses in the world, the pose of every step-2 pattern and of every step-1 board view.
The world is fixed by the cross (step 3); the pattern poses tie step 2 to each gimbal base.
Robust loss (soft-L1, 1 px), sparse finite-difference Jacobian (``jac_sparsity``).

From the final Jacobian the parameter covariance ``(JᵀJ)⁻¹ σ²`` is propagated to the
predicted 3D uncertainty of a point anywhere in the workspace: both gimbals aim at the point
(their encoder readings follow), the point's image in each camera is triangulated back, and
the covariance combines the parameter covariance, the pixel noise and the encoder
quantisation (first order, numerical derivatives).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from calibration.axes import PatternGeometry, PatternView, parameters_significant
from calibration.bundle import FREE, GIMBAL, WORLD, Bundle, BundleResult, GimbalState, Observations
from calibration.extrinsics import CrossView
from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.gimbal import GimbalModel
from vision.transforms import invert_T
from vision.triangulation import triangulate_rays

STEP_TAGS = {"intrinsics": 10, "axes": 20, "extrinsics": 30}


@dataclass
class BoardView:
    """A step-1 view: object points (N, 3) of a board in its frame, their pixels (N, 2), a pose guess."""

    P_board_m: np.ndarray
    uv_px: np.ndarray
    T_cam_board: np.ndarray


@dataclass
class GimbalData:
    """Everything one gimbal contributed: its step-2 and step-3 observations and current model."""

    camera: int
    model: GimbalModel  # base = camera at home (M = I) with T_world_gimbal from step 3
    backlash_rad: np.ndarray
    axis_views: list[PatternView]
    patterns: list[PatternGeometry]
    pattern_poses: dict[str, np.ndarray]  # T_gimbal_pattern (step 2)
    cross_views: list[CrossView]
    refine_backlash: bool = False


@dataclass
class RefineResult:
    cameras: list[CameraModel]
    gimbals: list[GimbalModel]  # base = camera at home
    backlash_rad: list[np.ndarray]
    bundle: Bundle
    solution: BundleResult
    rms_px_by_step: dict[str, float]
    n_points_by_step: dict[str, int]
    param_sigma: dict[str, float] = field(default_factory=dict)


def joint_refine(cameras: list[CameraModel], gimbals: list[GimbalData], cross: PatternGeometry,
                 board_views: list[list[BoardView]] | None = None, *, refine_intrinsics: bool = True,
                 max_nfev: int = 300) -> RefineResult:
    """Bundle adjustment over steps 1-3 (see the module docstring)."""
    obs = Observations.empty()
    objects: list[np.ndarray] = [np.eye(4)]  # 0 = the cross (= world, fixed)
    for c, views in enumerate(board_views or []):
        for bv in views:
            objects.append(np.asarray(bv.T_cam_board, float))
            obs.add_frame(cam=c, gimbal=-1, obj=len(objects) - 1, kind=FREE, P_obj_m=bv.P_board_m,
                          uv_px=bv.uv_px, tag=STEP_TAGS["intrinsics"])
    states = []
    for gi, g in enumerate(gimbals):
        if not np.allclose(g.model.M_gimbal_cam, np.eye(4), atol=1e-9):
            raise ValueError(f"gimbal {gi}: joint_refine needs the camera-at-home base (M = I)")
        # the periodic-error terms start again from 0 here (below): step 2's values may carry a
        # focal-length error that the step-1 views in this problem correct
        m0 = dataclasses.replace(g.model, pan=dataclasses.replace(g.model.pan, encoder_fourier_ticks=[]),
                                 tilt=dataclasses.replace(g.model.tilt, encoder_fourier_ticks=[]))
        states.append(GimbalState(m0, g.camera, np.asarray(g.backlash_rad, float).copy()))
        geo = {p.name: p for p in g.patterns}
        pidx = {}
        for name, T in g.pattern_poses.items():
            objects.append(np.asarray(T, float))
            pidx[name] = len(objects) - 1
        for v in g.axis_views:
            if v.pattern not in pidx:
                continue
            P, uv = geo[v.pattern].match(v.ids, v.corners_px)
            if len(P) < 8:
                continue
            obs.add_frame(cam=g.camera, gimbal=gi, obj=pidx[v.pattern], kind=GIMBAL, P_obj_m=P, uv_px=uv,
                          ticks=(v.pan_ticks, v.tilt_ticks), approach=v.approach, tag=STEP_TAGS["axes"])
        n_cross = 0
        for v in g.cross_views:
            P, uv = cross.match(v.ids, v.corners_px)
            if len(P) < 8:
                continue
            n_cross += 1
            obs.add_frame(cam=g.camera, gimbal=gi, obj=0, kind=WORLD, P_obj_m=P, uv_px=uv,
                          ticks=(v.pan_ticks, v.tilt_ticks), approach=v.approach, tag=STEP_TAGS["extrinsics"])
        if n_cross == 0:
            raise EstimationError(f"joint refinement: gimbal {gi} has no view of the cross; its base pose is undetermined")
    # the periodic-error terms step 2 found are refined too: alone they trade against the focal
    # length (a scale error of the angles); with the step-1 views here they cannot
    n_enc = [len(g.model.pan.encoder_fourier_ticks) for g in gimbals]
    gear = [bool(g.model.pan.gear_fourier_ticks) for g in gimbals]  # step 2 saw the gear's eccentricity
    b = Bundle(cameras, states, objects, obs, refine_intrinsics=refine_intrinsics,
               refine_backlash=[g.refine_backlash for g in gimbals], refine_base=True, fixed_objects={0},
               refine_encoder=n_enc, refine_gear=gear)
    sol = b.solve(max_nfev=max_nfev)
    if any(n_enc) and not parameters_significant(sol, "enc"):  # the simpler model when the data see no periodic error
        n_enc = [0] * len(n_enc)
        b = Bundle(cameras, states, objects, obs, refine_intrinsics=refine_intrinsics,
                   refine_backlash=[g.refine_backlash for g in gimbals], refine_base=True, fixed_objects={0},
                   refine_gear=gear)
        sol = b.solve(max_nfev=max_nfev)
    cams, gims, _ = b.state_at(sol.x)
    rn = np.linalg.norm(sol.residuals_px, axis=1)
    tag_pt = obs.tag[obs.frame]
    rms, npts = {}, {}
    for step, t in STEP_TAGS.items():
        s = tag_pt == t
        if np.any(s):
            rms[step] = float(np.sqrt(np.mean(rn[s & sol.inlier] ** 2)))
            npts[step] = int(s.sum())
    sig = {n: float(np.sqrt(max(sol.cov[i, i], 0.0))) for i, n in enumerate(sol.names) if not n.startswith("obj")}
    for gi, (m, _) in enumerate(gims):
        for ax, nm in ((m.pan, "pan"), (m.tilt, "tilt")):
            if n_enc[gi]:
                ax.encoder_fourier_sigma_ticks = [[sig[f"g{gi}.{nm}.enc{n}{cs}"] for cs in "cs"]
                                                  for n in range(1, n_enc[gi] + 1)]
            if gear[gi]:
                ax.gear_fourier_sigma_ticks = [sig[f"g{gi}.{nm}.gear{cs}"] for cs in "cs"]
    return RefineResult(cams, [g for g, _ in gims], [bk for _, bk in gims], b, sol, rms, npts, sig)


# ---------------------------------------------------------------------- uncertainty propagation
def aim_ticks(model: GimbalModel, p_world_m: np.ndarray) -> np.ndarray:
    """Encoder readings (pan, tilt) (2,) that put the world point on the optical axis."""

    def f(th):
        T = invert_T(model.T_world_cam(th[0], th[1]))
        pc = T[:3, :3] @ p_world_m + T[:3, 3]
        return pc[:2] / max(pc[2], 1e-6)

    th = least_squares(f, [0.0, 0.0], method="lm").x
    return np.array([model.pan.rad_to_ticks(th[0]), model.tilt.rad_to_ticks(th[1])], float)


def _triangulate(b: Bundle, x: np.ndarray, gims: list[int], uv: np.ndarray, ticks: np.ndarray,
                 approach: np.ndarray | None = None) -> np.ndarray:
    """World points (P, 3) from pixels uv (V, P, 2) and encoder readings ticks (V, P, 2)."""
    centres, dirs = [], []
    for v, gi in enumerate(gims):
        m, back = b.gimbal_at(x, gi)
        cam = b.camera_at(x, b.gimbals[gi].camera)
        th_p = m.pan.ticks_to_rad(ticks[v, :, 0])
        th_t = m.tilt.ticks_to_rad(ticks[v, :, 1])
        T = m.T_world_cam(th_p, th_t)
        rays = cam.unproject(uv[v])
        dirs.append(np.einsum("nij,nj->ni", T[:, :3, :3], rays))
        centres.append(T[:, :3, 3])
    return triangulate_rays(np.stack(centres), np.stack(dirs))[0]


@dataclass
class PointUncertainty:
    p_world_m: np.ndarray  # (P, 3)
    cov_m2: np.ndarray  # (P, 3, 3) total
    cov_params_m2: np.ndarray  # (P, 3, 3) from the calibration parameters alone
    valid: np.ndarray  # (P,) both cameras see the point in front of them
    ticks: np.ndarray  # (2, P, 2) aiming readings

    @property
    def sigma_mm(self) -> np.ndarray:
        """RMS 3D standard deviation sqrt(trace Σ) [mm]."""
        return np.sqrt(np.trace(self.cov_m2, axis1=1, axis2=2)) * 1e3

    @property
    def sigma_params_mm(self) -> np.ndarray:
        return np.sqrt(np.trace(self.cov_params_m2, axis1=1, axis2=2)) * 1e3


def point_uncertainty(res: RefineResult, p_world_m: np.ndarray, *, sigma_px: float | None = None,
                      sigma_ticks: float = 1 / np.sqrt(12), gimbals: tuple[int, int] = (0, 1)) -> PointUncertainty:
    """Predicted 3D covariance of points tracked by the two gimbals aiming at them.

    ``sigma_px`` is the corner noise per coordinate (default: the refinement's residual
    scale / sqrt 2); ``sigma_ticks`` the encoder reading noise (quantisation).
    """
    b, x = res.bundle, res.solution.x
    P = np.atleast_2d(np.asarray(p_world_m, float))
    if sigma_px is None:
        sigma_px = res.solution.sigma_px / np.sqrt(2)
    V = len(gimbals)
    ticks = np.zeros((V, len(P), 2))
    uv = np.zeros((V, len(P), 2))
    valid = np.ones(len(P), bool)
    for v, gi in enumerate(gimbals):
        m, _ = b.gimbal_at(x, gi)
        cam = b.camera_at(x, b.gimbals[gi].camera)
        for k, p in enumerate(P):
            ticks[v, k] = aim_ticks(m, p)
        th_p, th_t = m.pan.ticks_to_rad(ticks[v, :, 0]), m.tilt.ticks_to_rad(ticks[v, :, 1])
        T_cw = invert_T(m.T_world_cam(th_p, th_t))
        pc = np.einsum("nij,nj->ni", T_cw[:, :3, :3], P) + T_cw[:, :3, 3]
        ok = pc[:, 2] > 0.2
        lo, hi = m.pan.limits_rad
        ok &= (th_p > lo) & (th_p < hi)
        lo, hi = m.tilt.limits_rad
        ok &= (th_t > lo) & (th_t < hi)
        valid &= ok
        uv[v] = np.where(ok[:, None], cam.project(np.where(ok[:, None], pc, [0, 0, 1.0])), 0.0)
    cols = [i for i, n in enumerate(b.names) if not n.startswith("obj")]
    X0 = _triangulate(b, x, list(gimbals), uv, ticks)
    Jp = np.zeros((len(P), 3, len(cols)))
    for j, c in enumerate(cols):
        h = max(1e-7, 1e-3 * np.sqrt(max(res.solution.cov[c, c], 0.0)))
        xp, xm = x.copy(), x.copy()
        xp[c] += h
        xm[c] -= h
        Jp[:, :, j] = (_triangulate(b, xp, list(gimbals), uv, ticks) - _triangulate(b, xm, list(gimbals), uv, ticks)) / (2 * h)
    Sp = res.solution.cov[np.ix_(cols, cols)]
    cov_p = np.einsum("pij,jk,plk->pil", Jp, Sp, Jp)
    cov_n = np.zeros_like(cov_p)
    for arr, s, h in ((uv, sigma_px, 1e-3), (ticks, sigma_ticks, 0.5)):
        for v in range(V):
            for k in range(2):
                ap, am = arr.copy(), arr.copy()
                ap[v, :, k] += h
                am[v, :, k] -= h
                if arr is uv:
                    d = (_triangulate(b, x, list(gimbals), ap, ticks) - _triangulate(b, x, list(gimbals), am, ticks)) / (2 * h)
                else:
                    d = (_triangulate(b, x, list(gimbals), uv, ap) - _triangulate(b, x, list(gimbals), uv, am)) / (2 * h)
                cov_n += s**2 * np.einsum("pi,pj->pij", d, d)
    cov = cov_p + cov_n
    cov[~valid] = np.nan
    cov_p[~valid] = np.nan
    del X0
    return PointUncertainty(P, cov, cov_p, valid, ticks)


def workspace_grid(T_world_crane: np.ndarray | None, *, r_min_m: float = 2.7, r_max_m: float = 3.9,
                   height_m: float = 3.3, step_m: float = 0.25) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A horizontal grid over the crane's working annulus at tip height.

    Returns (points (P, 3) in the world, the grid's crane-frame coordinates xs (n,) used for
    both x and y, mask (n, n) of the grid cells inside the annulus, row = y, column = x);
    ``points`` are the masked cells in row-major order.
    """
    T = np.eye(4) if T_world_crane is None else np.asarray(T_world_crane, float)
    xs = np.arange(-r_max_m, r_max_m + 1e-9, step_m)
    X, Y = np.meshgrid(xs, xs)
    r = np.hypot(X, Y)
    m = (r >= r_min_m - 1e-9) & (r <= r_max_m + 1e-9)
    pc = np.stack([X[m], Y[m], np.full(m.sum(), height_m)], 1)
    return pc @ T[:3, :3].T + T[:3, 3], xs, m
