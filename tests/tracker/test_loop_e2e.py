"""End-to-end runs of the tracking loop.

Two levels:

- on the fakes of ``loop_fakes`` (projected corners instead of images, a motion model behind a
  DYNAMIXEL-like bus): the loop's threads, pairing, encoder interpolation, estimation, filter,
  control and the fault paths, in a few seconds each;
- on the virtual rig (rendered frames, simulated servos over the real protocol on a pty),
  scored against the simulator's truth after the run.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # loop_fakes, whatever the import mode

from loop_fakes import FakeDetector, build  # noqa: E402

from tracker.loop import Tracker, TrackerConfig  # noqa: E402


def _run_fake(duration_s: float, *, during=None, drop_probability=0.0, occlude=None, seed=0, config=None):
    rig, board, scene, servos, bus, cams = build(seed=seed, drop_probability=drop_probability)
    tr = Tracker(rig, cams, bus, board=board, detector_factory=FakeDetector, config=config or TrackerConfig())
    scene.t0_ns = time.monotonic_ns()  # the crane starts moving when the loop starts
    if occlude is not None:
        a, b = occlude
        scene.occluded.append((scene.t0_ns + int(a * 1e9), scene.t0_ns + int(b * 1e9)))
    calls = []

    def status(t):
        if during is not None:
            calls.append(during(t, bus, scene))

    stats = tr.run(duration_s, status=status, status_period_s=0.25)
    return tr, stats, scene, bus


def _tip_errors_m(tr, scene, t_from_s=0.0, filtered=False):
    out = []
    for r in tr.results:
        p = r.tip_filtered_world_m if filtered else r.tip_world_m
        if p is not None and (r.t_ns - scene.t0_ns) * 1e-9 >= t_from_s:
            out.append(np.linalg.norm(p - scene.tip_world_m(r.t_ns)))
    return np.array(out)


def test_fake_rig_tracks_the_tip_and_keeps_it_in_view():
    tr, st, scene, bus = _run_fake(4.0)
    frames_expected = 30 * 4.0
    assert st.frames >= 0.6 * frames_expected
    err = _tip_errors_m(tr, scene)
    assert len(err) >= 0.9 * st.frames
    rms = math.sqrt(np.mean(err**2))
    assert rms < 0.0025, f"tip RMS {rms * 1e3:.2f} mm"
    after_1s = [r for r in tr.results if (r.t_ns - scene.t0_ns) > 1e9]
    assert after_1s and not any(any(r.lost.values()) for r in after_1s)
    # ROI tracking once the filter runs
    assert sum(all(v is not None for v in r.roi_px.values()) for r in after_1s) >= 0.9 * len(after_1s)
    assert st.encoder_rate_hz >= 200.0
    assert bus.configured and not any(bus.torque.values())  # torque off at stop
    # the result fields are filled consistently
    r = tr.results[-1]
    assert set(r.T_world_cam) == {"cam0", "cam1"} and set(r.angles_rad) == {"gimbal0", "gimbal1"}
    assert r.marker_corners_world_m.shape == (len(r.marker_ids), 4, 3)
    assert r.triangulation_residual.shape == (len(r.marker_ids),)
    assert r.boom is not None and abs(r.boom["slew_rad"] - scene.slew(r.t_ns)) < math.radians(0.5)
    assert r.boom["radius_m"] == pytest.approx(scene.radius_m, abs=0.01)
    assert {"total", "detect_cam0", "triangulate", "filter", "control"} <= set(r.latency_ms)
    assert all(np.isfinite(v) for v in r.control_rad_s["gimbal0"])


def test_survives_a_servo_silent_for_two_seconds():
    def during(t, bus, scene):
        if not getattr(bus, "_silenced", False) and (t.clock() - scene.t0_ns) > 1.0e9:
            bus.silence(1, 2.0)  # gimbal0 pan stops answering
            bus._silenced = True

    tr, st, scene, bus = _run_fake(5.0, during=during)
    assert st.faults["servo_silent_s"] >= 1.8
    assert st.faults["stale_encoder"] > 0
    # tracking resumes after the servo comes back (1 s + 2 s): tips measured again
    late = [r for r in tr.results if (r.t_ns - scene.t0_ns) > 3.6e9]
    assert late and sum(r.tip_world_m is not None for r in late) >= 0.8 * len(late)
    err = _tip_errors_m(tr, scene, t_from_s=3.6)
    assert math.sqrt(np.mean(err**2)) < 0.003


def test_survives_a_camera_dropping_frames():
    tr, st, scene, bus = _run_fake(4.0, drop_probability=0.2, seed=3)
    assert st.dropped["cam0_source"] + st.dropped["cam1_source"] > 0
    assert st.dropped["unpaired"] > 0  # partners of dropped frames
    assert st.frames >= 0.4 * 30 * 4.0
    err = _tip_errors_m(tr, scene)
    assert math.sqrt(np.mean(err**2)) < 0.003


def test_occluded_board_is_bridged_and_reacquired():
    tr, st, scene, bus = _run_fake(4.5, occlude=(1.5, 2.5))
    during = [r for r in tr.results if 1.55e9 < (r.t_ns - scene.t0_ns) < 2.45e9]
    assert during and all(r.tip_world_m is None for r in during)
    # the filter bridges with its prediction and the gimbals follow it
    bridged = [r for r in during if r.tip_filtered_world_m is not None]
    assert len(bridged) >= 0.8 * len(during)
    pred_err = [np.linalg.norm(r.tip_filtered_world_m - scene.tip_world_m(r.t_ns)) for r in bridged]
    assert max(pred_err) < 0.15
    after = [r for r in tr.results if (r.t_ns - scene.t0_ns) > 3.0e9]
    assert after and all(r.tip_world_m is not None for r in after)
    assert st.faults["reacquisitions"] > 0
    assert st.faults["lost_frames"] >= len(during)
