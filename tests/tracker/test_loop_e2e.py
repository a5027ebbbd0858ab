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

from loop_fakes import FakeDetector, build, fake_config  # noqa: E402

from tracker.config import PlayConfig, TrackerConfig  # noqa: E402
from tracker.loop import Tracker  # noqa: E402


def _run_fake(duration_s: float, *, during=None, drop_probability=0.0, occlude=None, seed=0, config=None,
              noise_px=0.2):
    rig, board, scene, servos, bus, cams = build(seed=seed, drop_probability=drop_probability, noise_px=noise_px)
    tr = Tracker(rig, cams, bus, board=board, detector_factory=FakeDetector, config=config or fake_config())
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
    # the 0.2 px corner noise dominates on this geometry: 2.43-2.46 mm RMS in 4 runs, 2.51 once in CI, and
    # the RMS of ~120 heavy-tailed errors (max 6-7 mm) moves by several %; the loop's own error is
    # bounded tightly by the noise-free test below
    assert rms < 0.003, f"tip RMS {rms * 1e3:.2f} mm"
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


def test_fake_rig_without_pixel_noise_tracks_within_the_loops_own_error():
    # what is left without corner noise is the loop's: pairing, encoder interpolation, filter
    # (0.65-0.78 mm RMS measured, on a quiet machine and with the loop starved of CPU)
    tr, st, scene, bus = _run_fake(4.0, noise_px=0.0)
    err = _tip_errors_m(tr, scene)
    assert len(err) >= 0.9 * st.frames > 0
    rms = math.sqrt(np.mean(err**2))
    assert rms < 0.0012, f"tip RMS {rms * 1e3:.2f} mm"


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


# ============================================================================ virtual rig
def _virtual_rig_run(duration_s: float, *, faults=None, motion=True):
    """Run the tracker on the virtual rig with every imperfection the simulator-truth rig file
    cannot describe switched off (``ideal_config``: only the backlash the loop compensates stays),
    gimbals pre-aimed at the tip (test staging through truth, as an operator pointing the cameras
    at start): the loop's own accuracy when the rig file is right. The honest rig's errors are
    the experiments' (tests/tracker/test_experiments.py). ``faults`` is called with
    (vr, t_since_start_s) from the status callback."""
    from hardware.dynamixel import DynamixelBus
    from hardware.sim.operator import point_gimbals
    from hardware.sim.scene import motion_from_dict
    from hardware.sim.virtual_rig import VirtualRig, ideal_config, load_config

    cfg = ideal_config(load_config())
    cfg["servo_defaults"]["backlash_deg"] = 0.03
    vr = VirtualRig(cfg)
    vr.start(cameras=False, motion=False)
    rig = vr.truth_rig()
    bus = DynamixelBus(vr.port, vr.bus_baudrate)
    bus.open()
    try:
        point_gimbals(vr, bus, vr.truth_tip_world_m(), truth=rig)
        cfg = TrackerConfig(frame_period_s=1.0 / vr.camera_settings.frame_rate_hz, play=PlayConfig(backlash_rad=math.radians(0.03)))
        tr = Tracker(rig, vr.cameras, bus, config=cfg)
        t0 = time.monotonic()

        def status(t):
            if faults is not None:
                faults(vr, time.monotonic() - t0)

        tr.start()
        if motion:
            vr.crane.set_motion(motion_from_dict(vr.config["crane"]["motion"]))
        stats = tr.run(duration_s, status=status, status_period_s=0.1)
        torque = {i: bus.torque_enabled(i) for i in sorted(vr.servos)}
    finally:
        bus.close()
        vr.stop()
    return vr, tr, stats, torque


def _vr_errors(vr, tr, t_from_ns=0, accepted_only=False):
    return np.array([np.linalg.norm(r.tip_world_m - vr.truth_tip_world_m(r.t_ns)) for r in tr.results
                     if r.tip_world_m is not None and r.t_ns >= t_from_ns and not (accepted_only and r.gated)])


def test_virtual_rig_short_run_is_accurate():
    """CI variant: 8 s of the scripted slew on the virtual rig, scored against truth."""
    vr, tr, st, torque = _virtual_rig_run(8.0)
    err = _vr_errors(vr, tr)
    assert len(err) >= 5, f"only {len(err)} measured tips in {st.frames} frames ({st.faults})"
    assert np.median(err) < 0.005, f"median tip error {np.median(err) * 1e3:.2f} mm"
    r = [r for r in tr.results if r.tip_world_m is not None][-1]
    assert r.boom is not None and abs(math.remainder(r.boom["slew_rad"] - vr.crane.state(r.t_ns).slew_rad, 2 * math.pi)) < 0.01
    assert not any(torque.values())


@pytest.mark.slow
def test_virtual_rig_tracks_the_slewing_crane_through_faults():
    """One short run with every fault: a camera dropping 20 % of its frames throughout, the
    board occluded for 1 s, servo 3 (gimbal1 pan) silent for 2 s. Scored against truth."""
    marks = {}

    def faults(vr, t):
        if "drop" not in marks:
            vr.cameras["cam1"].drop_probability = 0.2
            marks["drop"] = time.monotonic_ns()
        if t > 4.0 and "occlude" not in marks:
            vr.scene.occlude("tip_board", 1.0)
            marks["occlude"] = time.monotonic_ns()
        if t > 7.0 and "silence" not in marks:
            vr.bus.faults.silence(3, 2.0)
            marks["silence"] = time.monotonic_ns()

    vr, tr, st, torque = _virtual_rig_run(13.0, faults=faults)
    assert st.frames > 2 * 13.0  # alive (the rate depends on the machine's load)
    # the faults were seen and survived
    assert st.dropped["cam1_source"] > 0
    assert st.faults["servo_silent_s"] >= 1.5
    occ0 = marks["occlude"]
    during = [r for r in tr.results if occ0 + 0.2e9 < r.t_ns < occ0 + 0.8e9]
    assert during and all(r.tip_world_m is None for r in during)
    # re-acquired after the occlusion, and after the servo came back (the counts depend on the
    # machine's load, so only "measured again" is asserted)
    after_occ = [r for r in tr.results if occ0 + 1.2e9 < r.t_ns < marks["silence"]]
    assert any(r.tip_world_m is not None for r in after_occ)
    after_silence = [r for r in tr.results if r.t_ns > marks["silence"] + 2.2e9]
    assert any(r.tip_world_m is not None for r in after_silence)
    # accuracy against truth (median: robust to the loaded machine's timing outliers)
    err = _vr_errors(vr, tr)
    assert len(err) > 30
    assert np.median(err) < 0.004, f"median tip error {np.median(err) * 1e3:.2f} mm"
    # the target stayed in both cameras' (true) views on every frame after the start
    from vision.transforms import invert_T

    for cam, model in vr.true_cameras.items():
        frames = [ft for ft in vr.truth.frames(cam) if ft.t_true_ns > marks["drop"] + 1e9]
        uv = np.array([model.project_world(invert_T(ft.T_world_cam), np.asarray(ft.tip_world_m)[None])[0] for ft in frames])
        assert model.in_image(uv).mean() > 0.97, cam
    assert not any(torque.values())  # torque off after the run


@pytest.mark.slow
def test_virtual_rig_tip_accuracy_while_slewing():
    """30 s of the scripted slew with the true rig: tip RMS against truth (target <= 2 mm), over
    the published measurements (those the innovation gate accepted, as `stereotrack track`)."""
    vr, tr, st, torque = _virtual_rig_run(30.0)
    err = _vr_errors(vr, tr, t_from_ns=min(r.t_ns for r in tr.results) + int(3e9), accepted_only=True)
    rms = math.sqrt(np.mean(err**2))
    assert rms < 0.002, f"tip RMS {rms * 1e3:.2f} mm, median {np.median(err) * 1e3:.2f} mm over {len(err)}"


def test_sigint_ends_a_run_cleanly(tmp_path):
    """`stereotrack track` interrupted by SIGINT: exit 0, torque off, summary printed,
    recording flushed and readable."""
    import json
    import signal
    import subprocess

    rrd = tmp_path / "run.rrd"
    exe = Path(sys.executable).parent / "stereotrack"
    p = subprocess.Popen([str(exe), "track", "--duration", "60", "--json", "--record", str(rrd)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait for tracking data in the recording (its static part, the rig document and the
        # viewer layout, is ~70 kB): start-up (imports, gain design, servo set-up) takes 5-15 s
        # depending on the machine's load, so a fixed sleep would test the load
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline and p.poll() is None:
            if rrd.is_file() and rrd.stat().st_size > 300_000:
                break
            time.sleep(0.25)
        time.sleep(1.0)  # a few more frames
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-2000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["interrupted"] is True and summary["torque_off"] is True
    assert summary["frames"] > 0
    from tracker.recording import RecordingReader

    with RecordingReader(rrd) as rec:
        ents = rec.entities()
    assert any(e.startswith("timeseries/latency") for e in ents)
    assert "world/cam0" in ents
