"""Step 2 with boards around the gimbal (synthetic views): sweeps over +-80 deg pan and -44..+70 deg
tilt, the gimbal gear's once-per-output-turn eccentricity, and a gravity-loaded tilt whose flank
changes past its balance angle (its dead band then in the rig file)."""

import dataclasses

import calib_synth as cs
import numpy as np
import pytest

from calibration.axes import PatternView, estimate_axes
from calibration.scoring import axis_errors
from calibration.tick_history import TickHistory
from vision.transforms import exp_so3, make_T

ENC = {"pan": [[1.6, -1.7], [0.5, 0.7]], "tilt": [[-2.0, 1.1], [-0.6, 0.4]]}
GEAR = {"pan": [0.9, -0.6], "tilt": [-0.7, -0.5]}  # ~0.03 deg at the axis
DEAD_BAND_DEG, BALANCE_DEG = 0.15, 47.0


def _board(first_id: int, name: str):
    return dataclasses.replace(cs.big_pattern(4, 3, 0.17, 0.12, first_id), name=name)


def _placed(model, az_deg: float, el_deg: float, d: float = 2.0) -> np.ndarray:
    """T_gimbal_board: a 4 x 3 board d m away at (az, el) of the camera's home view, facing it."""
    R = exp_so3(np.radians([0.0, 0.0, az_deg])) @ exp_so3(np.radians([el_deg, 0.0, 0.0]))
    c_home = model.M_gimbal_cam[:3, 3]
    view = R @ model.M_gimbal_cam[:3, 2]
    R_b = R @ model.M_gimbal_cam[:3, :3]  # board axes = the camera's when looking at it
    centre = c_home + d * view
    return make_T(R_b, centre - R_b @ np.array([0.5 * 3 * 0.17 + 0.06, 0.5 * 2 * 0.17 + 0.06, 0.0]))


@pytest.fixture(scope="module")
def fitted():  # ~1 min on a quiet machine (the flank change's candidates each solve the bundle)
    rng = np.random.default_rng(7)
    cam = cs.camera()
    t0 = cs.true_gimbal(sign=(1, 1))
    truth = dataclasses.replace(
        t0, pan=dataclasses.replace(t0.pan, encoder_fourier_ticks=ENC["pan"], gear_fourier_ticks=GEAR["pan"]),
        tilt=dataclasses.replace(t0.tilt, encoder_fourier_ticks=ENC["tilt"], gear_fourier_ticks=GEAR["tilt"]))
    boards = {"pan": [(az, 0.0) for az in (-70, -40, 0, 40, 70)], "tilt": [(0.0, el) for el in (-44, -26, 0, 26, 40, 54, 68)]}
    # the procedure's large board straight ahead (12 x 8 markers, seen in both sweeps): with a small
    # board there the tilt's gear sine term (its angle scale over -44..+70 deg, which trades against
    # the axis's distance from the camera times the boards') is determined only to +-1.2 ticks
    # (+-1 mm of axis point); a prior weighed as if the corners were 1 px noisy used to hide that
    centre = (dataclasses.replace(cs.big_pattern(first_id=300), name="ahead"), cs.pattern_in_front(truth))
    geos = {}
    for sweep, places in boards.items():  # each sweep's boards (the one ahead shared), ids reused
        geos[sweep] = [centre if (az, el) == (0.0, 0.0) else (_board(100 + 12 * k, f"{sweep}{k}"), _placed(truth, az, el))
                       for k, (az, el) in enumerate(places)]
    back_pan = np.radians(0.15)
    views = []

    def shoot(pan_deg, tilt_deg, sweep, approach):
        goal = (int(truth.pan.rad_to_ticks(np.radians(pan_deg))), int(truth.tilt.rad_to_ticks(np.radians(tilt_deg))))
        cols = []
        for a, g in enumerate(goal):  # the final approach, then the static error and +-1 tick hunting
            move = np.round(np.linspace(g - approach[a] * 30, g, 8))
            rest = g + rng.integers(-2, 3) + np.clip(np.cumsum(rng.integers(-1, 2, 16)), -1, 1)
            cols.append(np.concatenate([move, rest]))
        tk = np.stack(cols, 1).astype(float)
        t = np.arange(len(tk), dtype=np.int64) * 5_000_000
        hist = TickHistory(t, tk)
        eff = hist.effective(int(t[-4]), approach, (True, False))
        th_p = truth.pan.ticks_to_rad(eff[0]) - approach[0] * back_pan / 2
        th_t = truth.tilt.ticks_to_rad(eff[1])
        if np.degrees(th_t) > BALANCE_DEG:  # past the balance angle gravity holds the other flank
            th_t -= np.radians(DEAD_BAND_DEG)
        T_gc = truth.T_gimbal_cam(th_p, th_t)
        for geo, T_gb in geos.get(sweep, [centre]):
            # 0.1 px: the corner noise of the rendered step-2 views (their bundle RMS 0.06-0.10 px)
            ids, corners = cs.observe(cam, np.linalg.inv(T_gc) @ T_gb, geo, 0.1, rng)
            if len(ids) >= 6:
                views.append(PatternView(tk[-1, 0], tk[-1, 1], ids, corners, sweep, geo.name, approach, int(t[-4]), hist))

    for d in (1, -1):
        for a in np.linspace(-80, 80, 21)[::d]:
            shoot(a, 0.0, "pan", (d, 1))
        for b in np.linspace(-44, 70, 25)[::d]:
            shoot(0.0, b, "tilt", (1, d))
    for a in (-16, 0, 16):
        for b in (-11, 0, 11):
            shoot(a, b, "grid", (1, 1))
    patterns = [g for v in geos.values() for g, _ in v]
    patterns = list({p.name: p for p in patterns}.values())
    zero = (float(truth.pan.zero_ticks), float(truth.tilt.zero_ticks))
    res = estimate_axes(cam, views, patterns, servo_ids=(1, 2), zero_ticks=zero)
    return truth, res


@pytest.mark.slow
def test_wide_sweeps_recover_the_axes_and_the_gear_eccentricity(fitted):
    truth, res = fitted
    k = 3 * 4096 / 360
    ticks = np.array([[truth.pan.zero_ticks + x * k, truth.tilt.zero_ticks + y * k]
                      for x in np.linspace(-25, 25, 5) for y in np.linspace(-20, 20, 5)])
    e = axis_errors(res.model, truth, ticks)
    assert e["pan_direction_deg"] < 0.02 and e["tilt_direction_deg"] < 0.02, e
    assert e["pan_point_mm"] < 0.5 and e["tilt_point_mm"] < 0.5, e
    # over the span around home that calibrate all --sim scores (calibration.scoring.error_model_errors)
    for nm, span in (("pan", (-25, 25)), ("tilt", (-20, 20))):
        est, t = getattr(res.model, nm), getattr(truth, nm)
        assert est.gear_fourier_ticks and len(est.gear_fourier_sigma_ticks) == 2
        tk = t.zero_ticks + np.linspace(*span, 400) * k
        d = (est.encoder_error_ticks(tk) - t.encoder_error_ticks(tk)) * t.rad_per_tick
        assert np.degrees(np.std(d)) < 0.005, nm
        if nm == "pan":  # +-80 deg: the gear term is what removes the rest; the tilt's 114 deg
            # (-44..+70) leave it poorly determined (removes little over +-20 deg here)
            no_gear = dataclasses.replace(est, gear_fourier_ticks=[])
            d0 = (no_gear.encoder_error_ticks(tk) - t.encoder_error_ticks(tk)) * t.rad_per_tick
            assert np.degrees(np.std(d0)) > 2 * np.degrees(np.std(d)), nm


@pytest.mark.slow
def test_a_loaded_tilt_shows_its_dead_band_past_its_balance_angle(fitted):
    truth, res = fitted
    assert res.preloaded == (False, True)
    assert res.backlash_rad[1] == 0.0  # no play at rest
    fc = res.flank_change
    assert fc is not None and fc.home_below
    assert abs(np.degrees(truth.tilt.ticks_to_rad(fc.ticks)) - BALANCE_DEG) < 4.0
    assert abs(abs(np.degrees(res.approach_offset_rad[1])) - DEAD_BAND_DEG) < 0.01
    assert 0 < res.backlash_sigma_rad[1] < np.radians(0.005)


@pytest.mark.slow
def test_step2_on_the_virtual_rig_with_boards_around_the_gimbal():
    """Rendered step 2 of gimbal1 on the lock-step clock (true intrinsics), scored against the
    truth: ``python -m experiments.step2_diagnosis --estimate --gimbal gimbal1`` (2-4 min)."""
    from experiments.step2_diagnosis import score_step2

    r = score_step2("gimbal1")
    assert r["plan"]["range_deg"]["pan"][0] <= -79 and r["plan"]["range_deg"]["pan"][1] >= 79
    assert r["pan_direction_deg"] < 0.02 and r["tilt_direction_deg"] < 0.02, r
    assert r["pan_point_mm"] < 0.5 and r["tilt_point_mm"] < 0.5, r
    assert r["pan_encoder_residual_deg"] < 0.005 and r["tilt_encoder_residual_deg"] < 0.005, r
    fc = r["tilt_flank_change"]
    assert fc is not None and abs(fc["dead_band_deg"] - fc["true_dead_band_deg"]) < 0.01, fc
