"""Why the single-tier actuator's narrower arc costs so little here (seed 000, Table IV).

The seed credits the cascaded actuator with a fuller side profile ("closer to a semicircle"), so
better circle fits. The twin has that: a 510 mm sweep sees the plates to +-98 deg from the front,
255 mm (a single tier of the same folded length) to +-73 deg; within the reconstruction's 70 deg
incidence limit +-80 and +-56 deg (:func:`hardware.bearing_actuator.seen_arc_deg`). But
``d = X1 - X2`` is about twice the difference of the two plates' centres along the axis, so:

* a radial error both plates share (noise pattern, end bias, scale) cancels;
* on an arc symmetric about the axis's normal the centre along the axis decouples from the radius
  and the other centre coordinate, whatever the arc's width; random noise costs a factor
  ``sqrt(<sin^2>_80 / <sin^2>_56)`` ~ 1.3 on a per-mille-of-a-millimetre figure.

Only an error that differs between the plates, on an arc seen off-centre, reaches ``d``, and the
narrower arc amplifies it. :func:`study` measures all three on synthetic arcs (points uniform in
azimuth, Hyper fits and eqs 14-21 of the pipeline) with magnitudes from the twin's clouds: 0.15
mm radial noise; an outward bias at the arc's ends of 0.30 mm on the base plate and 0.43 mm on
the top plate over the last 25 deg (seed 35007 of Table III at 70-80 deg azimuth, before the
grazing filter). ``python -m experiments.bearing_arc_study`` prints the rows as JSON.
"""

from __future__ import annotations

import json

import numpy as np


def arc_points(rng, center_m, radius_m: float, lo_deg: float, hi_deg: float, n: int, noise_mm: float,
               end_bias_mm: float, ramp_deg: float = 25.0) -> np.ndarray:
    """(n, 2) x-z points of a plate's side between azimuths ``lo..hi`` (0 = the front, -z)."""
    th = rng.uniform(lo_deg, hi_deg, n)
    to_end = np.minimum(th - lo_deg, hi_deg - th)
    r = radius_m + 1e-3 * (end_bias_mm * np.clip(1 - to_end / ramp_deg, 0, 1) + rng.normal(0, noise_mm, n))
    t = np.radians(th)
    return np.c_[center_m[0] + r * np.sin(t), center_m[1] - r * np.cos(t)]


def displacement_errors_mm(half_arc_deg: float, arc_centre_deg: float, bias_base_mm: float, bias_top_mm: float,
                           trials: int = 60, noise_mm: float = 0.15, seed: int = 0) -> np.ndarray:
    """Errors of ``d`` [mm] on the seed's bearing (base r 210 mm, top r 190 mm offset 3 mm: d = 6)."""
    from inspection.bearing.measure import gaps
    from vision.fit import fit_circle_2d

    rng = np.random.default_rng(seed)
    lo, hi = arc_centre_deg - half_arc_deg, arc_centre_deg + half_arc_deg
    ref = np.c_[np.linspace(-0.075, 0.075, 200), np.full(200, -0.214)]  # the 150 mm scale bar, exact
    out = []
    for _ in range(trials):
        base = arc_points(rng, (0.0, 0.0), 0.21, lo, hi, 10000, noise_mm, bias_base_mm)
        top = arc_points(rng, (0.003, 0.0), 0.19, lo, hi, 12000, noise_mm, bias_top_mm)
        x1, x2, *_ = gaps(fit_circle_2d(base), fit_circle_2d(top), ref, 0.15)
        out.append((x1 - x2) * 1e3 - 6.0)
    return np.asarray(out)


def study(trials: int = 60) -> list[dict]:
    """Rows: actuator, arc, where the arc is centred, the end biases, mean and std of the d error."""
    from hardware.bearing_actuator import seen_arc_deg

    rows = []
    for name, travel in (("cascaded (2 tiers, 510 mm)", 0.510), ("traditional (1 tier, 255 mm)", 0.255)):
        half = seen_arc_deg(travel, 0.09, 0.21, np.pi / 4, 70.0)
        for centre in (0.0, 10.0, 20.0):
            for bb, bt in ((0.0, 0.0), (0.30, 0.30), (0.30, 0.43)):
                e = displacement_errors_mm(half, centre, bb, bt, trials)
                rows.append({"actuator": name, "half_arc_deg": half, "arc_centre_deg": centre,
                             "end_bias_base_mm": bb, "end_bias_top_mm": bt,
                             "mean_error_mm": float(e.mean()), "std_error_mm": float(e.std(ddof=1))})
    return rows


if __name__ == "__main__":
    print(json.dumps({"rows": study()}, indent=1))
