"""Bundle adjustment of the CNC stations and the arch mountings from feature tracks, with the
rig file's error magnitudes as pose priors.

The arch is rigid and rides the CNC, so the true pose of camera j at station s is

    T_world_cam[s, j] = Trans(delta_s) @ T_nominal[s, j] @ exp(L_j alpha + mu_j)

with ``delta_s`` (3) the CNC's error at station s (world frame: positioning along x,
straightness across y and z), ``alpha`` (6) the arch's error on the carriage (a twist about
the arch centre, carried into camera j's frame by the adjoint ``L_j``) and ``mu_j`` (6) camera
j's error on the arch (its own frame). This is exactly how the simulator draws the errors
(``hardware.sim.rail_bench.true_poses``), but it is also simply the physics of the build.

The unknowns are those 6 + 6 n_cameras + 3 n_stations pose parameters and one 3-D point per
feature track; the residuals are the reprojection errors of the tracks (undistorted normalised
coordinates times the focal length, divided by the pixel noise) and one prior residual per pose
parameter (value / stated sigma, from ``errors`` in the rig file). The priors fix the gauge: a
rigid motion and a scale of everything, which no image can see (the CNC's stated repeatability
fixes the scale). Pose parameters are solved in units of their sigma, so the problem is well
scaled. The points are eliminated by variable projection (``_Problem``); SciPy's
``least_squares`` (trust-region reflective, analytic Jacobian) runs twice: from the nominal
poses, then without the observations beyond 3.5 robust sigmas, with the pixel noise
re-estimated from the residuals.

Units: m, rad.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from inspection.rail.tracks import Tracks
from vision.transforms import adjoint, exp_se3, invert_T, make_T, skew


@dataclass(frozen=True)
class PosePriors:
    """1-sigma error magnitudes of the build (the rig file's ``errors``)."""

    cnc_position_m: float = 2e-5
    cnc_straightness_m: float = 2e-5
    arch_rotation_rad: float = np.deg2rad(0.2)
    arch_position_m: float = 5e-4
    camera_rotation_rad: float = np.deg2rad(0.2)
    camera_position_m: float = 3e-4

    @classmethod
    def from_errors(cls, e: dict) -> PosePriors:
        floor = 1e-7  # a stated 0 means "exact": keep it so, without a singular prior
        g = lambda k, d: max(floor, float(e.get(k, d)))  # noqa: E731
        return cls(g("cnc_position_sigma_m", 2e-5), g("cnc_straightness_sigma_m", 2e-5),
                   np.deg2rad(g("arch_rotation_sigma_deg", 0.2)), g("arch_position_sigma_m", 5e-4),
                   np.deg2rad(g("camera_rotation_sigma_deg", 0.2)), g("camera_position_sigma_m", 3e-4))


@dataclass(frozen=True, eq=False)
class PoseAdjustment:
    """Result of :func:`adjust_poses`."""

    T_world_cam: np.ndarray  # (n_stations, n_cameras, 4, 4) refined poses
    station_shift_m: np.ndarray  # (n_stations, 3) delta_s
    arch_twist: np.ndarray  # (6,) alpha [omega, v]
    camera_twist: np.ndarray  # (n_cameras, 6) L_j alpha + mu_j, the whole mounting correction
    rms_before_px: float
    rms_after_px: float
    observations: int
    tracks: int
    iterations: int
    seconds: float

    def summary(self) -> dict:
        return {"rms_before_px": self.rms_before_px, "rms_after_px": self.rms_after_px,
                "observations": self.observations, "tracks": self.tracks, "iterations": self.iterations,
                "station_shift_um_rms": (np.sqrt(np.mean(self.station_shift_m**2, 0)) * 1e6).tolist(),
                "camera_rotation_mrad": (np.linalg.norm(self.camera_twist[:, :3], axis=1) * 1e3).tolist(),
                "camera_shift_mm": (np.linalg.norm(self.camera_twist[:, 3:], axis=1) * 1e3).tolist(),
                "seconds": self.seconds}


class _Problem:
    """Reprojection residuals of the scaled pose vector
    c = [alpha / s_a (6), mu_j / s_c (6 per camera), delta_s / s_d (3 per station)], with the
    track points eliminated (variable projection): for given poses every point is moved to its
    own least-squares optimum (Gauss-Newton on its 3 coordinates), and the Jacobian is the pose
    Jacobian projected onto the complement of the point Jacobians (Kaufman's form). This leaves
    a dense 2 n_obs x (6 + 6 n_cameras + 3 n_stations) problem; the sparse formulation with the
    points as unknowns (LSMR) was ~10x slower on synthetic tracks and had not converged in 30
    evaluations."""

    def __init__(self, tracks: Tracks, T_nominal: np.ndarray, arch_centre_m: np.ndarray, priors: PosePriors,
                 f_px: float, sigma_px: float):
        self.n_st, self.n_cam = T_nominal.shape[:2]
        self.T_nom = T_nominal
        self.view, self.point, self.xy = tracks.view, tracks.point, tracks.xy_n
        self.X = np.array(tracks.p_world_m, float)  # warm start of the inner point solve
        self.n_pts = len(self.X)
        p = priors
        self.s_a = np.r_[np.full(3, p.arch_rotation_rad), np.full(3, p.arch_position_m)]
        self.s_c = np.r_[np.full(3, p.camera_rotation_rad), np.full(3, p.camera_position_m)]
        self.s_d = np.r_[p.cnc_position_m, p.cnc_straightness_m, p.cnc_straightness_m]
        # L_j: the arch twist (about the arch centre, world axes) seen in camera j's frame.
        T_cc = [invert_T(make_T(t=arch_centre_m)) @ T_nominal[0, j] for j in range(self.n_cam)]
        self.L = np.stack([adjoint(invert_T(T)) for T in T_cc])
        self.f, self.w = f_px, f_px / sigma_px
        self.n = 6 + 6 * self.n_cam + 3 * self.n_st
        s, j = self.view[:, 0], self.view[:, 1]
        self.cols = np.concatenate([np.tile(np.arange(6), (len(s), 1)), 6 + 6 * j[:, None] + np.arange(6),
                                    6 + 6 * self.n_cam + 3 * s[:, None] + np.arange(3)], 1)  # (n_obs, 15)
        self._cache: tuple | None = None

    def poses(self, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a = c[:6] * self.s_a
        mu = c[6:6 + 6 * self.n_cam].reshape(-1, 6) * self.s_c
        d = c[6 + 6 * self.n_cam:].reshape(-1, 3) * self.s_d
        xi = np.einsum("jab,b->ja", self.L, a) + mu
        T = self.T_nom @ exp_se3(xi)[None]
        T[..., :3, 3] += d[:, None, :]
        return T, xi, d

    def _linearise(self, T, X):
        """Residuals (n, 2) [sigma units], point Jacobian (n, 2, 3) [per m] and the rest."""
        Tv = T[self.view[:, 0], self.view[:, 1]]
        R = Tv[:, :3, :3]
        pc = np.einsum("nji,nj->ni", R, X[self.point] - Tv[:, :3, 3])
        z = pc[:, 2]
        r = self.w * (pc[:, :2] / z[:, None] - self.xy)
        P = np.zeros((len(z), 2, 3))
        P[:, 0, 0] = P[:, 1, 1] = self.w / z
        P[:, :, 2] = -self.w * pc[:, :2] / z[:, None] ** 2
        return r, P @ np.transpose(R, (0, 2, 1)), P, pc

    def _sum_per_point(self, v):
        out = np.zeros((self.n_pts,) + v.shape[1:])
        np.add.at(out, self.point, v)
        return out

    def _solve_points(self, T, iterations: int = 3):
        X = self.X.copy()
        for _ in range(iterations):
            r, JX, _, _ = self._linearise(T, X)
            H = self._sum_per_point(np.einsum("nki,nkj->nij", JX, JX)) + 1e-9 * np.eye(3)
            g = self._sum_per_point(np.einsum("nki,nk->ni", JX, r))
            X = X - np.linalg.solve(H, g[..., None])[..., 0]
        r, JX, P, pc = self._linearise(T, X)
        H = self._sum_per_point(np.einsum("nki,nkj->nij", JX, JX)) + 1e-9 * np.eye(3)
        return X, r, JX, P, pc, H

    def _state(self, c):
        if self._cache is None or not np.array_equal(self._cache[0], c):
            T, _, _ = self.poses(c)
            self._cache = (c.copy(), T, *self._solve_points(T))
        return self._cache[1:]

    def residuals(self, c) -> np.ndarray:
        _, X, r, *_ = self._state(c)
        self.X = X  # warm start for the next evaluation
        return np.r_[r.ravel(), c]

    def jacobian(self, c) -> np.ndarray:
        _, X, r, JX, P, pc, H = self._state(c)
        n_obs = len(r)
        # Right perturbation of the camera pose: p_cam' = p_cam + [p_cam]x omega - v.
        J_xi = np.concatenate([skew(pc), -np.broadcast_to(np.eye(3), pc.shape + (3,))], 2)
        PJ = P @ J_xi
        blocks = np.concatenate([PJ @ self.L[self.view[:, 1]] * self.s_a, PJ * self.s_c, -JX * self.s_d], 2)
        Jc = np.zeros((n_obs, 2, self.n))
        idx = np.arange(n_obs)[:, None]
        Jc[idx, 0, self.cols] = blocks[:, 0]
        Jc[idx, 1, self.cols] = blocks[:, 1]
        # Variable projection: the points follow the poses, dX/dc = -H^-1 sum(JX^T Jc).
        M = self._sum_per_point(np.einsum("nki,nkc->nic", JX, Jc))
        dX = -np.linalg.solve(H, M)
        J = Jc + np.einsum("nki,nic->nkc", JX, dX[self.point])
        return np.vstack([J.reshape(2 * n_obs, self.n), np.eye(self.n)])

    def reprojection_px(self, c) -> np.ndarray:
        _, _, r, *_ = self._state(c)
        return np.linalg.norm(r, axis=1) * self.f / self.w


def _subset(tracks: Tracks, keep: np.ndarray, p_world_m: np.ndarray) -> Tracks:
    """The kept observations, without the tracks left with fewer than two."""
    cnt = np.bincount(tracks.point[keep], minlength=len(p_world_m))
    keep = keep & (cnt[tracks.point] >= 2)
    pts = np.flatnonzero(cnt >= 2)
    remap = np.full(len(p_world_m), -1)
    remap[pts] = np.arange(len(pts))
    return Tracks(tracks.view[keep], remap[tracks.point[keep]], tracks.xy_n[keep], p_world_m[pts], tracks.pairs)


def adjust_poses(tracks: Tracks, T_nominal: np.ndarray, arch_centre_m: np.ndarray, priors: PosePriors,
                 f_px: float, sigma_px: float = 0.5, max_nfev: int = 20) -> PoseAdjustment:
    """MAP estimate of the station and mounting errors (see the module docstring).

    ``arch_centre_m``: the nominal arch centre at station 0 (the point the arch twist turns
    about); ``sigma_px``: the feature position noise at full resolution (weights the data
    against the priors; re-estimated from the residuals before the second pass)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):  # tall-thin linear algebra: BLAS threads only spin on a shared machine
        return _adjust(tracks, T_nominal, arch_centre_m, priors, f_px, sigma_px, max_nfev)


def _adjust(tracks, T_nominal, arch_centre_m, priors, f_px, sigma_px, max_nfev) -> PoseAdjustment:
    t0 = time.perf_counter()
    prob = _Problem(tracks, T_nominal, arch_centre_m, priors, f_px, sigma_px)
    c = np.zeros(prob.n)
    before = float(np.sqrt(np.mean(prob.reprojection_px(c) ** 2)))
    sol = least_squares(prob.residuals, c, jac=prob.jacobian, method="trf", max_nfev=max_nfev)
    n_it = sol.nfev
    err = prob.reprojection_px(sol.x)
    sigma = max(0.05, float(np.median(err)) / 1.1774)  # per axis: the median of |2-D gaussian| is 1.1774 sigma
    keep = err < 3.5 * sigma
    sub = _subset(tracks, keep, prob.X)
    prob = _Problem(sub, T_nominal, arch_centre_m, priors, f_px, sigma)
    sol = least_squares(prob.residuals, sol.x, jac=prob.jacobian, method="trf", max_nfev=max_nfev)
    n_it += sol.nfev
    after = float(np.sqrt(np.mean(prob.reprojection_px(sol.x) ** 2)))
    T, xi, d = prob.poses(sol.x)
    return PoseAdjustment(T, d, sol.x[:6] * prob.s_a, xi, before, after, len(sub.point), sub.n_tracks, n_it,
                          time.perf_counter() - t0)
