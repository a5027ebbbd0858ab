"""Data collection for the calibration steps: plan the motion, move the gimbals through the
DYNAMIXEL driver, wait until they are still, grab a fresh frame, detect the markers.

Everything here sees only what a real rig gives: encoder ticks over the bus and camera frames.
The technician who puts the calibration objects in view and moves the crane is a "stage"
(``calibration.procedure.PromptStage`` on a real rig, ``hardware.sim.operator.SimStage`` on
the virtual one).

Stops are approached from one side (pre-positioned ``approach_margin_deg`` before the stop)
so backlash is the same within a pass; two passes in opposite directions expose it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from calibration.axes import PatternGeometry, PatternView
from calibration.crane import StereoTipObservation
from calibration.extrinsics import CrossView
from calibration.tick_history import TickHistory
from hardware.gimbal import aim_angles
from vision.errors import EstimationError, StereotrackError
from vision.gimbal import TICKS_PER_MOTOR_TURN, GimbalModel
from vision.markers import MarkerDetector


class CaptureError(StereotrackError):
    """The rig did not deliver what the capture needs (no frame, servo did not settle)."""


@dataclass
class GimbalIO:
    """One gimbal as the capture sees it: servo ids, gear ratio, its camera source."""

    name: str
    pan_id: int
    tilt_id: int
    source: object  # FrameSource
    gear_ratio: tuple[float, float] = (3.0, 3.0)

    def ticks_per_deg(self, axis: int) -> float:
        return TICKS_PER_MOTOR_TURN * self.gear_ratio[axis] / 360.0


class Capturer:
    """Moves gimbals and grabs still frames with marker detections."""

    def __init__(self, bus, *, detector: MarkerDetector | None = None, settle_tol_ticks: int = 4,
                 settle_timeout_s: float = 15.0, exposure_margin_ms: float = 15.0, frame_timeout_s: float = 5.0,
                 approach_margin_deg: float = 1.0, progress=None, timebase=time, poll_cost_s: float = 0.0):
        self.bus = bus
        #: monotonic() and sleep() of the session: the time module, or a simulated clock
        #: (``hardware.sim.sim_clock.SimClock``) in lock-step runs, where each bus read costs
        #: ``poll_cost_s`` of simulated time (on a real bus the read itself takes that long)
        self.tb = timebase
        self.now_ns = getattr(timebase, "monotonic_ns", None) or timebase
        self.poll_cost_s = float(poll_cost_s)
        self.detector = detector or MarkerDetector()
        self.tol = int(settle_tol_ticks)
        self.settle_timeout_s = settle_timeout_s
        self.margin_ns = int(exposure_margin_ms * 1e6)
        self.frame_timeout_s = frame_timeout_s
        self.approach_margin_deg = approach_margin_deg
        self.progress = progress
        self.n_frames = 0
        self._last_goal: dict[int, int] = {}
        #: servo id -> free axis (angle = extreme reading of the move) / preloaded (reading at the
        #: exposure); unknown ids: the reading at the exposure (step 2 finds which is which)
        self.free: dict[int, bool] = {}
        #: camera name -> its stamp's delay on the true mid-exposure [ns] (the time-offset step's)
        self.stamp_offset_ns: dict[str, int] = {}
        self._hist: tuple[list, list, list] = ([], [], [])  # read times, ids, positions (see move)
        #: servo id -> time the move that set its present goal began (where its extreme counts from)
        self._since: dict[int, int] = {}

    def _poll(self, ids):
        """One sync read, kept in the history of the current move (time = middle of the read);
        (positions, state) or (None, state) when a servo did not answer."""
        t0 = self.now_ns()
        s = self.read_on_wire(ids)
        t1 = self.now_ns()
        if not all(i in s.positions for i in ids):
            return None, s
        pos = {int(i): int(s.positions[i]) for i in ids}
        self._hist[0].append((t0 + t1) // 2)
        self._hist[1].append(tuple(int(i) for i in ids))
        self._hist[2].append(pos)
        return pos, s

    def read_on_wire(self, ids):
        """One sync read. On simulated time it costs ``poll_cost_s``, half before the positions
        are latched (the instruction on the wire) and half after (the status packets): the
        positions hold at the middle of the read, as on a real bus, where the read itself takes
        that long."""
        if self.poll_cost_s:
            self.tb.sleep(0.5 * self.poll_cost_s)
        s = self.bus.sync_read_state(list(ids))
        if self.poll_cost_s:
            self.tb.sleep(0.5 * self.poll_cost_s)
        return s

    def history(self, pan_id: int, tilt_id: int) -> TickHistory:
        """The (pan, tilt) reads (those that had both servos) since the move that set the older of
        the two present goals began, with where each axis's own goal took over (``since_ns``)."""
        t, tk = [], []
        for ti, pos in zip(self._hist[0], self._hist[2], strict=True):
            if pan_id in pos and tilt_id in pos:
                t.append(ti)
                tk.append((pos[pan_id], pos[tilt_id]))
        g = self._last_goal
        goal = (g[pan_id], g[tilt_id]) if pan_id in g and tilt_id in g else None
        since = (self._since.get(pan_id, 0), self._since.get(tilt_id, 0))
        return TickHistory(np.array(t, np.int64), np.array(tk, float).reshape(-1, 2), goal, since)

    def effective_ticks(self, g: GimbalIO, frame, approach=(0, 0)) -> dict[int, float]:
        """The readings that give the gimbal's angles at ``frame``'s exposure (see
        :mod:`calibration.tick_history`), from the reads of the moves that set the present goals."""
        h = self.history(g.pan_id, g.tilt_id)
        t = int(frame.t_exposure_ns) - int(self.stamp_offset_ns.get(getattr(g.source, "name", ""), 0))
        free = (self.free.get(g.pan_id, False), self.free.get(g.tilt_id, False))
        p, q = h.effective(t, tuple(approach), free, h.goal)
        return {g.pan_id: float(p), g.tilt_id: float(q)}

    def activate(self, sources: list, all_sources: list) -> None:
        """Run only the camera sources a step needs (a rendered camera costs CPU even when unread)."""
        for src in all_sources:
            if not any(src is s for s in sources):
                src.stop()
        for src in sources:
            src.start()

    # ------------------------------------------------------------------ motion
    def read_ticks(self, ids) -> dict[int, int]:
        s = self.bus.sync_read_state(list(ids))
        missing = [i for i in ids if i not in s.positions]
        if missing:
            raise CaptureError(f"servos {missing} did not answer the sync read")
        return {int(i): int(s.positions[i]) for i in ids}

    def move(self, goals: dict[int, int]) -> tuple[dict[int, int], int]:
        """Write goals, wait until every servo is within tolerance and still; (ticks, t_still_ns)."""
        goals = {int(k): int(v) for k, v in goals.items()}
        # a servo handed the goal it already holds does not move again: its reads since the move
        # that set that goal stay (they hold its approach); the others start afresh here
        t_start = self.now_ns()
        kept = [self._since[i] for i, g in goals.items() if self._last_goal.get(i) == g and i in self._since]
        t_keep = min(kept, default=t_start)
        k = int(np.searchsorted(np.asarray(self._hist[0], np.int64), t_keep, side="left"))
        self._hist = tuple(col[k:] for col in self._hist)
        for i, g in goals.items():
            if self._last_goal.get(i) != g or i not in self._since:
                self._since[i] = t_start
        self._poll(list(goals))  # where the move starts from
        self.bus.sync_write_goal_positions(goals)
        self._last_goal.update(goals)
        t_end = self.tb.monotonic() + self.settle_timeout_s
        still = 0
        last = None
        while self.tb.monotonic() < t_end:
            pos, s = self._poll(list(goals))
            if pos is not None:
                near = all(abs(pos[i] - g) <= self.tol for i, g in goals.items())
                stopped = all(abs(s.velocities.get(i, 0)) == 0 for i in goals)
                same = last is not None and all(pos[i] == last[i] for i in goals)
                still = still + 1 if (near and stopped and same) else 0
                last = pos
                if still >= 2:
                    return last, self.now_ns()
                if near:
                    # arriving: read back to back, so that the reading at the end of the profile
                    # (which a free axis's output keeps; the static error follows it) is seen
                    continue
            self.tb.sleep(0.005)
        raise CaptureError(f"servos {sorted(goals)} did not settle at {goals} within {self.settle_timeout_s:g} s (last {last})")

    def move_from_side(self, goals: dict[int, int], approach: dict[int, int], tpd: dict[int, float]):
        """Pre-position ``approach_margin_deg`` before each goal (against ``approach``), then move."""
        pre = {}
        for i, g in goals.items():
            a = approach.get(i, 0)
            last = self._last_goal.get(i)
            # already arriving from the approach side (e.g. the next stop of a sweep): no detour
            if a == 0 or (last is not None and (g - last) * a >= self.approach_margin_deg * tpd[i] * 0.5):
                pre[i] = g
            else:
                pre[i] = int(g - a * self.approach_margin_deg * tpd[i])
        if any(pre[i] != goals[i] for i in goals):
            self.move(pre)
        return self.move(goals)

    # ------------------------------------------------------------------ frames
    def grab(self, source, after_ns: int, poll_ids=None):
        """The first frame whose exposure is entirely after ``after_ns``; while waiting, the
        servos ``poll_ids`` are read every few ms into the history of the move."""
        t_end = self.tb.monotonic() + self.frame_timeout_s
        while self.tb.monotonic() < t_end:
            if poll_ids:
                self._poll(poll_ids)
                f = source.read(timeout_s=0.004)
            else:
                f = source.read(timeout_s=max(0.05, t_end - self.tb.monotonic()))
            if f is None:
                continue
            if f.t_exposure_ns > after_ns + self.margin_ns:
                self.n_frames += 1
                return f
        raise CaptureError(f"camera {getattr(source, 'name', '?')}: no fresh frame within {self.frame_timeout_s:g} s")

    def detect(self, image):
        d = self.detector.detect(image)
        return np.asarray(d.ids, int).ravel(), np.asarray(d.corners_px, float).reshape(-1, 4, 2)

    def view(self, g: GimbalIO, goals: dict[int, int], approach=(0, 0)):
        tpd = {g.pan_id: g.ticks_per_deg(0), g.tilt_id: g.ticks_per_deg(1)}
        ap = {g.pan_id: approach[0], g.tilt_id: approach[1]}
        _, t = self.move_from_side(goals, ap, tpd) if any(approach) else self.move(goals)
        f = self.grab(g.source, t, poll_ids=(g.pan_id, g.tilt_id))
        ticks = self.effective_ticks(g, f, approach)
        ids, corners = self.detect(f.image)
        if self.progress is not None:
            self.progress.update(1)
        return ticks, ids, corners, f


# ---------------------------------------------------------------------- step 2 planning
def _count_known(ids, geo: PatternGeometry) -> int:
    return int(sum(int(i) in geo.corners_m for i in ids))


def probe_range(cap: Capturer, g: GimbalIO, geo: PatternGeometry, start: dict[int, int], axis: int, *,
                max_deg: float = 30.0, step_deg: float = 3.0, min_markers: int = 6) -> tuple[float, float]:
    """Widest range [deg] of one axis around ``start`` (each side probed outwards) keeping the pattern in view."""
    sid = g.pan_id if axis == 0 else g.tilt_id
    tpd = g.ticks_per_deg(axis)
    out = []
    for d in (1, -1):
        reach = 0.0
        a = step_deg
        while a <= max_deg + 1e-9:
            goals = dict(start)
            goals[sid] = int(start[sid] + d * a * tpd)
            _, ids, _, _ = cap.view(g, goals)
            if _count_known(ids, geo) < min_markers:
                break
            reach = a
            a += step_deg
        out.append(d * reach)
    return out[1], out[0]


def capture_axis_views(cap: Capturer, g: GimbalIO, geo: PatternGeometry, *, n_stops: int = 15,
                       max_deg: float = 30.0, grid: int = 3, both_directions: bool = True,
                       min_markers: int = 6) -> tuple[list[PatternView], dict]:
    """Plan and run the step-2 sweeps of one gimbal; returns the views and the plan."""
    ids_ = (g.pan_id, g.tilt_id)
    start = cap.read_ticks(ids_)
    _, ids, _, _ = cap.view(g, start)
    if _count_known(ids, geo) < min_markers:
        raise EstimationError(f"{g.name}: the axis pattern is not in view at the start pose "
                              f"({_count_known(ids, geo)} of its markers seen); place it in front of the camera")
    plan = {"start_ticks": [int(start[i]) for i in ids_]}
    rng_deg = {}
    for axis, name in ((0, "pan"), (1, "tilt")):
        lo, hi = probe_range(cap, g, geo, start, axis, max_deg=max_deg, min_markers=min_markers)
        rng_deg[name] = (lo, hi)
    plan["range_deg"] = rng_deg
    views = []
    for axis, name in ((0, "pan"), (1, "tilt")):
        lo, hi = rng_deg[name]
        if hi - lo < 1e-6:
            continue
        sid = ids_[axis]
        stops = np.linspace(lo, hi, n_stops)
        for d in ((1, -1) if both_directions else (1,)):
            for a in stops[::d]:
                goals = dict(start)
                goals[sid] = int(round(start[sid] + a * g.ticks_per_deg(axis)))
                appr = [1, 1]
                appr[axis] = d
                ticks, mid, corners, f = cap.view(g, goals, approach=tuple(appr))
                views.append(PatternView(ticks[g.pan_id], ticks[g.tilt_id], mid, corners, name, geo.name,
                                         tuple(appr), f.t_exposure_ns, cap.history(g.pan_id, g.tilt_id)))
    if grid:
        for a in np.linspace(rng_deg["pan"][0], rng_deg["pan"][1], grid + 2)[1:-1]:
            for b in np.linspace(rng_deg["tilt"][0], rng_deg["tilt"][1], grid + 2)[1:-1]:
                goals = {g.pan_id: int(round(start[g.pan_id] + a * g.ticks_per_deg(0))),
                         g.tilt_id: int(round(start[g.tilt_id] + b * g.ticks_per_deg(1)))}
                ticks, mid, corners, f = cap.view(g, goals, approach=(1, 1))
                views.append(PatternView(ticks[g.pan_id], ticks[g.tilt_id], mid, corners, "grid", geo.name,
                                         (1, 1), f.t_exposure_ns, cap.history(g.pan_id, g.tilt_id)))
    cap.move(start)
    plan["n_views"] = len(views)
    return views, plan


def capture_wide_axis_views(cap: Capturer, g: GimbalIO, geos: dict[str, list[PatternGeometry]], show, *,
                            pan_deg: tuple[float, float], tilt_deg: tuple[float, float], n_pan: int, n_tilt: int,
                            grid_deg: tuple[float, float] = (0.0, 0.0), grid: int = 3,
                            min_markers: int = 6) -> tuple[list[PatternView], dict]:
    """The step-2 sweeps of one gimbal over wide ranges with several boards placed around it.

    No range probing: the sweeps run over ``pan_deg`` / ``tilt_deg`` around the start pose (each
    stop approached from both sides) and a stop where no board shows ``min_markers`` markers is
    left out; a frame that shows several boards gives one view of each (so that neighbouring
    boards share frames, and a board seen on both sides of a loaded tilt's flank change shows
    the step there: calibration.balance). The grid of combined poses
    (``grid`` x ``grid`` over +-``grid_deg``) stays on the board straight ahead. ``geos[sweep]``:
    the boards up during that sweep (the first: the one straight ahead), ``show(sweep)`` puts
    them up (the technician; boards of different sweeps may share marker ids).
    """
    ids_ = (g.pan_id, g.tilt_id)
    start = cap.read_ticks(ids_)
    views, seen = [], {}

    def take(goals, appr, sweep):
        ticks, mid, corners, f = cap.view(g, goals, approach=appr)
        hist = cap.history(g.pan_id, g.tilt_id)
        for geo in geos.get(sweep, geos["pan"][:1]):
            if _count_known(mid, geo) < min_markers:
                continue
            seen[geo.name] = seen.get(geo.name, 0) + 1
            views.append(PatternView(ticks[g.pan_id], ticks[g.tilt_id], mid, corners, sweep, geo.name,
                                     appr, f.t_exposure_ns, hist))

    for axis, name, (lo, hi), n in ((0, "pan", pan_deg, n_pan), (1, "tilt", tilt_deg, n_tilt)):
        sid = ids_[axis]
        stops = np.linspace(lo, hi, n)
        show(name)
        for d in (1, -1):
            for a in stops[::d]:
                appr = [1, 1]
                appr[axis] = d
                take({**start, sid: int(round(start[sid] + a * g.ticks_per_deg(axis)))}, tuple(appr), name)
        cap.move(start)
    if grid:
        show("grid")
        for a in np.linspace(-grid_deg[0], grid_deg[0], grid):
            for b in np.linspace(-grid_deg[1], grid_deg[1], grid):
                take({g.pan_id: int(round(start[g.pan_id] + a * g.ticks_per_deg(0))),
                      g.tilt_id: int(round(start[g.tilt_id] + b * g.ticks_per_deg(1)))}, (1, 1), "grid")
    cap.move(start)
    for name in ("pan", "tilt"):
        if not any(v.sweep == name for v in views):
            raise EstimationError(f"{g.name}: no board seen during the {name} sweep; place the boards around the gimbal")
    plan = {"start_ticks": [int(start[i]) for i in ids_], "n_views": len(views), "views_per_board": seen,
            "range_deg": {nm: [float(min(_sweep_deg(v, start, g, k) for v in views if v.sweep == nm)),
                               float(max(_sweep_deg(v, start, g, k) for v in views if v.sweep == nm))]
                          for k, nm in ((0, "pan"), (1, "tilt"))}}
    return views, plan


def _sweep_deg(v: PatternView, start: dict[int, int], g: GimbalIO, axis: int) -> float:
    t = v.pan_ticks if axis == 0 else v.tilt_ticks
    return round((t - start[g.pan_id if axis == 0 else g.tilt_id]) / g.ticks_per_deg(axis), 1)


# ---------------------------------------------------------------------- step 3
def find_object(cap: Capturer, g: GimbalIO, geo: PatternGeometry, start: dict[int, int], *,
                pan_deg=(-60, 60), tilt_deg=(-30, 10), step_deg: float = 12.0, min_markers: int = 3):
    """Search pan/tilt (grid, nearest first) until the object's markers are seen; returns (ticks, ids, corners)."""
    cands = [(a, b) for a in np.arange(pan_deg[0], pan_deg[1] + 1e-9, step_deg)
             for b in np.arange(tilt_deg[0], tilt_deg[1] + 1e-9, step_deg * 0.8)]
    cands.sort(key=lambda ab: ab[0] ** 2 + ab[1] ** 2)
    for a, b in cands:
        goals = {g.pan_id: int(start[g.pan_id] + a * g.ticks_per_deg(0)),
                 g.tilt_id: int(start[g.tilt_id] + b * g.ticks_per_deg(1))}
        ticks, ids, corners, _ = cap.view(g, goals)
        if _count_known(ids, geo) >= min_markers:
            return ticks, ids, corners
    raise EstimationError(f"{g.name}: the {geo.name} was not found anywhere in pan {pan_deg} x tilt {tilt_deg} deg")


def center_on(cap: Capturer, g: GimbalIO, model: GimbalModel, camera, geo: PatternGeometry, ticks, ids, corners,
              iterations: int = 2):
    """Turn the gimbal so that the seen markers' centroid is at the image centre (model-based)."""
    for _ in range(iterations):
        sel = [k for k, i in enumerate(ids) if int(i) in geo.corners_m]
        if not sel:
            break
        uv = corners[sel].reshape(-1, 2).mean(0)
        ray = camera.unproject(uv[None])[0]
        th = model.angles_from_ticks(ticks[g.pan_id], ticks[g.tilt_id])
        # the seen point (at a nominal 4 m) in the gimbal base, then aim the model at it
        p_base = model.T_gimbal_cam(*th) @ np.append(4.0 * ray, 1.0)
        local = GimbalModel(model.camera, model.pan, model.tilt, model.M_gimbal_cam, np.eye(4))
        new_p, new_t = aim_angles(local, p_base[:3], initial_rad=tuple(float(v) for v in th))
        goals = {g.pan_id: int(model.pan.rad_to_ticks(new_p)), g.tilt_id: int(model.tilt.rad_to_ticks(new_t))}
        ticks, ids, corners, _ = cap.view(g, goals)
    return ticks, ids, corners


def capture_cross_views(cap: Capturer, g: GimbalIO, model, camera, cross: PatternGeometry, *,
                        offsets_deg=((0, 0), (-4, -2), (4, 2), (-4, 3), (4, -3)), search_start=None) -> list[CrossView]:
    """Find the cross, centre it, and take views with it at several places of the image."""
    start = search_start or cap.read_ticks((g.pan_id, g.tilt_id))
    ticks, ids, corners = find_object(cap, g, cross, start)
    ticks, ids, corners = center_on(cap, g, model, camera, cross, ticks, ids, corners)
    base = dict(ticks)
    views = []
    for a, b in offsets_deg:
        goals = {g.pan_id: int(base[g.pan_id] + a * g.ticks_per_deg(0)),
                 g.tilt_id: int(base[g.tilt_id] + b * g.ticks_per_deg(1))}
        t, mid, cr, _ = cap.view(g, goals, approach=(1, 1))
        if _count_known(mid, cross) >= 2:
            views.append(CrossView(t[g.pan_id], t[g.tilt_id], mid, cr, (1, 1)))
    if not views:
        raise EstimationError(f"{g.name}: lost the cross while taking the step-3 views")
    return views


# ---------------------------------------------------------------------- step 4
def tip_observation(cap: Capturer, gios: list[GimbalIO], models, aim_point_world, tracked_id: int,
                    approach: int = 1):
    """Aim both gimbals at a predicted point (every axis arriving from the ``approach`` side, so
    the backlash is known), grab both frames, return the tracked marker's corners."""
    goals = {}
    for g, m in zip(gios, models, strict=True):
        p, t = aim_angles(m, np.asarray(aim_point_world, float))
        goals[g.pan_id] = int(m.pan.rad_to_ticks(p))
        goals[g.tilt_id] = int(m.tilt.rad_to_ticks(t))
    tpd = {}
    for g in gios:
        tpd[g.pan_id], tpd[g.tilt_id] = g.ticks_per_deg(0), g.ticks_per_deg(1)
    _, t_still = cap.move_from_side(goals, {i: approach for i in goals}, tpd)
    out, ticks = [], {}
    for g in gios:
        f = cap.grab(g.source, t_still, poll_ids=list(goals))
        ticks.update(cap.effective_ticks(g, f, (approach, approach)))
        ids, corners = cap.detect(f.image)
        k = np.flatnonzero(ids == tracked_id)
        out.append(None if len(k) == 0 else corners[k[0]])
    if cap.progress is not None:
        cap.progress.update(1)
    if any(o is None for o in out):
        return None, ticks
    return out, ticks


def capture_crane_rotation(cap: Capturer, gios, models, cams, stage, joint_values_rad, *, which: str,
                           tracked_id: int, first_guess_world, backlash_rad=None,
                           tilt_flank=None) -> tuple[list[StereoTipObservation], np.ndarray]:
    """Stop-and-go capture of the tip marker over crane joint values; returns observations + points.

    The corners of the tracked marker are triangulated one by one and averaged: the 3D centroid
    of a square's corners is its centre, which the image mean of the corners is not.
    """
    from calibration.crane import triangulate_tip

    guess = np.asarray(first_guess_world, float)
    obs, pts = [], []
    for v in joint_values_rad:
        stage.crane_to(which, v)
        corners, ticks = tip_observation(cap, gios, models, guess, tracked_id)
        if corners is None:
            continue
        tk = [(ticks[g.pan_id], ticks[g.tilt_id]) for g in gios]
        o4 = [StereoTipObservation(corners[0][k], corners[1][k], tk[0], tk[1]) for k in range(4)]
        X, _ = triangulate_tip(cams, models, o4, backlash_rad=backlash_rad, approach=1, tilt_flank=tilt_flank)
        if not np.all(np.isfinite(X)):
            continue
        c = X.mean(0)
        obs.append(StereoTipObservation(corners[0].mean(0), corners[1].mean(0), tk[0], tk[1], joint_rad=float(v)))
        pts.append(c)
        # constant-step prediction of the next stop (the stops are evenly spaced along the arc)
        guess = c if len(pts) < 2 else 2 * c - pts[-2]
    return obs, np.array(pts).reshape(-1, 3)


# ---------------------------------------------------------------------- time offset
def capture_time_offset_sweep(cap: Capturer, g: GimbalIO, geo: PatternGeometry, start: dict[int, int], *,
                              span_deg: float = 12.0, velocity: int = 45, acceleration: int = 20,
                              restore_profile: dict | None = None, min_points: int = 16):
    """Sweep the pan axis at a steady speed across the step-2 pattern, out and back, polling the
    encoders as fast as the bus answers and keeping every frame: (views, track_t_ns (M,),
    track_ticks (M, 2)); each view's ``direction`` is its sweep's (+1 towards +ticks, -1 back).

    Out and back: an angle error that does not depend on the direction (the model's) shifts
    the frames' angles the same way in both, a stamp offset in opposite ways, so the two do not
    trade. The encoder read time is the middle of each sync read (the positions are latched
    within it). Frames are detected after the sweeps (the detector would slow the polling).
    """
    from calibration.time_offset import MovingView

    ids_ = (g.pan_id, g.tilt_id)
    tpd = g.ticks_per_deg(0)
    lo = {**start, g.pan_id: int(round(start[g.pan_id] - span_deg * tpd))}
    hi = {**start, g.pan_id: int(round(start[g.pan_id] + span_deg * tpd))}
    cap.move(lo)
    cap.bus.set_profile(list(ids_), velocity=velocity, acceleration=acceleration)
    frames, t_track, ticks = [], [], []
    try:
        while g.source.read(timeout_s=0.0) is not None:  # drop what was queued before the sweep
            pass
        for d, goal in ((1, hi[g.pan_id]), (-1, lo[g.pan_id])):
            cap.bus.sync_write_goal_positions({g.pan_id: goal})
            t_end = cap.tb.monotonic() + 4 * span_deg / 10.0 + 5.0
            last = None
            still = 0
            while cap.tb.monotonic() < t_end and still < 5:
                t0 = cap.now_ns()
                s = cap.read_on_wire(ids_)
                t1 = cap.now_ns()
                if all(i in s.positions for i in ids_):
                    p = (s.positions[g.pan_id], s.positions[g.tilt_id])
                    t_track.append((t0 + t1) // 2)
                    ticks.append(p)
                    still = still + 1 if (last == p and abs(p[0] - goal) <= 3) else 0
                    last = p
                f = g.source.read(timeout_s=0.0)
                while f is not None:
                    frames.append((f, d))
                    f = g.source.read(timeout_s=0.0)
    finally:
        if restore_profile:
            cap.bus.set_profile(list(ids_), velocity=restore_profile["profile_velocity"],
                                acceleration=restore_profile["profile_acceleration"])
    views = []
    for f, d in frames:
        mid, corners = cap.detect(f.image)
        P, uv = geo.match(mid, corners)
        if len(P) >= min_points:
            views.append(MovingView(int(f.t_exposure_ns), P, uv, d))
    cap.move(start)
    return views, np.array(t_track, np.int64), np.array(ticks, float).reshape(-1, 2)
