"""The dead band of a gravity-loaded (preloaded) tilt, from step-2 views on both sides of its balance angle.

A preloaded tilt rests on the flank gravity pushes it on whatever the approach, so the two
approach directions show no offset (:func:`calibration.axes.classify_play`). Where gravity's
torque about the axis changes sign (the camera's centre of mass passing over the axis, the
"balance angle") the load moves to the other flank: past it the output is one dead band away
from the reading's angle. A tilt sweep that crosses the balance angle, with a board seen on both
sides of it, shows that as a step; its size is the dead band the live loop's ``gravity_balance``
model adds past the balance angle.

The step's place comes from the data (no gravity direction is known in step 2): the step-2
bundle is solved with the flank change between each pair of neighbouring tilt stops that a board
sees on both sides, and the place with the smallest cost wins if its step is significant. The
bundle, not each view's own pose, carries the step: a single view of a small board gives its
rotation about the tilt axis only to ~0.1 deg (it trades against translation), the bundle ties
rotation and camera position through the axis geometry.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FlankChange:
    """Where the tilt's loaded flank changes: the reading [ticks], which side home is on, the cost."""

    ticks: float
    home_below: bool  # home (the start) at readings below ``ticks``
    step_rad: float  # the bundle's offset past the change (signed: angle = reading's - step)
    sigma_rad: float
    cost: float  # sum of squared residuals [px^2] with the change
    cost_without: float  # the same without it


def candidates(views, boards=None, min_views: int = 2) -> list[float]:
    """Readings between neighbouring tilt-sweep stops where one of ``boards`` (default: any) has at
    least ``min_views`` views on each side (else a board's pose would absorb the step)."""
    tv = [v for v in views if v.sweep == "tilt"]
    stops = np.unique(np.round([v.tilt_ticks for v in tv]))
    names = sorted({v.pattern for v in tv}) if boards is None else boards
    per_board = [np.array([v.tilt_ticks for v in tv if v.pattern == b]) for b in names]
    return [float(c) for c in 0.5 * (stops[1:] + stops[:-1])
            if any(np.sum(x < c) >= min_views and np.sum(x > c) >= min_views for x in per_board)]


def worst_boards(views, res, n: int = 2) -> list[str]:
    """The ``n`` boards of the tilt sweep whose views the step-2 bundle fits worst: a flank change
    seen by a board shows as its residual (its one pose cannot serve both flanks)."""
    rn2 = np.sum(np.asarray(res.residuals_px) ** 2, axis=1)
    used = np.asarray(res.view_index)[np.asarray(res.point_view)]
    ms = {}
    for b in {v.pattern for v in views if v.sweep == "tilt"}:
        sel = np.isin(used, [i for i, v in enumerate(views) if v.sweep == "tilt" and v.pattern == b])
        if np.any(sel):
            ms[b] = float(np.mean(rn2[sel]))
    return sorted(ms, key=ms.get, reverse=True)[:n]


def remap(views, c: float, home_below: bool):
    """The views with each one's tilt ``approach`` saying its flank: 0 on home's side, 2 past the
    change (the bundle's ``- approach * backlash / 2`` then puts the zero on home's flank and the
    far side one dead band away)."""
    return [dataclasses.replace(v, approach=(v.approach[0], 2 if (v.tilt_ticks > c) == home_below else 0))
            for v in views]


def search(estimate, views, home_ticks: float, base, *, n_sigma: float = 5.0):
    """(FlankChange or None, the views and result to keep). ``estimate(views, flank_step)`` solves
    the step-2 bundle; ``base`` is its result without a change (flank_step False)."""
    cost0 = float(np.sum(base.residuals_px**2))
    best = None
    for c in candidates(views, worst_boards(views, base)):
        hb = bool(home_ticks < c)
        vc = remap(views, c, hb)
        r = estimate(vc, True)
        cost = float(np.sum(r.residuals_px**2))
        if best is None or cost < best[0]:
            best = (cost, c, hb, vc, r)
    if best is None:
        return None, views, base
    cost, c, hb, vc, r = best
    step, sig = float(r.approach_offset_rad[1]), float(r.backlash_sigma_rad[1])
    if not (abs(step) > n_sigma * sig and cost < cost0):
        return None, views, base
    return FlankChange(c, hb, step, sig, cost, cost0), vc, r
