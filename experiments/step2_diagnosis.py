"""Diagnosis of the step-2 (axes) residual on the honest virtual rig, against simulator truth.

Captures the step-2 views of one gimbal exactly as the calibration does and, for every view,
compares the axis angles the encoder readings give (through the TRUE gimbal model, with the true
periodic error) with the true angles at the frame's mid-exposure. What is left is what the
step-2 model must explain: the gear play (flank per approach), hunting and settling at rest,
eccentricity. Truth is read here only (an experiment), never in calibration/.

    python -m experiments.step2_diagnosis [--gimbal gimbal0] [--full] [--out F.json]
    python -m experiments.step2_diagnosis --estimate [--gimbal gimbal0] [--single-board]
    python -m experiments.step2_diagnosis --score-rig calibration/virtual_rig_calibrated.yaml
    python -m experiments.step2_diagnosis --estimate --gimbal gimbal0 --pickle /tmp/g0.pkl
    python -m experiments.step2_diagnosis --isolate /tmp/g0.pkl

``--isolate F.pkl``: step 2 of a ``--estimate --pickle`` file again, with its readings as
captured, as exact readings of the true model, and as the true angles (:func:`isolate`).

``--score-rig F.yaml``: score a calibrated rig file against the simulator's truth as ``calibrate
all --sim`` does today (e.g. an older shipped file, after the scoring changed).

``--estimate``: step 2 alone on the lock-step clock (the true intrinsics, so that step 1 is not
mixed in), its axis lines and periodic error scored against the truth as ``calibrate all --sim``
scores them (5 x 5 readings over +-25 / +-20 deg around home).
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def diagnose(gimbal: str = "gimbal0", fast: bool = True, pickle_to: str | None = None) -> dict:
    from calibration.procedure import ProcedureSettings
    from experiments.virtual_calibration import truth_with_error_models, virtual_session

    s = ProcedureSettings.fast() if fast else ProcedureSettings()
    sess, vr = virtual_session(s, show_progress=False)
    try:
        c = sess.gimbal_names.index(gimbal)
        g = sess.gios[c]
        sess.cap.activate([g.source], sess.all_sources)
        sess.stage.show([f"axis_pattern_{g.name}"])
        sess.cap.move(sess.start_ticks[c])
        views, plan = sess.capture_step2(c)
        truth, imperf = truth_with_error_models(vr)
        cam = g.source.name
        frames = {f.t_stamp_ns: f for f in vr.truth.frames(cam)}
        tm = truth.gimbals[gimbal]
        rows = []
        for v in views:
            ft = frames.get(v.t_ns)
            if ft is None:
                continue
            th = tm.angles_from_ticks(v.pan_ticks, v.tilt_ticks)
            # the extreme reading of the move in the approach direction (a free axis's angle)
            ext = v.history.extreme(ft.t_true_ns, v.approach, v.history.goal) if v.history is not None else (v.pan_ticks, v.tilt_ticks)
            th_x = tm.angles_from_ticks(*ext)
            rows.append({"sweep": v.sweep, "approach": list(v.approach),
                         "ticks": [v.pan_ticks, v.tilt_ticks],
                         "err_deg": [float(np.degrees(ft.pan_rad - th[0])), float(np.degrees(ft.tilt_rad - th[1]))],
                         "err_extreme_deg": [float(np.degrees(ft.pan_rad - th_x[0])),
                                             float(np.degrees(ft.tilt_rad - th_x[1]))],
                         "play_deg": [float(np.degrees(p)) for p in ft.play_rad],
                         "poll_gap_max_ms": float(np.max(np.diff(v.history.t_ns)) * 1e-6) if v.history is not None
                         and len(v.history.t_ns) > 1 else None,
                         "n_polls": 0 if v.history is None else len(v.history.t_ns),
                         "stamp_minus_true_ms": (ft.t_stamp_ns - ft.t_true_ns) * 1e-6})
        if pickle_to:
            import pickle

            with open(pickle_to, "wb") as fh:
                pickle.dump({"views": views, "camera": truth.cameras[cam], "truth_model": tm,
                             "true_t": {v.t_ns: (frames[v.t_ns].t_true_ns, frames[v.t_ns].pan_rad, frames[v.t_ns].tilt_rad)
                                        for v in views if v.t_ns in frames}}, fh)
    finally:
        sess.close()
    out = {"gimbal": gimbal, "n_views": len(rows), "plan": {k: v for k, v in plan.items() if k != "views"},
           "servos": {k: {kk: imperf["servos"][k][kk] for kk in ("backlash_rad", "gravity_preload")}
                      for k in (str(g.pan_id), str(g.tilt_id))}, "rows": rows}
    for k, nm in enumerate(("pan", "tilt")):
        for a in (1, -1):
            for key in ("err_deg", "err_extreme_deg"):
                e = np.array([r[key][k] for r in rows if r["approach"][k] == a])
                if len(e):
                    out[f"{nm}_approach{a:+d}_{key}"] = {"mean": float(e.mean()), "std": float(e.std()), "n": len(e)}
    return out


def score_step2(gimbal: str = "gimbal0", settings=None, span_deg=(25.0, 20.0), pickle_to: str | None = None,
                rig_yaml=None) -> dict:
    """Step 2 of one gimbal alone (true intrinsics, lock-step clock), scored against the truth."""
    from calibration.axes import estimate_axes
    from calibration.procedure import ProcedureSettings
    from calibration.scoring import axis_errors
    from experiments.virtual_calibration import truth_with_error_models, virtual_session

    s = settings or ProcedureSettings()
    sess, vr = virtual_session(s, show_progress=False, lockstep=True, rig_yaml=rig_yaml)
    try:
        c = sess.gimbal_names.index(gimbal)
        g = sess.gios[c]
        truth, imperf = truth_with_error_models(vr)
        cam = truth.cameras[g.source.name]
        views, plan = sess.capture_step2(c)
        zero = tuple(float(t) for t in plan["start_ticks"]) if sess.wide_step2 else None
        if pickle_to:
            import pickle

            with open(pickle_to, "wb") as fh:
                pickle.dump({"views": views, "plan": plan, "camera": cam, "geos": sess.geos, "truth": truth,
                             "imperfections": imperf, "zero": zero, "ids": (g.pan_id, g.tilt_id),
                             "frames": {f.t_stamp_ns: f for f in vr.truth.frames(g.source.name)}}, fh)
        a = estimate_axes(cam, views, sess.geos, gimbal=gimbal, servo_ids=(g.pan_id, g.tilt_id),
                          gear_ratio=g.gear_ratio, zero_ticks=zero)
    finally:
        sess.close()
    tm = truth.gimbals[gimbal]
    kp, kt = (1.0 / np.degrees(ax.rad_per_tick) for ax in (tm.pan, tm.tilt))
    ticks = np.array([[tm.pan.zero_ticks + x * kp, tm.tilt.zero_ticks + y * kt]
                      for x in np.linspace(-span_deg[0], span_deg[0], 5) for y in np.linspace(-span_deg[1], span_deg[1], 5)])
    out = {"gimbal": gimbal, "plan": plan, "rms_px": a.rms_px, "n_views": a.n_views, "preloaded": list(a.preloaded),
           "backlash_deg": np.degrees(a.backlash_rad).tolist(), **axis_errors(a.model, tm, ticks)}
    for nm, span, k in (("pan", span_deg[0], kp), ("tilt", span_deg[1], kt)):
        ae, at = getattr(a.model, nm), getattr(tm, nm)
        tk = at.zero_ticks + np.linspace(-span, span, 201) * k
        d = (ae.encoder_error_ticks(tk) - at.encoder_error_ticks(tk)) * at.rad_per_tick
        out[f"{nm}_encoder_residual_deg"] = float(np.degrees(np.std(d)))
        out[f"{nm}_encoder_fourier_ticks"] = {"est": np.round(ae.encoder_fourier_ticks, 3).tolist(),
                                              "true": np.round(at.encoder_fourier_ticks, 3).tolist()}
    fc = a.flank_change
    out["tilt_flank_change"] = None if fc is None else {
        "at_tilt_deg": float(np.degrees(a.model.tilt.ticks_to_rad(fc.ticks))), "dead_band_deg": float(np.degrees(abs(
            a.approach_offset_rad[1]))), "sigma_deg": float(np.degrees(a.backlash_sigma_rad[1])),
        "true_dead_band_deg": float(np.degrees(imperf["servos"][str(g.tilt_id)]["backlash_rad"])),
        "bundle_cost_with_without_px2": [fc.cost, fc.cost_without]}
    # the pan axis in the camera frame at home-tilt readings -20, 0, +20 deg (where the error is)
    out["pan_direction_deg_at_tilt"] = {f"{y:+.0f}": axis_errors(a.model, tm, np.array([[tm.pan.zero_ticks, tm.tilt.zero_ticks
                                                                                         + y * kt]]))["pan_direction_deg"]
                                        for y in (-20.0, 0.0, 20.0)}
    return out


def score_rig_file(path) -> dict:
    """The ``--sim`` scores of a rig file against the shipped virtual rig's truth (same seeds: the
    same imperfections as the calibration run saw)."""
    from calibration.procedure import score_against_truth
    from calibration.scoring import error_model_errors
    from experiments.virtual_calibration import truth_with_error_models
    from hardware.rig import Rig
    from hardware.sim.virtual_rig import VirtualRig

    rig = Rig.load(path)
    truth, imperf = truth_with_error_models(VirtualRig.from_yaml())
    return {**score_against_truth(rig, truth), **error_model_errors(rig, truth, imperf)}


def isolate(pickle_path: str) -> dict:
    """Step 2 re-estimated from a ``--estimate --pickle`` file with its readings (a) as captured,
    (b) replaced by exact readings of the true model (each view's true angles through the true
    periodic error and dead band: what the error models can represent exactly, no hunting, no
    play misses), (c) the true angles themselves with no error model. (b) against (c) is the
    estimator's own bias with the error models on; (a) against (b) that of the readings. Also
    the views whose reading, through the true model, misses the true angle by > 0.005 deg."""
    import dataclasses
    import pickle

    from calibration.axes import estimate_axes
    from calibration.scoring import axis_errors

    with open(pickle_path, "rb") as fh:
        d = pickle.load(fh)
    gimbal = next(n for n, m in d["truth"].gimbals.items() if m.pan.servo_id == d["ids"][0])
    tm = d["truth"].gimbals[gimbal]
    imp = {int(k): v for k, v in d["imperfections"]["servos"].items()}
    back = [float(imp[i]["backlash_rad"]) for i in d["ids"]]
    frames = d["frames"]

    def exact(ax, th):  # the (non-integer) reading whose model angle is th
        h = ax.sign * th / ax.rad_per_tick + ax.zero_ticks
        p = h
        for _ in range(8):
            p = h + ax.encoder_error_ticks(p)
        return float(p)

    misses, vb, vc = [], [], []
    for v in d["views"]:
        f = frames[v.t_ns]
        play = np.asarray(f.play_rad)
        # the truth's reading model: the free pan on its approach's flank; the loaded tilt on
        # gravity's, past its balance angle (play > 0) one dead band above the reading's angle
        side = np.sign(play[1]) if abs(play[1]) > 0.25 * back[1] else 0.0
        th_read = (f.pan_rad + v.approach[0] * back[0] / 2, f.tilt_rad - (back[1] if side > 0 else 0.0))
        vb.append(dataclasses.replace(v, pan_ticks=exact(tm.pan, th_read[0]), tilt_ticks=exact(tm.tilt, th_read[1]),
                                      history=None, approach=(v.approach[0], 2 if side > 0 else 0)))
        vc.append(dataclasses.replace(v, pan_ticks=tm.pan.zero_ticks + tm.pan.sign * f.pan_rad / tm.pan.rad_per_tick,
                                      tilt_ticks=tm.tilt.zero_ticks + tm.tilt.sign * f.tilt_rad / tm.tilt.rad_per_tick,
                                      history=None, approach=(0, 0)))
    kp, kt = (1.0 / np.degrees(ax.rad_per_tick) for ax in (tm.pan, tm.tilt))
    ticks = np.array([[tm.pan.zero_ticks + x * kp, tm.tilt.zero_ticks + y * kt]
                      for x in np.linspace(-25, 25, 5) for y in np.linspace(-20, 20, 5)])
    kw = dict(gimbal=gimbal, servo_ids=d["ids"], gear_ratio=(tm.pan.gear_ratio, tm.tilt.gear_ratio),
              zero_ticks=d["zero"])
    out = {"gimbal": gimbal}
    for key, vs, extra in (("captured", d["views"], {}), ("exact_true_model", vb, {"force_preloaded": (False, True)}),
                           ("true_angles_no_error_model", vc, {"encoder_harmonics": 0, "gear_min_span_deg": np.inf})):
        if key == "exact_true_model":
            from calibration.axes import estimate_axes_once

            a = estimate_axes_once(d["camera"], vs, d["geos"], flank_step=(False, True), **extra, **kw)
        else:
            a = estimate_axes(d["camera"], vs, d["geos"], **extra, **kw)
        e = axis_errors(a.model, tm, ticks)
        out[key] = {"tilt_point_mm": e["tilt_point_mm"], "pan_point_mm": e["pan_point_mm"],
                    "tilt_direction_deg": e["tilt_direction_deg"], "n_views": a.n_views,
                    "tilt_gear_ticks": np.round(a.model.tilt.gear_fourier_ticks, 3).tolist()}
        if key == "captured":
            for v in a.views:
                f = frames[v.t_ns]
                ep = f.pan_rad - (float(tm.pan.ticks_to_rad(v.pan_ticks)) - v.approach[0] * back[0] / 2)
                if abs(np.degrees(ep)) > 0.005:
                    misses.append({"sweep": v.sweep, "pan_deg": float(np.degrees(f.pan_rad)), "pan_error_deg": float(np.degrees(ep))})
    out["tilt_gear_true_ticks"] = np.round(tm.tilt.gear_fourier_ticks, 3).tolist()
    out["captured_pan_reading_misses"] = misses
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--gimbal", default="gimbal0")
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--out")
    ap.add_argument("--pickle", help="also keep the views and their truth here (offline analysis)")
    ap.add_argument("--estimate", action="store_true", help="step 2 alone, its estimate scored against the truth")
    ap.add_argument("--single-board", action="store_true", help="with --estimate: the one board straight ahead")
    ap.add_argument("--rig-yaml", help="with --estimate: another virtual rig (e.g. one imperfection switched off)")
    ap.add_argument("--score-rig", metavar="F.yaml", help="score this rig file against the truth and stop")
    ap.add_argument("--isolate", metavar="F.pkl", help="re-estimate a --estimate --pickle file's step 2 with exact readings too")
    a = ap.parse_args()
    if a.isolate:
        print(json.dumps(isolate(a.isolate), indent=1, default=float))
        return
    if a.score_rig:
        print(json.dumps(score_rig_file(a.score_rig), indent=1, default=float))
        return
    if a.estimate:
        from calibration.procedure import ProcedureSettings

        s = ProcedureSettings(axis_pan_boards=(), axis_tilt_boards=()) if a.single_board else ProcedureSettings()
        print(json.dumps(score_step2(a.gimbal, s, pickle_to=a.pickle, rig_yaml=a.rig_yaml), indent=1, default=float))
        return
    res = diagnose(a.gimbal, fast=not a.full, pickle_to=a.pickle)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(res, fh, indent=1)
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}, indent=1))


if __name__ == "__main__":
    main()
