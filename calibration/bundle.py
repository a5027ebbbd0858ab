"""Bundle adjustment shared by calibration steps 2-4 and the joint refinement.

One problem holds cameras (intrinsics), gimbals (two screw axes each, optional backlash, base
pose in the world) and objects (planar patterns, chessboards, the calibration cross) plus a flat
table of observed image points. Every parameter is a *delta* from its initial value, so the
parameter vector starts at zero and its covariance is directly the covariance of the
corrections (in rad, m and px).

Gimbal convention inside the bundle: the gimbal base frame is the camera frame at home
(``θ_pan = θ_tilt = 0``), so ``M_gimbal_cam = I`` and
``T_gimbal_cam(θ) = exp([S_pan] θ_pan) · exp([S_tilt] θ_tilt)``. Any other base frame is a
re-expression of the same physics (:func:`rebase_gimbal`).

Observation kinds (per frame):

- ``FREE``: the object pose is ``T_cam_obj`` itself (intrinsics views, step 1);
- ``GIMBAL``: the object is fixed relative to the gimbal base, pose ``T_gimbal_obj`` (step 2);
- ``WORLD``: the object is fixed in the world, pose ``T_world_obj`` (step 3, the cross).

Angles from encoders: ``θ = sign · (ticks − zero) · rad_per_tick − approach · backlash / 2``
where ``approach`` is the direction (+1/-1, 0 unknown) the axis moved last before the frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.gimbal import AxisModel, GimbalModel
from vision.transforms import adjoint, exp_so3, gimbal_pose, invert_T, make_T, screw_axis

FREE, GIMBAL, WORLD = 0, 1, 2
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def _perp_basis(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``v`` and to each other."""
    v = v / np.linalg.norm(v)
    a = np.array([1.0, 0, 0]) if abs(v[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(v, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(v, e1)


def rebase_gimbal(model: GimbalModel, T_new_old: np.ndarray) -> GimbalModel:
    """Re-express a gimbal model in another base frame (same physics, same encoder readings).

    ``T_new_old`` maps old-base coordinates into the new base frame. Screws transform with the
    adjoint, ``M`` and the base pose follow so that ``T_world_cam(θ)`` is unchanged.
    """
    Ad = adjoint(T_new_old)

    def axis(a: AxisModel) -> AxisModel:
        S = Ad @ a.screw
        w = S[:3]
        # point on the axis closest to the new origin: q = ω × v for S = [ω, -ω × q], |ω| = 1
        q = np.cross(w, S[3:])
        return AxisModel(a.servo_id, w, q, a.zero_ticks, a.sign, a.gear_ratio, a.limits_rad)

    return GimbalModel(
        camera=model.camera,
        pan=axis(model.pan),
        tilt=axis(model.tilt),
        M_gimbal_cam=T_new_old @ model.M_gimbal_cam,
        T_world_gimbal=model.T_world_gimbal @ invert_T(T_new_old),
    )


def to_camera_home_base(model: GimbalModel) -> GimbalModel:
    """The same gimbal with its base frame moved to the camera frame at home (``M = I``)."""
    return rebase_gimbal(model, invert_T(model.M_gimbal_cam))


def canonical_base(model: GimbalModel) -> GimbalModel:
    """Re-express a gimbal in a physically readable base frame.

    z along the pan axis ω_pan, x along the tilt axis at home made perpendicular to z, origin
    on the pan axis at the foot of the common perpendicular with the tilt axis (the point of
    the pan axis closest to the tilt axis). Nothing physical changes.
    """
    wp, qp = model.pan.omega, model.pan.q_m
    wt, qt = model.tilt.omega, model.tilt.q_m
    x = wt - wp * (wp @ wt)
    x /= np.linalg.norm(x)
    y = np.cross(wp, x)
    # closest point on the pan line to the tilt line
    n = np.cross(wp, wt)
    if np.linalg.norm(n) < 1e-9:
        origin = qp
    else:
        d = qt - qp
        s = np.dot(np.cross(d, wt), n) / (n @ n)
        origin = qp + s * wp
    T_old_new = make_T(np.stack([x, y, wp], 1), origin)
    return rebase_gimbal(model, invert_T(T_old_new))


@dataclass
class GimbalState:
    """A gimbal inside the bundle (base frame = camera at home)."""

    model: GimbalModel  # with M_gimbal_cam = I
    camera: int  # index into the problem's cameras
    backlash_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (pan, tilt)


@dataclass
class Observations:
    """Flat observation tables.

    Frames (F,): ``cam`` camera index, ``gimbal`` gimbal index or -1, ``obj`` object index,
    ``kind`` FREE/GIMBAL/WORLD, ``ticks`` (F, 2) pan/tilt encoder ticks, ``approach`` (F, 2).
    Points (N,): ``frame`` index, ``P_obj_m`` (N, 3) in the object frame, ``uv_px`` (N, 2).
    """

    cam: np.ndarray
    gimbal: np.ndarray
    obj: np.ndarray
    kind: np.ndarray
    ticks: np.ndarray
    approach: np.ndarray
    frame: np.ndarray
    P_obj_m: np.ndarray
    uv_px: np.ndarray
    tag: np.ndarray  # (F,) int, a step/sweep label for reports (0 unknown)

    @classmethod
    def empty(cls) -> Observations:
        z = np.zeros(0, int)
        return cls(z, z, z, z, np.zeros((0, 2)), np.zeros((0, 2)), z, np.zeros((0, 3)), np.zeros((0, 2)), z)

    def add_frame(self, *, cam: int, gimbal: int, obj: int, kind: int, P_obj_m, uv_px,
                  ticks=(0.0, 0.0), approach=(0, 0), tag: int = 0) -> int:
        """Append one frame's point observations; returns the frame index."""
        P = np.asarray(P_obj_m, float).reshape(-1, 3)
        uv = np.asarray(uv_px, float).reshape(-1, 2)
        if len(P) != len(uv):
            raise ValueError(f"{len(P)} object points but {len(uv)} image points")
        f = len(self.cam)
        self.cam = np.append(self.cam, cam)
        self.gimbal = np.append(self.gimbal, gimbal)
        self.obj = np.append(self.obj, obj)
        self.kind = np.append(self.kind, kind)
        self.ticks = np.vstack([self.ticks, np.asarray(ticks, float).reshape(1, 2)])
        self.approach = np.vstack([self.approach, np.asarray(approach, float).reshape(1, 2)])
        self.tag = np.append(self.tag, tag)
        self.frame = np.concatenate([self.frame, np.full(len(P), f)])
        self.P_obj_m = np.vstack([self.P_obj_m, P])
        self.uv_px = np.vstack([self.uv_px, uv])
        return f

    @property
    def n_frames(self) -> int:
        return len(self.cam)


@dataclass
class BundleResult:
    x: np.ndarray
    cov: np.ndarray  # (n, n) covariance of the deltas
    sigma_px: float  # robust residual scale (px)
    rms_px: float  # RMS of inlier residuals
    residuals_px: np.ndarray  # (N, 2) final residuals (observed - predicted ... sign: pred - obs)
    names: list[str]  # parameter names
    n_iterations: int
    inlier: np.ndarray  # (N,) bool


class Bundle:
    """A reprojection bundle adjustment with switchable parameter blocks."""

    def __init__(self, cameras: list[CameraModel], gimbals: list[GimbalState],
                 objects: list[np.ndarray], obs: Observations, *,
                 refine_intrinsics: bool | list[bool] = False,
                 refine_axes: bool | list[bool] = True,
                 refine_backlash: bool | list[bool] = False,
                 refine_base: bool | list[bool] = False,
                 fixed_objects: set[int] | None = None,
                 refine_objects: bool = True):
        self.cameras = [CameraModel(c.K.copy(), c.dist.copy(), c.image_size) for c in cameras]
        self.gimbals = gimbals
        self.objects = [np.asarray(T, float).copy() for T in objects]
        self.obs = obs
        nc, ng = len(cameras), len(gimbals)

        def flags(v, n):
            return list(v) if isinstance(v, list | tuple) else [bool(v)] * n

        self.f_intr = flags(refine_intrinsics, nc)
        self.f_axes = flags(refine_axes, ng)
        self.f_back = flags(refine_backlash, ng)
        self.f_base = flags(refine_base, ng)
        fixed_objects = fixed_objects or set()
        used = set(np.unique(obs.obj).tolist())
        self.f_obj = [refine_objects and (i not in fixed_objects) and (i in used) for i in range(len(objects))]
        for gi, g in enumerate(gimbals):
            if not np.allclose(g.model.M_gimbal_cam, np.eye(4), atol=1e-9):
                raise ValueError(f"gimbal {gi}: bundle needs the camera-at-home base (M = I); use to_camera_home_base")
        # parameter layout
        self.names: list[str] = []
        self.blocks: dict[tuple, slice] = {}

        def add(key, names):
            s = len(self.names)
            self.names += names
            self.blocks[key] = slice(s, len(self.names))

        for c in range(nc):
            if self.f_intr[c]:
                add(("intr", c), [f"cam{c}.{n}" for n in INTRINSIC_NAMES])
        self._bases = []
        for gi, g in enumerate(gimbals):
            m = g.model
            self._bases.append((_perp_basis(m.pan.omega), _perp_basis(m.tilt.omega)))
            if self.f_axes[gi]:
                add(("axes", gi), [f"g{gi}.pan.{n}" for n in ("w1", "w2", "q1", "q2")]
                    + [f"g{gi}.tilt.{n}" for n in ("w1", "w2", "q1", "q2")])
            if self.f_back[gi]:
                add(("back", gi), [f"g{gi}.pan.backlash", f"g{gi}.tilt.backlash"])
            if self.f_base[gi]:
                add(("base", gi), [f"g{gi}.base.{n}" for n in ("rx", "ry", "rz", "tx", "ty", "tz")])
        for o in range(len(objects)):
            if self.f_obj[o]:
                add(("obj", o), [f"obj{o}.{n}" for n in ("rx", "ry", "rz", "tx", "ty", "tz")])
        self.n = len(self.names)

    # ------------------------------------------------------------------ unpacking
    @staticmethod
    def _pose(T0: np.ndarray, d: np.ndarray) -> np.ndarray:
        return make_T(exp_so3(d[:3]) @ T0[:3, :3], T0[:3, 3] + d[3:])

    def camera_at(self, x: np.ndarray, c: int) -> CameraModel:
        cam = self.cameras[c]
        if not self.f_intr[c]:
            return cam
        d = x[self.blocks[("intr", c)]]
        K = cam.K.copy()
        K[0, 0] += d[0]
        K[1, 1] += d[1]
        K[0, 2] += d[2]
        K[1, 2] += d[3]
        dist = np.zeros(max(5, len(cam.dist)))
        dist[: len(cam.dist)] = cam.dist
        dist[:5] += d[4:9]
        return CameraModel(K, dist, cam.image_size)

    def gimbal_at(self, x: np.ndarray, gi: int) -> tuple[GimbalModel, np.ndarray]:
        """(model with M = I, backlash (2,)) at parameter vector x."""
        g = self.gimbals[gi]
        m = g.model
        pan, tilt = m.pan, m.tilt
        if self.f_axes[gi]:
            d = x[self.blocks[("axes", gi)]]
            (pe1, pe2), (te1, te2) = self._bases[gi]

            def upd(a: AxisModel, e1, e2, dd):
                w = a.omega + dd[0] * e1 + dd[1] * e2
                w /= np.linalg.norm(w)
                q = a.q_m + dd[2] * e1 + dd[3] * e2
                return AxisModel(a.servo_id, w, q, a.zero_ticks, a.sign, a.gear_ratio, a.limits_rad)

            pan = upd(pan, pe1, pe2, d[:4])
            tilt = upd(tilt, te1, te2, d[4:])
        back = g.backlash_rad.copy()
        if self.f_back[gi]:
            back = back + x[self.blocks[("back", gi)]]
        T_wg = m.T_world_gimbal
        if self.f_base[gi]:
            T_wg = self._pose(T_wg, x[self.blocks[("base", gi)]])
        return GimbalModel(m.camera, pan, tilt, np.eye(4), T_wg), back

    def object_at(self, x: np.ndarray, o: int) -> np.ndarray:
        if not self.f_obj[o]:
            return self.objects[o]
        return self._pose(self.objects[o], x[self.blocks[("obj", o)]])

    # ------------------------------------------------------------------ model
    def frame_poses(self, x: np.ndarray) -> np.ndarray:
        """T_cam_obj (F, 4, 4) for every frame at parameters x."""
        ob = self.obs
        F = ob.n_frames
        T = np.zeros((F, 4, 4))
        objs = np.stack([self.object_at(x, o) for o in range(len(self.objects))]) if self.objects else None
        free = ob.kind == FREE
        T[free] = objs[ob.obj[free]]
        for gi in range(len(self.gimbals)):
            sel = np.flatnonzero((ob.gimbal == gi) & (ob.kind != FREE))
            if len(sel) == 0:
                continue
            m, back = self.gimbal_at(x, gi)
            th_p = m.pan.ticks_to_rad(ob.ticks[sel, 0]) - ob.approach[sel, 0] * back[0] / 2
            th_t = m.tilt.ticks_to_rad(ob.ticks[sel, 1]) - ob.approach[sel, 1] * back[1] / 2
            T_gc = gimbal_pose(np.eye(4), m.pan.screw, m.tilt.screw, th_p, th_t)
            T_cg = invert_T(T_gc)
            To = objs[ob.obj[sel]]
            world = ob.kind[sel] == WORLD
            if np.any(world):
                To = To.copy()
                To[world] = invert_T(m.T_world_gimbal) @ To[world]
            T[sel] = T_cg @ To
        return T

    def predict(self, x: np.ndarray) -> np.ndarray:
        ob = self.obs
        T = self.frame_poses(x)
        Tf = T[ob.frame]
        p = np.einsum("nij,nj->ni", Tf[:, :3, :3], ob.P_obj_m) + Tf[:, :3, 3]
        uv = np.zeros((len(p), 2))
        cam_of_pt = ob.cam[ob.frame]
        for c in range(len(self.cameras)):
            s = cam_of_pt == c
            if np.any(s):
                uv[s] = self.camera_at(x, c).project(p[s])
        return uv

    def residuals(self, x: np.ndarray) -> np.ndarray:
        r = self.predict(x) - self.obs.uv_px
        # points behind a camera: large finite residual rather than NaN
        return np.nan_to_num(r, nan=1e3).ravel()

    def sparsity(self) -> sp.csr_matrix:
        ob = self.obs
        rows, cols = [], []
        pt_idx = np.arange(len(ob.frame))
        for f in range(ob.n_frames):
            pts = pt_idx[ob.frame == f]
            if len(pts) == 0:
                continue
            cset = []
            c = ob.cam[f]
            if self.f_intr[c]:
                cset.append(self.blocks[("intr", c)])
            gi = ob.gimbal[f]
            if ob.kind[f] != FREE and gi >= 0:
                for key in ("axes", "back"):
                    if (key, gi) in self.blocks:
                        cset.append(self.blocks[(key, gi)])
                if ob.kind[f] == WORLD and ("base", gi) in self.blocks:
                    cset.append(self.blocks[("base", gi)])
            o = ob.obj[f]
            if ("obj", o) in self.blocks:
                cset.append(self.blocks[("obj", o)])
            colv = np.concatenate([np.arange(s.start, s.stop) for s in cset]) if cset else np.zeros(0, int)
            rr = np.concatenate([2 * pts, 2 * pts + 1])
            R, C = np.meshgrid(rr, colv, indexing="ij")
            rows.append(R.ravel())
            cols.append(C.ravel())
        rows = np.concatenate(rows) if rows else np.zeros(0, int)
        cols = np.concatenate(cols) if cols else np.zeros(0, int)
        return sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * len(ob.frame), self.n))

    def solve(self, *, loss: str = "soft_l1", f_scale_px: float = 1.0, max_nfev: int = 200,
              verbose: int = 0) -> BundleResult:
        if self.n == 0:
            raise EstimationError("bundle adjustment: no free parameters")
        m = 2 * len(self.obs.frame)
        if m <= self.n:
            raise EstimationError(f"bundle adjustment: {m} residuals cannot determine {self.n} parameters")
        x0 = np.zeros(self.n)
        res = least_squares(self.residuals, x0, jac_sparsity=self.sparsity(), method="trf",
                            loss=loss, f_scale=f_scale_px, x_scale="jac", tr_solver="lsmr",
                            max_nfev=max_nfev, verbose=verbose)
        r = res.fun.reshape(-1, 2)
        rn = np.linalg.norm(r, axis=1)
        # robust scale from the median absolute residual; inliers within 5 sigma
        sigma = 1.4826 * np.median(rn) / np.sqrt(2 * np.log(2)) if len(rn) else 0.0
        inl = rn < max(5 * sigma, 1e-9)
        rms = float(np.sqrt(np.mean(rn[inl] ** 2))) if np.any(inl) else float("nan")
        J = res.jac
        J = J.tocsr() if sp.issparse(J) else sp.csr_matrix(np.asarray(J))
        Jin = J[np.repeat(inl, 2)]
        JTJ = (Jin.T @ Jin).toarray()
        dof = max(2 * int(inl.sum()) - self.n, 1)
        s2 = float(np.sum(rn[inl] ** 2) / dof)
        try:
            cov = np.linalg.inv(JTJ) * s2
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(JTJ) * s2
        return BundleResult(res.x, cov, float(np.sqrt(s2)), rms, r, list(self.names), int(res.nfev), inl)

    def state_at(self, x: np.ndarray) -> tuple[list[CameraModel], list[tuple[GimbalModel, np.ndarray]], list[np.ndarray]]:
        cams = [self.camera_at(x, c) for c in range(len(self.cameras))]
        gims = [self.gimbal_at(x, g) for g in range(len(self.gimbals))]
        objs = [self.object_at(x, o) for o in range(len(self.objects))]
        return cams, gims, objs


def axis_screw(omega: np.ndarray, q: np.ndarray) -> np.ndarray:
    return screw_axis(omega, q)
