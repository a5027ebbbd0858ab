"""Seed 000 eqs 7-10 and the cascaded kinematics against hand-computed numbers."""

import numpy as np
import pytest

from hardware.bearing_actuator import (
    CascadedActuator,
    base_baseline_m,
    capture_steps,
    drive_force_n,
    force_from_motor_torque_n,
    min_motor_torque_nm,
    pinion_displacement_m,
    rack_displacement_m,
    seed_torque_check,
    seen_arc_deg,
)
from vision.errors import InputError


def test_cascade_kinematics():
    # x_p(n) = (2n-1) x_p(1), x_r(n) = 2(n-1) x_p(1).
    assert pinion_displacement_m(0.01, 1) == pytest.approx(0.01)
    assert pinion_displacement_m(0.01, 2) == pytest.approx(0.03)
    assert pinion_displacement_m(0.01, 3) == pytest.approx(0.05)
    assert rack_displacement_m(0.01, 1) == 0.0
    assert rack_displacement_m(0.01, 2) == pytest.approx(0.02)
    with pytest.raises(InputError):
        pinion_displacement_m(0.01, 0)


def test_eq10_baseline():
    # 184 mm field of view, 70 % overlap, 2 tiers: 184 * 0.3 / 3 = 18.4 mm of base-pinion travel.
    assert base_baseline_m(0.184, 0.7, 2) == pytest.approx(0.0184)
    assert base_baseline_m(0.184, 0.7, 1) == pytest.approx(0.0552)
    with pytest.raises(InputError, match="overlap"):
        base_baseline_m(0.184, 1.0, 2)


def test_eq7_eq8_forces():
    # Moved masses: pinions 2..n + racks 2..n + base pinion = 0.02 + 0.04 + 0.03 kg.
    f = drive_force_n([0.03, 0.02], [0.05, 0.04], mu_s=0.2, theta_rad=np.deg2rad(30))
    assert f == pytest.approx(0.2 * 9.80665 * 0.09 / np.cos(np.deg2rad(30)))
    assert f == pytest.approx(0.203827, abs=1e-6)
    # Eq 8: F = eta tau / (r_mp r_m) = 0.6 * 0.01 / (1.625 * 0.0052).
    assert force_from_motor_torque_n(0.01, 0.6, 1.625, 0.0052) == pytest.approx(0.710059, abs=1e-6)


def test_eq9_seed_numbers():
    tau = min_motor_torque_nm(0.167, 0.2, 0.0052, 1.625, 0.6, np.deg2rad(30), safety=2.25)
    # 2.25 * 1.625 * 0.0052 * 0.2 * 9.80665 * 0.167 / (0.6 * cos 30 deg)
    assert tau == pytest.approx(0.011985, abs=2e-6)
    chk = seed_torque_check()
    assert chk["eq9_torque_nm"] == pytest.approx(tau)
    assert chk["printed_torque_nm"] == 0.01028
    assert chk["mass_implied_by_printed_kg"] == pytest.approx(0.1432, abs=5e-4)
    # Eq 9 is eq 7 solved with eq 8: the minimum torque drives exactly the eq-7 force.
    f7 = drive_force_n([0.1], [0.0], 0.2, 0.3)
    t9 = min_motor_torque_nm(0.1, 0.2, 0.0052, 1.625, 0.6, 0.3)
    assert force_from_motor_torque_n(t9, 0.6, 1.625, 0.0052) == pytest.approx(f7)


def test_capture_plan_covers_travel_with_overlap():
    act = CascadedActuator()
    steps = capture_steps(act, 0.14, 0.8)
    cam = act.camera_position_m(steps)
    assert cam[0] == pytest.approx(-0.255, abs=1e-3) and cam[-1] == pytest.approx(0.255, abs=1e-3)
    assert np.all(np.diff(cam) <= 0.14 * 0.2 + 1e-9)
    assert np.all(np.diff(steps) > 0)
    single = CascadedActuator(n_tiers=1, travel_m=0.255)
    assert len(capture_steps(single, 0.14, 0.8)) < len(steps)
    assert act.coverage_m(0.184) == pytest.approx(0.694)


def test_seen_arc_hand_cases():
    # A fixed camera (no travel) sees a cylinder up to its limb, acos(r / (r + D)) from the front,
    # when the field of view is wide enough.
    r, D = 0.21, 0.09
    assert seen_arc_deg(0.0, D, r, np.deg2rad(80)) == pytest.approx(np.degrees(np.arccos(r / (r + D))), abs=0.15)
    # A point at azimuth a seen from the front camera: incidence a + atan(r sin a / (r + D - r cos a)).
    a = np.radians(30.0)
    inc = np.degrees(a + np.arctan(r * np.sin(a) / (r + D - r * np.cos(a))))
    assert seen_arc_deg(0.0, D, r, np.deg2rad(80), max_incidence_deg=inc) == pytest.approx(30.0, abs=0.15)
    # The travel buys arc: the seed's 510 mm two-tier sweep sees nearly a semicircle, the 255 mm
    # single tier of the same folded length far less.
    two, one = (seen_arc_deg(t, D, r, np.pi / 4) for t in (0.510, 0.255))
    assert two > 95 > 80 > one > 70
    with pytest.raises(InputError, match="seen_arc_deg"):
        seen_arc_deg(0.5, -0.1, r, np.pi / 4)
