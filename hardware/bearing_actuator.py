"""The cascaded bidirectional rack-and-pinion actuator of seed 000 (BINOv2), section II.

Kinematics (one stepper drives the base pinion; cables drive the upper tiers):

* ``x_p(n) = (2n - 1) x_p(1)`` pinion of tier n, ``x_r(n) = 2 (n - 1) x_p(1)`` rack of tier n;
  the camera rides on the n-th (top) pinion.
* Horizontal coverage ``W_max = L_max + W_w`` (camera travel plus one field of view), and
  ``L_max = n L_base`` (the seed: "twice the length of the base rack" for two tiers). With
  ``x_p(n) = (2n-1) x_p(1)`` the base pinion therefore travels ``L_max / (2n - 1)`` end to end,
  centred on the home position.
* Eq 10, base-pinion step between images for a wanted overlap:
  ``b_base = W_w (1 - O_desired) / (2n - 1)``; the camera moves ``(2n - 1) b_base``.

Statics (eqs 7-9): ``F_drive = mu_s g / cos(theta) [sum_{i=2..n} (m_p(i) + m_r(i)) + m_p(1)]``,
``F_drive = eta tau_m / (r_mp r_m)`` and so
``tau_m >= r_mp r_m mu_s g [...] / (eta cos(theta))``.

The seed's inputs (mu_s 0.2, r_m 5.2 mm, r_mp 1.625, eta 0.6, theta 30 deg, safety factor
2.25, 0.167 kg of racks and pinions) give 0.0120 N m by eq 9, not the printed 0.01028 N m;
that figure needs 0.143 kg, so the 0.167 kg probably includes the base rack, which eq 9 leaves
out. :func:`seed_torque_check` prints both numbers.

Units: metres, kilograms, newtons, N m, radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.errors import InputError

G_M_S2 = 9.80665

#: Seed 000, section II-A and IV-A.
SEED_MU_S = 0.2
SEED_R_M_M = 0.0052
SEED_R_MP = 1.625
SEED_ETA = 0.6
SEED_THETA_RAD = np.deg2rad(30.0)
SEED_SAFETY = 2.25
SEED_MASS_KG = 0.167
SEED_PRINTED_TORQUE_NM = 0.01028


def pinion_displacement_m(x_p1_m, tier: int):
    """``x_p(n) = (2n - 1) x_p(1)``: displacement of the tier-``n`` pinion [m]."""
    _tier(tier)
    return (2 * tier - 1) * np.asarray(x_p1_m, dtype=float)


def rack_displacement_m(x_p1_m, tier: int):
    """``x_r(n) = 2 (n - 1) x_p(1)``: displacement of the tier-``n`` rack [m]."""
    _tier(tier)
    return 2 * (tier - 1) * np.asarray(x_p1_m, dtype=float)


def _tier(n: int) -> int:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise InputError(f"tier / n_tiers must be an integer >= 1, got {n!r}")
    return int(n)


def base_baseline_m(fov_width_m: float, overlap: float, n_tiers: int) -> float:
    """Eq 10: base-pinion travel between images, ``W_w (1 - O) / (2n - 1)`` [m]."""
    if not 0.0 <= overlap < 1.0:
        raise InputError(f"overlap must be in [0, 1), got {overlap}")
    if not fov_width_m > 0:
        raise InputError(f"horizontal field of view W_w must be positive, got {fov_width_m} m")
    return float(fov_width_m) * (1.0 - overlap) / (2 * _tier(n_tiers) - 1)


def overlap_for_camera_step(fov_width_m: float, camera_step_m: float) -> float:
    """Overlap of two images whose camera centres are ``camera_step_m`` apart (inverse of eq 10)."""
    return 1.0 - abs(camera_step_m) / fov_width_m


def fov_width_m(distance_m: float, sensor_width_px: int, fx_px: float) -> float:
    """Horizontal field of view ``W_w`` of a pinhole camera at a working distance [m]."""
    return float(distance_m) * sensor_width_px / fx_px


def seen_arc_deg(travel_m: float, distance_m: float, radius_m: float, half_fov_rad: float,
                 max_incidence_deg: float = 90.0, n_positions: int = 101) -> float:
    """Half-width [deg, from the front] of a vertical cylinder's side that a camera sweeping
    ``travel_m`` parallel to it, ``distance_m`` from its front, sees: the points in front of the
    limb, inside the horizontal half field of view, at incidence <= ``max_incidence_deg`` from
    at least one position (top view, camera centred on the cylinder).

    This is what the seed's FOV extension buys (section II: the cascaded actuator's cloud "is
    closer to a semicircle curvature"): ``W_max = L_max + W_w`` lets the camera see round the sides.
    """
    if not (travel_m >= 0 and distance_m > 0 and radius_m > 0 and 0 < half_fov_rad < np.pi / 2):
        raise InputError(f"seen_arc_deg: bad geometry (travel {travel_m}, distance {distance_m}, "
                         f"radius {radius_m}, half FOV {half_fov_rad})")
    th = np.radians(np.arange(0.0, 180.0, 0.1))
    p = np.c_[np.sin(th), -np.cos(th)] * radius_m
    seen = np.zeros(len(th), bool)
    for c in np.linspace(-travel_m / 2, travel_m / 2, n_positions):
        v = np.array([c, -(radius_m + distance_m)]) - p
        v /= np.linalg.norm(v, axis=1)[:, None]
        cos_inc = np.einsum("ij,ij->i", p / radius_m, v)
        off_axis = np.abs(np.arctan2(-v[:, 0], -v[:, 1]))
        seen |= (cos_inc > np.cos(np.radians(max_incidence_deg))) & (off_axis < half_fov_rad)
    return float(np.degrees(th[seen].max())) if seen.any() else 0.0


def drive_force_n(m_pinions_kg, m_racks_kg, mu_s: float, theta_rad: float) -> float:
    """Eq 7: force on the base pinion, ``mu_s g / cos(theta) [sum_{i>=2}(m_p + m_r) + m_p(1)]`` [N].

    ``m_pinions_kg[0]`` is the base pinion block; ``m_racks_kg[0]`` (the base rack, fixed to the
    frame) is not moved and does not enter the sum.
    """
    mp = np.asarray(m_pinions_kg, dtype=float).ravel()
    mr = np.asarray(m_racks_kg, dtype=float).ravel()
    if len(mp) < 1 or len(mp) != len(mr):
        raise InputError(f"need one pinion and one rack mass per tier, got {len(mp)} and {len(mr)}")
    if np.any(mp < 0) or np.any(mr < 0):
        raise InputError("masses must be >= 0 kg")
    moved = float(mp[1:].sum() + mr[1:].sum() + mp[0])
    return mu_s * G_M_S2 * moved / np.cos(theta_rad)


def force_from_motor_torque_n(tau_m_nm: float, eta: float, r_mp: float, r_m_m: float) -> float:
    """Eq 8: ``F_drive = eta tau_m / (r_mp r_m)`` [N]."""
    return eta * tau_m_nm / (r_mp * r_m_m)


def min_motor_torque_nm(moved_mass_kg: float, mu_s: float, r_m_m: float, r_mp: float, eta: float,
                        theta_rad: float, safety: float = 1.0) -> float:
    """Eq 9 times a safety factor: ``safety r_mp r_m mu_s g M / (eta cos(theta))`` [N m].

    ``moved_mass_kg`` is the bracket of eq 7, ``sum_{i=2..n}(m_p(i) + m_r(i)) + m_p(1)``.
    """
    if not (eta > 0 and np.cos(theta_rad) > 0 and moved_mass_kg >= 0):
        raise InputError(f"eq 9 needs eta > 0, |theta| < 90 deg and mass >= 0, got {eta}, {theta_rad}, {moved_mass_kg}")
    return safety * r_mp * r_m_m * mu_s * G_M_S2 * moved_mass_kg / (eta * np.cos(theta_rad))


def seed_torque_check() -> dict:
    """Eq 9 with the seed's inputs, next to the printed value and the mass that value implies."""
    args = (SEED_MU_S, SEED_R_M_M, SEED_R_MP, SEED_ETA, SEED_THETA_RAD, SEED_SAFETY)
    tau = min_motor_torque_nm(SEED_MASS_KG, *args)
    per_kg = min_motor_torque_nm(1.0, *args)
    return {"mass_kg": SEED_MASS_KG, "eq9_torque_nm": tau, "printed_torque_nm": SEED_PRINTED_TORQUE_NM,
            "mass_implied_by_printed_kg": SEED_PRINTED_TORQUE_NM / per_kg}


@dataclass(frozen=True)
class CascadedActuator:
    """Nominal geometry and drive of a cascaded actuator (what its data sheet gives).

    Attributes
    ----------
    n_tiers : number of rack tiers (seed: 2).
    travel_m : ``L_max``, end-to-end travel of the camera (top pinion) [m] (seed: 0.510).
    motor_gear_radius_m : ``r_m``; the base pinion moves ``2 pi r_m`` per motor revolution.
    steps_per_rev : stepper (micro)steps per motor revolution.
    """

    n_tiers: int = 2
    travel_m: float = 0.510
    motor_gear_radius_m: float = SEED_R_M_M
    steps_per_rev: int = 3200

    def __post_init__(self) -> None:
        _tier(self.n_tiers)
        if not (self.travel_m > 0 and self.motor_gear_radius_m > 0 and self.steps_per_rev > 0):
            raise InputError("actuator travel, motor gear radius and steps per revolution must be positive")

    @property
    def base_rack_length_m(self) -> float:
        """``L_base = L_max / n``."""
        return self.travel_m / self.n_tiers

    @property
    def base_step_m(self) -> float:
        """Base-pinion travel of one motor step [m]."""
        return 2 * np.pi * self.motor_gear_radius_m / self.steps_per_rev

    @property
    def max_steps(self) -> int:
        """Largest |step count| from the centred home position."""
        return int(np.floor(self.travel_m / (2 * (2 * self.n_tiers - 1)) / self.base_step_m))

    def camera_position_m(self, steps) -> np.ndarray:
        """Nominal camera displacement along the rail for a step count (home = 0) [m]."""
        return pinion_displacement_m(np.asarray(steps, dtype=float) * self.base_step_m, self.n_tiers)

    def steps_for_camera_m(self, camera_m) -> np.ndarray:
        """Step counts (int) that put the camera nearest to ``camera_m`` [m]."""
        x_p1 = np.asarray(camera_m, dtype=float) / (2 * self.n_tiers - 1)
        return np.round(x_p1 / self.base_step_m).astype(int)

    def coverage_m(self, fov_width_m: float) -> float:
        """``W_max = L_max + W_w`` [m]."""
        return self.travel_m + fov_width_m

    def to_dict(self) -> dict:
        return {"n_tiers": self.n_tiers, "travel_m": self.travel_m,
                "motor_gear_radius_m": self.motor_gear_radius_m, "steps_per_rev": self.steps_per_rev}

    @classmethod
    def from_dict(cls, d: dict) -> CascadedActuator:
        try:
            return cls(int(d["n_tiers"]), float(d["travel_m"]), float(d["motor_gear_radius_m"]),
                       int(d["steps_per_rev"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"actuator: bad or missing field ({exc})") from None


def capture_steps(actuator: CascadedActuator, fov_width_m: float, overlap: float) -> np.ndarray:
    """Step counts of a capture sweep over the whole travel with at least ``overlap`` (eq 10).

    The sweep is symmetric about home and its camera spacing is the largest that keeps the
    wanted overlap and covers the travel in whole steps.
    """
    b_base = base_baseline_m(fov_width_m, overlap, actuator.n_tiers)
    half = actuator.max_steps
    n_gaps = max(1, int(np.ceil(2 * half * actuator.base_step_m / b_base)))
    return np.round(np.linspace(-half, half, n_gaps + 1)).astype(int)
