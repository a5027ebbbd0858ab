"""The periodic-error priors of the step-2 bundle weigh against the corners' actual noise.

Synthetic step 2 of one gimbal with boards 2 m around it, the gimbal gear's eccentricity on the
tilt and corner noise of the rendered views (0.06 px). Over the tilt's -44..+70 deg the gear term's
linear part is nearly the angle scale, which trades against the tilt axis's distance from the
camera times the boards' distance (1e-4 of scale ~ 0.2 mm). A prior weighted as if the corners
were 1 px noisy (300x too strong in cost at 0.06 px) pulls the term to zero and the tilt axis
point by ~0.4 mm, what gimbal0 of the virtual rig showed in every calibration run.
"""

import dataclasses

import calib_synth as cs
import numpy as np
import pytest

from calibration.axes import PatternView, estimate_axes_once
from calibration.scoring import axis_errors
from vision.transforms import exp_so3, make_T

NOISE_PX = 0.06
ENC_TILT = [[0.43, 2.04], [-0.12, 0.90]]  # ~ gimbal0's tilt on the virtual rig [ticks]
GEAR_TILT = [-0.19, 0.69]


def _board(first_id: int, name: str):
    return dataclasses.replace(cs.big_pattern(4, 3, 0.17, 0.12, first_id), name=name)


def _placed(model, az_deg: float, el_deg: float, d: float = 2.0) -> np.ndarray:
    """T_gimbal_board: a 4 x 3 board ``d`` m away at (az, el) of the camera's home view, facing it."""
    R = exp_so3(np.radians([0.0, 0.0, az_deg])) @ exp_so3(np.radians([el_deg, 0.0, 0.0]))
    R_b = R @ model.M_gimbal_cam[:3, :3]
    centre = model.M_gimbal_cam[:3, 3] + d * (R @ model.M_gimbal_cam[:3, 2])
    return make_T(R_b, centre - R_b @ np.array([0.5 * 3 * 0.17 + 0.06, 0.5 * 2 * 0.17 + 0.06, 0.0]))


@pytest.fixture(scope="module")
def problem():
    """The virtual rig's step-2 plan: pan +-80 deg, tilt -48..+70 deg, boards 2 m around (readings
    exact, no play: only the error models and the corners' noise)."""
    rng = np.random.default_rng(3)
    cam = cs.camera()
    t0 = cs.true_gimbal(sign=(1, 1))
    truth = dataclasses.replace(t0, tilt=dataclasses.replace(t0.tilt, encoder_fourier_ticks=ENC_TILT,
                                                             gear_fourier_ticks=GEAR_TILT))
    places = {"pan": [(az, 0.0) for az in (-70, -40, 0, 40, 70)], "tilt": [(0.0, el) for el in (-44, -26, 0, 26, 40, 54, 68)]}
    large = (cs.big_pattern(), cs.pattern_in_front(truth))  # the one straight ahead, in both sweeps
    boards = {sw: [large] + [(_board(100 + 12 * k, f"{sw}{k}"), _placed(truth, az, el)) for k, (az, el) in enumerate(p)]
              for sw, p in places.items()}
    views = []

    def shoot(pan_deg, tilt_deg, sweep):
        tk = (float(truth.pan.rad_to_ticks(np.radians(pan_deg))), float(truth.tilt.rad_to_ticks(np.radians(tilt_deg))))
        T_gc = truth.T_gimbal_cam(*truth.angles_from_ticks(*tk))
        for geo, T_gb in boards[sweep]:
            ids, corners = cs.observe(cam, np.linalg.inv(T_gc) @ T_gb, geo, NOISE_PX, rng)
            if len(ids) >= 6:
                views.append(PatternView(tk[0], tk[1], ids, corners, sweep, geo.name))

    for a in np.linspace(-80, 80, 65):
        shoot(a, 0.0, "pan")
    for b in np.linspace(-48, 70, 61):
        shoot(0.0, b, "tilt")
    zero = (float(truth.pan.zero_ticks), float(truth.tilt.zero_ticks))
    return cam, truth, views, list({g.name: g for b in boards.values() for g, _ in b}.values()), zero


def test_the_tilt_gear_term_and_axis_point_are_not_pulled_by_the_prior(problem):
    cam, truth, views, geos, zero = problem
    res = estimate_axes_once(cam, views, geos, servo_ids=(1, 2), zero_ticks=zero, encoder_harmonics=2)
    assert res.model.tilt.gear_fourier_ticks, "the data show the gear term here"
    e = axis_errors(res.model, truth, np.array([[truth.pan.zero_ticks, truth.tilt.zero_ticks]]))
    # with the prior weighed as if the corners were 1 px noisy: 0.16-0.22 mm and the gear term
    # 0.19-0.27 ticks off (seeds 3-5); weighed against their noise: 0.03-0.09 mm, 0.03-0.14 ticks
    assert e["tilt_point_mm"] < 0.12, e
    assert np.linalg.norm(np.subtract(res.model.tilt.gear_fourier_ticks, GEAR_TILT)) < 0.17, res.model.tilt
