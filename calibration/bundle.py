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

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from vision.camera import CameraModel
from vision.errors import EstimationError
from vision.gimbal import AxisModel, GimbalModel
from vision.transforms import adjoint, exp_so3, gimbal_pose, invert_T, make_T

FREE, GIMBAL, WORLD = 0, 1, 2
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
# the further coefficients of OpenCV's 8- and 12-coefficient models, in its order
_RICH_NAMES = ("k4", "k5", "k6", "s1", "s2", "s3", "s4")


def intrinsic_names(camera: CameraModel) -> tuple[str, ...]:
    """The refined intrinsics of ``camera``: fx, fy, cx, cy and every coefficient of its lens
    model (at least the 5 of OpenCV's default). All of them: with the principal point free and
    the thin-prism r^2 terms held, the refinement could not move the principal point along the
    direction where it trades against the camera's orientation (it would take s1/s3 along)."""
    n = max(5, len(camera.dist))
    return INTRINSIC_NAMES + _RICH_NAMES[: n - 5]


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
        return dataclasses.replace(a, omega=w, q_m=q)  # the error models stay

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


@dataclass
class _LMResult:
    x: np.ndarray
    fun: np.ndarray
    jac: sp.csr_matrix
    nfev: int


def levenberg_marquardt(fun, jac, x0: np.ndarray, *, f_scale: float = 1.0, robust: bool = True,
                        max_iter: int = 100, tol: float = 1e-10) -> _LMResult:
    """Levenberg-Marquardt on the normal equations with a sparse Jacobian and a soft-L1 loss (IRLS).

    The bundles here have few parameters (hundreds) and many residuals, so ``JᵀWJ`` is small and
    dense: solving it directly beats an iterative trust-region solver on the tall sparse ``J``.
    Soft-L1: ρ(z) = 2(√(1+z) − 1), z = (r/f)², weights ρ'(z) = 1/√(1+z) (as SciPy's ``soft_l1``).
    """
    def cost_of(r):
        if not robust:
            return 0.5 * float(r @ r)
        z = (r / f_scale) ** 2
        return float(np.sum(2 * (np.sqrt(1 + z) - 1)) * f_scale**2 * 0.5)

    x = np.asarray(x0, float).copy()
    r = fun(x)
    cost = cost_of(r)
    lam = 1e-4
    nfev = 1
    J = jac(x)
    for _ in range(max_iter):
        w = 1 / np.sqrt(1 + (r / f_scale) ** 2) if robust else np.ones_like(r)
        JtW = J.T.multiply(w).tocsr() if sp.issparse(J) else J.T * w
        A = JtW @ J
        A = A.toarray() if sp.issparse(A) else np.asarray(A)
        g = JtW @ r
        d = np.diag(A).copy()
        d[d <= 0] = 1e-12
        improved = False
        for _ in range(12):
            try:
                dx = -np.linalg.solve(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            xn = x + dx
            rn = fun(xn)
            nfev += 1
            cn = cost_of(rn)
            if cn < cost:
                improved = True
                break
            lam *= 5
        if not improved:
            break
        rel = (cost - cn) / max(cost, 1e-300)
        x, r, cost = xn, rn, cn
        lam = max(lam / 3, 1e-9)
        J = jac(x)
        if rel < tol or np.max(np.abs(dx)) < 1e-12:
            break
    return _LMResult(x, r, J, nfev)


class Bundle:
    """A reprojection bundle adjustment with switchable parameter blocks."""

    def __init__(self, cameras: list[CameraModel], gimbals: list[GimbalState],
                 objects: list[np.ndarray], obs: Observations, *,
                 refine_intrinsics: bool | list[bool] = False,
                 refine_axes: bool | list[bool] = True,
                 refine_backlash: bool | list[bool] = False,
                 refine_base: bool | list[bool] = False,
                 refine_encoder: int | list[int] = 0, encoder_prior_ticks: float = 3.0,
                 refine_gear: bool | list[bool] = False, gear_prior_ticks: float = 2.0,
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
        self.n_enc = [int(v) for v in (refine_encoder if isinstance(refine_encoder, list | tuple) else [refine_encoder] * ng)]
        self.encoder_prior_ticks = float(encoder_prior_ticks)
        #: the image noise [px, per coordinate] the prior residuals are scaled by, so that a prior's
        #: weight against the corners is that of a sigma-normalised (Bayesian) problem; set by
        #: :meth:`solve` from its own residuals
        self.prior_sigma_px = 1.0
        # the gimbal gear's eccentricity (once per output turn; ISO 1328 runout: 0.01-0.04 deg,
        # ~1.4 ticks at most at 3:1): [c, s] per axis, with its own prior
        self.f_gear = flags(refine_gear, ng)
        self.gear_prior_ticks = float(gear_prior_ticks)
        self._gear0 = [np.array([(list(a.gear_fourier_ticks) or [0.0, 0.0]) for a in (g.model.pan, g.model.tilt)], float)
                       for g in gimbals]
        self._enc0 = []
        for gi, g in enumerate(gimbals):  # start values padded to the refined number of harmonics
            e0 = []
            for a in (g.model.pan, g.model.tilt):
                c = np.zeros((self.n_enc[gi], 2))
                have = np.asarray(a.encoder_fourier_ticks, float).reshape(-1, 2)[: self.n_enc[gi]]
                c[: len(have)] = have
                e0.append(c)
            self._enc0.append(e0)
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
                add(("intr", c), [f"cam{c}.{n}" for n in intrinsic_names(cameras[c])])
        self._bases = []
        for gi, g in enumerate(gimbals):
            m = g.model
            self._bases.append((_perp_basis(m.pan.omega), _perp_basis(m.tilt.omega)))
            if self.f_axes[gi]:
                add(("axes", gi), [f"g{gi}.pan.{n}" for n in ("w1", "w2", "q1", "q2")]
                    + [f"g{gi}.tilt.{n}" for n in ("w1", "w2", "q1", "q2")])
            if self.f_back[gi]:
                add(("back", gi), [f"g{gi}.pan.backlash", f"g{gi}.tilt.backlash"])
            if self.n_enc[gi]:
                add(("enc", gi), [f"g{gi}.{ax}.enc{n}{cs}" for ax in ("pan", "tilt")
                                  for n in range(1, self.n_enc[gi] + 1) for cs in ("c", "s")])
            if self.f_gear[gi]:
                add(("gear", gi), [f"g{gi}.{ax}.gear{cs}" for ax in ("pan", "tilt") for cs in ("c", "s")])
            if self.f_base[gi]:
                add(("base", gi), [f"g{gi}.base.{n}" for n in ("rx", "ry", "rz", "tx", "ty", "tz")])
        for o in range(len(objects)):
            if self.f_obj[o]:
                add(("obj", o), [f"obj{o}.{n}" for n in ("rx", "ry", "rz", "tx", "ty", "tz")])
        self.n = len(self.names)
        self._gsel = [np.flatnonzero((obs.gimbal == gi) & (obs.kind != FREE)) for gi in range(ng)]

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
        dist += d[4:]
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
                return dataclasses.replace(a, omega=w, q_m=q)

            pan = upd(pan, pe1, pe2, d[:4])
            tilt = upd(tilt, te1, te2, d[4:])
        ne = self.n_enc[gi]
        if ne:
            d = x[self.blocks[("enc", gi)]].reshape(2, ne, 2)
            pan = dataclasses.replace(pan, encoder_fourier_ticks=self._enc0[gi][0] + d[0])
            tilt = dataclasses.replace(tilt, encoder_fourier_ticks=self._enc0[gi][1] + d[1])
        if self.f_gear[gi]:
            d = self._gear0[gi] + x[self.blocks[("gear", gi)]].reshape(2, 2)
            pan = dataclasses.replace(pan, gear_fourier_ticks=d[0].tolist())
            tilt = dataclasses.replace(tilt, gear_fourier_ticks=d[1].tolist())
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
    def frame_poses(self, x: np.ndarray, *, objs: np.ndarray | None = None, only_gimbal: int | None = None,
                    base: np.ndarray | None = None) -> np.ndarray:
        """T_cam_obj (F, 4, 4) for every frame at parameters x.

        ``objs`` reuses already computed object poses; ``only_gimbal`` fills only that
        gimbal's frames into a copy of ``base`` (for the gimbal columns of the Jacobian).
        """
        ob = self.obs
        F = ob.n_frames
        if objs is None:
            objs = self.object_poses(x)
        if only_gimbal is None:
            T = np.zeros((F, 4, 4))
            free = ob.kind == FREE
            T[free] = objs[ob.obj[free]]
            gims = range(len(self.gimbals))
        else:
            T = base.copy()
            gims = [only_gimbal]
        for gi in gims:
            sel = self._gsel[gi]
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

    def object_poses(self, x: np.ndarray) -> np.ndarray:
        return np.stack([self.object_at(x, o) for o in range(len(self.objects))]) if self.objects else np.zeros((0, 4, 4))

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
        r = np.nan_to_num(r, nan=1e3).ravel()
        prior = self._encoder_prior(x)
        return np.concatenate([r, prior]) if len(prior) else r

    def _encoder_prior(self, x: np.ndarray) -> np.ndarray:
        """Prior residuals of the periodic-error coefficients (value / prior sigma, times the image
        noise ``prior_sigma_px``): the data sheet bounds the error (AS5045 INL: a few tenths of a
        degree at the horn) and a sweep over part of a horn turn leaves large opposite terms
        nearly unseen; without a prior they trade against the axis geometry. Scaled by the image
        noise, not by 1 px: the rendered views' corners are ~0.045 px noisy per coordinate, so an
        unscaled prior weighs ~500x too much and, along a weakly seen direction (a tilt's angle scale, i.e. the linear part of
        its gear's eccentricity over a partial turn, against the axis's distance from the camera
        times the boards' distance), pulls the terms to zero and the axis point by ~0.4 mm."""
        out = []
        for gi, ne in enumerate(self.n_enc):
            if ne:
                c = np.concatenate([e.ravel() for e in self._enc0[gi]]) + x[self.blocks[("enc", gi)]]
                out.append(c * (self.prior_sigma_px / self.encoder_prior_ticks))
        for gi, f in enumerate(self.f_gear):
            if f:
                out.append((self._gear0[gi].ravel() + x[self.blocks[("gear", gi)]]) * (self.prior_sigma_px / self.gear_prior_ticks))
        return np.concatenate(out) if out else np.zeros(0)

    def jacobian(self, x: np.ndarray) -> sp.csr_matrix:
        """Sparse Jacobian of :meth:`residuals` (2N, n).

        Projection, distortion and intrinsics derivatives are analytic; object-pose columns are
        analytic through ``p_cam = A (R P + t)``; gimbal columns (axes, backlash, base) use
        central differences of the per-frame poses only (a few dozen cheap evaluations), chained
        through the analytic projection Jacobian.
        """
        ob = self.obs
        N = len(ob.frame)
        objs_x = self.object_poses(x)
        T = self.frame_poses(x, objs=objs_x)
        Tf = T[ob.frame]
        p = np.einsum("nij,nj->ni", Tf[:, :3, :3], ob.P_obj_m) + Tf[:, :3, 3]
        cam_pt = ob.cam[ob.frame]
        J_uv_p = np.zeros((N, 2, 3))
        rows_all, cols_all, vals_all = [], [], []

        def put(pts, col, d_uv):  # d_uv (len(pts), 2)
            rows_all.append(np.concatenate([2 * pts, 2 * pts + 1]))
            cols_all.append(np.full(2 * len(pts), col))
            vals_all.append(np.concatenate([d_uv[:, 0], d_uv[:, 1]]))

        for c in range(len(self.cameras)):
            sel = np.flatnonzero(cam_pt == c)
            if len(sel) == 0:
                continue
            cam = self.camera_at(x, c)
            k1, k2, p1, p2, k3 = (list(cam.dist) + [0.0] * 5)[:5]
            fx, fy = cam.K[0, 0], cam.K[1, 1]
            P = p[sel]
            z = P[:, 2]
            xx, yy = P[:, 0] / z, P[:, 1] / z
            r2 = xx * xx + yy * yy
            rad = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
            dR = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
            xd = xx * rad + 2 * p1 * xx * yy + p2 * (r2 + 2 * xx * xx)
            yd = yy * rad + p1 * (r2 + 2 * yy * yy) + 2 * p2 * xx * yy
            a = rad + 2 * xx * xx * dR + 2 * p1 * yy + 6 * p2 * xx
            b = 2 * xx * yy * dR + 2 * p1 * xx + 2 * p2 * yy
            d = rad + 2 * yy * yy * dR + 6 * p1 * yy + 2 * p2 * xx
            # d(uv)/d(x, y) = diag(fx, fy) @ [[a, b], [b, d]]; d(x, y)/dp = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
            iz = 1 / z
            J_uv_p[sel, 0, 0] = fx * a * iz
            J_uv_p[sel, 0, 1] = fx * b * iz
            J_uv_p[sel, 0, 2] = -fx * (a * xx + b * yy) * iz
            J_uv_p[sel, 1, 0] = fy * b * iz
            J_uv_p[sel, 1, 1] = fy * d * iz
            J_uv_p[sel, 1, 2] = -fy * (b * xx + d * yy) * iz
            n_int = self.blocks[("intr", c)].stop - self.blocks[("intr", c)].start if self.f_intr[c] else 0
            rich = (len(cam.dist) > 5 and bool(np.any(np.asarray(cam.dist[5:]) != 0))) or n_int > len(INTRINSIC_NAMES)
            if rich:
                # rational / thin-prism terms (the 8- and 12-coefficient lens models): the formulas
                # above are the 5-coefficient model's; central differences of the full projection
                for k in range(3):
                    dp = np.zeros(3)
                    dp[k] = 1e-6
                    J_uv_p[sel, :, k] = (cam.project(P + dp) - cam.project(P - dp)) / 2e-6
            if self.f_intr[c] and rich:
                c0 = self.blocks[("intr", c)].start
                for k in range(n_int):
                    hk = 1e-3 if k < 4 else 1e-7
                    xp, xm = x.copy(), x.copy()
                    xp[c0 + k] += hk
                    xm[c0 + k] -= hk
                    put(sel, c0 + k, (self.camera_at(xp, c).project(P) - self.camera_at(xm, c).project(P)) / (2 * hk))
            elif self.f_intr[c]:
                c0 = self.blocks[("intr", c)].start
                zero = np.zeros(len(sel))
                one = np.ones(len(sel))
                derivs = [
                    np.stack([xd, zero], 1), np.stack([zero, yd], 1), np.stack([one, zero], 1), np.stack([zero, one], 1),
                    np.stack([fx * xx * r2, fy * yy * r2], 1), np.stack([fx * xx * r2**2, fy * yy * r2**2], 1),
                    np.stack([fx * 2 * xx * yy, fy * (r2 + 2 * yy * yy)], 1),
                    np.stack([fx * (r2 + 2 * xx * xx), fy * 2 * xx * yy], 1),
                    np.stack([fx * xx * r2**3, fy * yy * r2**3], 1),
                ]
                for k, dv in enumerate(derivs):
                    put(sel, c0 + k, dv)
        # object pose columns: p_cam = A (R P + t), R' = exp(dr) R0, t' = t0 + dt
        objs = objs_x
        for o in range(len(self.objects)):
            if ("obj", o) not in self.blocks:
                continue
            c0 = self.blocks[("obj", o)].start
            pts = np.flatnonzero(ob.obj[ob.frame] == o)
            if len(pts) == 0:
                continue
            To = objs[o]
            A = Tf[pts, :3, :3] @ To[:3, :3].T  # rotation of T_cam_obj times R_obj^-1
            RP = ob.P_obj_m[pts] @ To[:3, :3].T  # R0 P in the object's parent frame
            Juv = J_uv_p[pts]
            JA = np.einsum("nij,njk->nik", Juv, A)  # (n, 2, 3)
            # d/d dr of A (exp(dr) RP) = -A [RP]x
            sk = np.zeros((len(pts), 3, 3))
            sk[:, 0, 1], sk[:, 0, 2] = -RP[:, 2], RP[:, 1]
            sk[:, 1, 0], sk[:, 1, 2] = RP[:, 2], -RP[:, 0]
            sk[:, 2, 0], sk[:, 2, 1] = -RP[:, 1], RP[:, 0]
            Jr = -np.einsum("nij,njk->nik", JA, sk)
            for k in range(3):
                put(pts, c0 + k, Jr[:, :, k])
                put(pts, c0 + 3 + k, JA[:, :, k])
        # gimbal columns: central differences of the frame poses
        for key in list(self.blocks):
            if key[0] not in ("axes", "back", "base", "enc", "gear"):
                continue
            gi = key[1]
            frames = np.flatnonzero((ob.gimbal == gi) & (ob.kind != FREE) & ((ob.kind == WORLD) | (key[0] != "base")))
            if len(frames) == 0:
                continue
            pts = np.flatnonzero(np.isin(ob.frame, frames))
            Pobj = ob.P_obj_m[pts]
            fr = ob.frame[pts]
            for col in range(self.blocks[key].start, self.blocks[key].stop):
                h = 1e-6
                xp, xm = x.copy(), x.copy()
                xp[col] += h
                xm[col] -= h
                Tp = self.frame_poses(xp, objs=objs_x, only_gimbal=gi, base=T)
                Tm = self.frame_poses(xm, objs=objs_x, only_gimbal=gi, base=T)
                dp = (np.einsum("nij,nj->ni", Tp[fr, :3, :3] - Tm[fr, :3, :3], Pobj) + Tp[fr, :3, 3] - Tm[fr, :3, 3]) / (2 * h)
                put(pts, col, np.einsum("nij,nj->ni", J_uv_p[pts], dp))
        n_prior = 0
        for gi, ne in enumerate(self.n_enc):
            if ne:
                blk = self.blocks[("enc", gi)]
                k = blk.stop - blk.start
                rows_all.append(2 * N + n_prior + np.arange(k))
                cols_all.append(np.arange(blk.start, blk.stop))
                vals_all.append(np.full(k, self.prior_sigma_px / self.encoder_prior_ticks))
                n_prior += k
        for gi, f in enumerate(self.f_gear):
            if f:
                blk = self.blocks[("gear", gi)]
                rows_all.append(2 * N + n_prior + np.arange(4))
                cols_all.append(np.arange(blk.start, blk.stop))
                vals_all.append(np.full(4, self.prior_sigma_px / self.gear_prior_ticks))
                n_prior += 4
        rows = np.concatenate(rows_all) if rows_all else np.zeros(0, int)
        cols = np.concatenate(cols_all) if cols_all else np.zeros(0, int)
        vals = np.concatenate(vals_all) if vals_all else np.zeros(0)
        vals = np.nan_to_num(vals)
        return sp.csr_matrix((vals, (rows, cols)), shape=(2 * N + n_prior, self.n))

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
                for key in ("axes", "back", "enc", "gear"):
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
        S = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(2 * len(ob.frame), self.n))
        enc = [np.arange(self.blocks[("enc", gi)].start, self.blocks[("enc", gi)].stop)
               for gi, ne in enumerate(self.n_enc) if ne]
        enc += [np.arange(self.blocks[("gear", gi)].start, self.blocks[("gear", gi)].stop)
                for gi, f in enumerate(self.f_gear) if f]
        if enc:
            c = np.concatenate(enc)
            S = sp.vstack([S, sp.csr_matrix((np.ones(len(c)), (np.arange(len(c)), c)), shape=(len(c), self.n))]).tocsr()
        return S

    def solve(self, *, loss: str = "soft_l1", f_scale_px: float = 1.0, max_nfev: int = 200,
              verbose: int = 0, analytic: bool = True) -> BundleResult:
        if self.n == 0:
            raise EstimationError("bundle adjustment: no free parameters")
        m = 2 * len(self.obs.frame)
        if m <= self.n:
            raise EstimationError(f"bundle adjustment: {m} residuals cannot determine {self.n} parameters")
        N2 = 2 * len(self.obs.frame)

        def minimize(x0):
            if analytic:
                return levenberg_marquardt(self.residuals, self.jacobian, x0, f_scale=f_scale_px,
                                           robust=loss != "linear", max_iter=max_nfev)
            return least_squares(self.residuals, x0, jac_sparsity=self.sparsity(), method="trf",
                                 loss=loss, f_scale=f_scale_px, x_scale="jac", tr_solver="lsmr",
                                 max_nfev=max_nfev, verbose=verbose)

        self.prior_sigma_px = 1.0
        res = minimize(np.zeros(self.n))
        if len(res.fun) > N2:  # priors: weigh them against the image noise the data show, then solve again
            rn0 = np.linalg.norm(res.fun[:N2].reshape(-1, 2), axis=1)
            self.prior_sigma_px = float(np.median(rn0) / np.sqrt(2 * np.log(2))) or 1.0  # Rayleigh median
            res = minimize(res.x)
        r = res.fun[:N2].reshape(-1, 2)
        rn = np.linalg.norm(r, axis=1)
        # robust scale from the median absolute residual; inliers within 5 sigma
        sigma = 1.4826 * np.median(rn) / np.sqrt(2 * np.log(2)) if len(rn) else 0.0
        inl = rn < max(5 * sigma, 1e-9)
        rms = float(np.sqrt(np.mean(rn[inl] ** 2))) if np.any(inl) else float("nan")
        J = res.jac
        J = J.tocsr() if sp.issparse(J) else sp.csr_matrix(np.asarray(J))
        Jin = J[:N2][np.repeat(inl, 2)]
        Jp = J[N2:]
        JTJ = (Jin.T @ Jin).toarray() + (Jp.T @ Jp).toarray()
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
