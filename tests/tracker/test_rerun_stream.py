"""rerun streaming: what the publisher writes is what the catalog/dataframe reader gives back."""

from __future__ import annotations

import time

import numpy as np
import pytest

from tracker.recording import (
    RecordingReader,
    read_recording,
    scalar_series,
    summarize,
    tip_track,
    transform_series,
    transforms,
)
from tracker.rerun_stream import RerunPublisher
from tracker.types import StereoResult
from vision.camera import CameraModel
from vision.errors import InputError
from vision.gimbal import AxisModel, GimbalModel
from vision.transforms import exp_so3, make_T

T0_NS = 1_234_567_890_123


def _rig():
    from hardware.rig import Rig

    cam = CameraModel(K=[[2727.0, 0, 813.0], [0, 2727.0, 618.0], [0, 0, 1]], image_size=(1626, 1236))
    gimbals = {}
    for i in range(2):
        gimbals[f"gimbal{i}"] = GimbalModel(
            camera=f"cam{i}",
            pan=AxisModel(servo_id=2 * i + 1, omega=[0, 0, 1], q_m=[0, 0, 0]),
            tilt=AxisModel(servo_id=2 * i + 2, omega=[0, 1, 0], q_m=[0, 0, 0]),
            T_world_gimbal=make_T(t=[4.0 * i, 0.0, 1.2]),
        )
    return Rig(name="test", cameras={"cam0": cam, "cam1": cam}, gimbals=gimbals, provenance="test",
               T_world_crane=make_T(t=[2.0, 5.0, 0.0]))


def _results(n: int, seed: int = 7):
    """Synthetic results with every optional field exercised (lost tips, varying marker count)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        m = i % 4  # 0..3 markers
        ids = rng.choice(250, size=m, replace=False)
        tip = rng.uniform(-5, 5, 3) if i % 5 else None
        R = exp_so3(rng.normal(size=3))
        T_cam = make_T(R, rng.normal(size=3))
        out.append(
            StereoResult(
                frame_index=i,
                t_ns=T0_NS + i * 33_333_333 + int(rng.integers(0, 1000)),
                T_world_cam={"cam0": T_cam, "cam1": make_T(t=[4.0, 0, 1.2])},
                angles_rad={"gimbal0": (0.01 * i, -0.02 * i), "gimbal1": (0.3, 0.4)},
                marker_ids=ids,
                marker_corners_world_m=rng.normal(size=(m, 4, 3)),
                tip_world_m=tip,
                tip_filtered_world_m=None if tip is None else tip + 1e-3,
                tip_velocity_m_s=np.array([0.1, 0.2, 0.3]),
                T_world_board=None if tip is None else make_T(R, tip),
                boom={"slew_rad": 0.1 * i, "boom_rad": 1.0, "radius_m": 3.0, "height_m": 2.0} if tip is not None else None,
                image_error_px={"gimbal0": (float(i), -float(i)), "gimbal1": (np.nan, np.nan)},
                control_rad_s={"gimbal0": (0.5, -0.5), "gimbal1": (0.0, 0.0)},
                latency_ms={"total": 5.0 + 0.1 * i, "detect_cam0": 2.0},
                dropped={"cam0": i // 10, "unpaired": 0},
                lost={"cam0": tip is None, "cam1": False},
                triangulation_residual=np.full(m, 1e-4),
                fit_rms_m=2e-4 if tip is not None else None,
            )
        )
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """One recording with static scene, 120 results and decimated images, read back once."""
    path = tmp_path_factory.mktemp("rec") / "run.rrd"
    rig = _rig()
    results = _results(120)
    img = np.full((1236, 1626), 80, np.uint8)
    img[500:700, 700:900] = 220
    with RerunPublisher(record_path=path, image_every_n=10, recording_id="test-run") as pub:
        pub.start(rig)
        for r in results:
            assert pub.publish(r, tip_error_mm=1.5 if r.tip_world_m is not None else None)
            pub.publish_images({"cam0": img, "cam1": img},
                               {"cam0": (np.array([3]), np.array([[[700, 500], [900, 500], [900, 700], [700, 700]]], float))},
                               roi_px={"cam0": (650, 450, 300, 300)})
            time.sleep(0.004)  # a 250 Hz loop: the worker keeps up with decimated images
    with RecordingReader(path) as reader:
        rec = reader.read()
        entities = reader.entities()
    return path, rig, results, rec, entities, pub


def test_static_scene(written):
    path, rig, _, rec, _, _ = written
    for name, g in rig.gimbals.items():
        es = rec[f"world/{name}"]
        assert es.static
        np.testing.assert_allclose(transforms(es)[0], g.T_world_gimbal, atol=1e-6)
        cam = rig.cameras[g.camera]
        pin = rec[f"world/{g.camera}"]
        K = pin.static_value("image_from_camera").reshape(3, 3).T  # column-major
        np.testing.assert_allclose(K, cam.K, rtol=1e-6)
        np.testing.assert_allclose(pin.static_value("resolution").ravel(), cam.image_size)
    np.testing.assert_allclose(transforms(rec["world/crane"])[0], rig.T_world_crane, atol=1e-6)
    assert "gimbal0" in str(rec["meta/rig"].static_value("text").ravel()[0])


def test_tip_positions_and_timelines_exact(written):
    path, _, results, rec, _, _ = written
    t_ns, frame, tip = tip_track(path)
    seen = [r for r in results if r.tip_world_m is not None]
    assert len(frame) == len(seen)
    np.testing.assert_array_equal(frame, [r.frame_index for r in seen])
    np.testing.assert_array_equal(t_ns, [r.t_ns for r in seen])  # capture time to the ns
    np.testing.assert_array_equal(tip, np.array([r.tip_world_m for r in seen], dtype=np.float32))
    _, _, filt = tip_track(path, filtered=True)
    np.testing.assert_array_equal(filt, np.array([r.tip_filtered_world_m for r in seen], dtype=np.float32))


def test_per_frame_entities(written):
    path, _, results, rec, entities, _ = written
    # camera poses every frame, exact to float32
    es = rec["world/cam0"]
    np.testing.assert_array_equal(es.frame, np.arange(len(results)))
    T = transforms(es)
    np.testing.assert_allclose(T, np.stack([r.T_world_cam["cam0"] for r in results]), atol=1e-6)
    # markers: ragged rows, class ids = marker ids per corner
    mk = rec["world/markers"]
    rows = mk.rows("positions")
    cls = mk.rows("class_ids")
    for r, p, c in zip(results, rows, cls, strict=True):
        np.testing.assert_array_equal(p, r.marker_corners_world_m.reshape(-1, 3).astype(np.float32))
        np.testing.assert_array_equal(c, np.repeat(r.marker_ids, 4))
    # scalar series
    t, f, v = scalar_series(path, "timeseries/latency/total")
    np.testing.assert_allclose(v, [r.latency_ms["total"] for r in results])
    _, f_err, ex = scalar_series(path, "timeseries/image_error/gimbal0/x")
    np.testing.assert_array_equal(ex, np.arange(len(results), dtype=float))
    assert "timeseries/image_error/gimbal1/x" not in entities  # NaN (unknown) is not logged
    _, f_pan, pan = scalar_series(path, "timeseries/encoder/gimbal0/pan")
    np.testing.assert_allclose(pan, 0.01 * np.arange(len(results)))
    _, f_e, err = scalar_series(path, "timeseries/tip_error_mm")
    assert len(err) == sum(r.tip_world_m is not None for r in results) and np.all(err == 1.5)
    lost = rec["timeseries/lost/cam0"].scalars()
    np.testing.assert_array_equal(lost, [1.0 if r.tip_world_m is None else 0.0 for r in results])
    _, _, slew = scalar_series(path, "timeseries/boom/slew_rad")
    np.testing.assert_allclose(slew, [r.boom["slew_rad"] for r in results if r.boom])
    board = transform_series(path, "world/board")[2]
    np.testing.assert_allclose(board, [r.T_world_board for r in results if r.T_world_board is not None], atol=1e-5)
    for name in ("world/tip_trail", "world/boom", "world/cam0/image", "world/cam0/image/detections",
                 "world/cam0/image/roi", "timeseries/pid/gimbal0/pan", "timeseries/dropped/cam0"):
        assert name in entities, name


def test_images_decimated_and_summary(written):
    path, _, results, _, _, pub = written
    s = summarize(path)
    assert s["frames"] == len(results)
    assert s["frame_range"] == [0, len(results) - 1]
    assert s["capture_time_ns"] == [results[0].t_ns, results[-1].t_ns]
    # decimation: one image set per 10 calls; each either logged or dropped (never blocks)
    assert pub.stats.images_sent + pub.stats.images_dropped == len(results) // 10
    assert pub.stats.images_sent >= len(results) // 20
    assert s["images"]["world/cam0/image"] == pub.stats.images_sent
    assert s["images"]["world/cam1/image"] == pub.stats.images_sent
    assert s["size_bytes"] < 5_000_000
    rec = read_recording(path, contents="/world/cam0/image")
    blob = rec["world/cam0/image"].rows("blob")[0]
    import cv2

    img = cv2.imdecode(np.asarray(blob, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (1236, 1626) and abs(int(img[600, 800]) - 220) < 8


def test_queue_full_drops_and_never_blocks(tmp_path):
    path = tmp_path / "drops.rrd"
    pub = RerunPublisher(record_path=path, max_queue=8)
    pub.start(None)
    pub.pause_worker(True)
    time.sleep(0.4)  # let the worker park (it polls every batch_s = 0.2 s)
    results = _results(50)
    t0 = time.perf_counter()
    accepted = [pub.publish(r) for r in results]
    dt = time.perf_counter() - t0
    assert dt < 0.05, f"publish blocked: {dt * 1e3:.1f} ms for 50 calls"
    assert sum(accepted) <= 9  # the queue, plus at most one already taken by the worker
    assert pub.stats.dropped == 50 - sum(accepted)
    pub.pause_worker(False)
    pub.close()
    _, frame, _ = tip_track(path)
    kept = [r.frame_index for r, ok in zip(results, accepted, strict=True) if ok and r.tip_world_m is not None]
    np.testing.assert_array_equal(frame, kept)


def test_close_after_many_frames_is_readable(tmp_path):
    path = tmp_path / "many.rrd"
    results = _results(3000, seed=3)
    pub = RerunPublisher(record_path=path, max_queue=4096)
    pub.start(None)
    for r in results:
        pub.publish(r)
    pub.close(timeout_s=20.0)
    assert pub.stats.dropped == 0
    _, frame, tip = tip_track(path)
    assert len(frame) == sum(r.tip_world_m is not None for r in results)
    last_tip = [r.tip_world_m for r in results if r.tip_world_m is not None][-1]
    np.testing.assert_array_equal(tip[-1], last_tip.astype(np.float32))
    assert pub.publish(results[0]) is False  # closed


def test_two_publishers_are_independent(tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    ra, rb = _results(10, seed=1), _results(20, seed=2)
    with RerunPublisher(record_path=a) as pa, RerunPublisher(record_path=b) as pb:
        pa.start(None)
        pb.start(None)
        for r in ra:
            pa.publish(r)
        for r in rb:
            pb.publish(r)
    assert summarize(a)["frames"] == 10 and summarize(b)["frames"] == 20


def test_spawn_without_display_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    import sys

    if not sys.platform.startswith("linux"):
        pytest.skip("display detection is for Linux")
    with pytest.raises(InputError, match="cannot spawn a rerun viewer"):
        RerunPublisher(spawn=True)


def test_reader_rejects_non_recordings(tmp_path):
    bad = tmp_path / "x.rrd"
    bad.write_bytes(b"hello world")
    with pytest.raises(InputError, match="not a rerun recording"):
        read_recording(bad)
    with pytest.raises(InputError, match="not found"):
        read_recording(tmp_path / "missing.rrd")


# ---------------------------------------------------------------------- stereotrack replay
def _cli(argv, capsys):
    from stereotrack.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_replay_dry_run_json(written, capsys):
    import json

    path, _, results, _, _, _ = written
    code, out, _ = _cli(["replay", str(path), "--dry-run", "--json"], capsys)
    assert code == 0
    s = json.loads(out)
    assert s["frames"] == len(results)
    assert s["tip_samples"] == sum(r.tip_world_m is not None for r in results)
    assert "world/tip" in s["entities"] and "world/cam1" in s["entities"]
    assert s["duration_s"] == pytest.approx((results[-1].t_ns - results[0].t_ns) / 1e9)


def test_replay_viewer_without_display_fails_in_one_line(written, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code, out, err = _cli(["replay", str(written[0])], capsys)
    assert code == 2
    assert err.startswith("stereotrack: error: cannot spawn a rerun viewer") and err.count("\n") == 1


def test_replay_bad_file(tmp_path, capsys):
    bad = tmp_path / "bad.rrd"
    bad.write_text("not a recording")
    code, _, err = _cli(["replay", str(bad), "--dry-run"], capsys)
    assert code == 2 and "not a rerun recording" in err


def test_replay_serve_prints_url(written, capsys):
    import json

    code, out, _ = _cli(["replay", str(written[0]), "--serve", "--port", "0", "--duration", "0.3", "--json"], capsys)
    assert code == 0
    s = json.loads(out)
    assert s["url"].startswith("rerun+http://") and s["url"].endswith("/proxy")
    assert s["frames"] == len(written[2])


# ---------------------------------------------------------------------- frames offered by a tap
class _FakeSource:
    def __init__(self, cam, frames):
        self.name = cam
        self._frames = list(frames)
        self.stats = "stats of the wrapped source"

    def read(self, timeout_s=1.0):
        return self._frames.pop(0) if self._frames else None


def test_image_tap_matches_frames_to_results_by_time(tmp_path):
    from hardware.cameras import Frame
    from tracker.rerun_images import ImageTap

    path = tmp_path / "tap.rrd"
    n = 40
    period = 33_333_333
    results = []
    for i, r in enumerate(_results(n, seed=11)):
        # each pair's detections differ, so a mismatched image/result pairing would show
        ids = np.array([i])
        corners = np.array([[[10 + i, 20], [30 + i, 20], [30 + i, 40], [10 + i, 40]]], float)
        results.append(StereoResult(frame_index=i, t_ns=T0_NS + i * period, T_world_cam=r.T_world_cam,
                                    angles_rad=r.angles_rad, detections={"cam0": (ids, corners)},
                                    roi_px={"cam0": (i, i, 100, 100)}))
    img = np.zeros((120, 160), np.uint8)
    # exposures 3 ms off the pair time (the pair time is the mean of the two cameras')
    frames = [Frame(camera="cam0", seq=i, t_exposure_ns=T0_NS + i * period + 3_000_000, image=img) for i in range(n)]
    pub = RerunPublisher(record_path=path, image_every_n=5)
    pub.start(None)
    tap = ImageTap(_FakeSource("cam0", frames), pub)
    assert tap.stats == "stats of the wrapped source" and tap.name == "cam0"
    for r in results:
        assert tap.read() is not None  # the frame is read before its result exists
        pub.publish(r)
        time.sleep(0.002)
    pub.close()
    rec = read_recording(path, contents=["/world/cam0/image/**"])
    det = rec["world/cam0/image/detections"]
    np.testing.assert_array_equal(det.frame, np.arange(0, n, 5))
    for f, strip, cls in zip(det.frame, det.rows("strips"), det.rows("class_ids"), strict=True):
        assert cls[0] == f
        assert strip[0][0][0] == pytest.approx(10 + f)
    roi = rec["world/cam0/image/roi"]
    np.testing.assert_array_equal(roi.frame, np.arange(0, n, 5))
    img_es = read_recording(path, contents="/world/cam0/image")["world/cam0/image"]
    np.testing.assert_array_equal(img_es.frame, np.arange(0, n, 5))
    np.testing.assert_array_equal(img_es.capture_time_ns, T0_NS + np.arange(0, n, 5) * period)


# ---------------------------------------------------------------------- with the real loop
def test_loop_results_round_trip_through_a_recording(tmp_path):
    """The tracker (on the fast fakes of loop_fakes) publishes to a RerunPublisher sink, frames
    through ImageTap; what the loop kept equals what the recording gives back."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from loop_fakes import FakeDetector, build, fake_config

    from tracker.loop import Tracker
    from tracker.rerun_images import ImageTap

    rig, board, _scene, _servos, bus, cams = build(seed=0)
    path = tmp_path / "loop.rrd"
    pub = RerunPublisher(record_path=path, image_every_n=5)
    pub.start(rig)
    cams = {c: ImageTap(s, pub) for c, s in cams.items()}
    tr = Tracker(rig, cams, bus, board=board, detector_factory=FakeDetector, config=fake_config(), sinks=[pub])
    st = tr.run(2.0)
    pub.close()
    results = list(tr.results)
    assert st.frames == len(results) > 10
    assert pub.stats.dropped == 0 and pub.stats.errors == 0
    rec = read_recording(path)
    cam0 = rec["world/cam0"]
    posed = [r for r in results if "cam0" in r.T_world_cam]  # no pose while the encoders are stale
    assert len(posed) > 10
    np.testing.assert_array_equal(cam0.frame, [r.frame_index for r in posed])
    np.testing.assert_array_equal(cam0.capture_time_ns, [r.t_ns for r in posed])
    np.testing.assert_allclose(transforms(cam0), [r.T_world_cam["cam0"] for r in posed], atol=1e-5)
    _, frame, tip = tip_track(path)
    seen = [r for r in results if r.tip_world_m is not None]
    np.testing.assert_array_equal(frame, [r.frame_index for r in seen])
    if seen:
        np.testing.assert_array_equal(tip, np.array([r.tip_world_m for r in seen], dtype=np.float32))
    _, f_tot, total = scalar_series(path, "timeseries/latency/total")
    assert len(total) == len(results)  # the loop's last stages made it into every row
    assert "world/gimbal1" in rec and "world/crane" in rec


def test_sigint_leaves_a_readable_recording(tmp_path):
    """A process streaming results gets SIGINT; its ``finally: close()`` flushes the file."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    path = tmp_path / "sigint.rrd"
    ready = tmp_path / "ready"
    script = f"""
import sys, time, pathlib, dataclasses, signal
# Ctrl-C as in a terminal: a child of a background job starts with SIGINT ignored (POSIX)
signal.signal(signal.SIGINT, signal.default_int_handler)
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_rerun_stream import _results
from tracker.rerun_stream import RerunPublisher
pub = RerunPublisher(record_path={str(path)!r})
pub.start(None)
results = _results(100)
try:
    i = 0
    while True:
        pub.publish(dataclasses.replace(results[i % 100], frame_index=i))
        i += 1
        if i == 50:
            pathlib.Path({str(ready)!r}).touch()
        time.sleep(0.002)
except KeyboardInterrupt:
    pass
finally:
    pub.close()
    print(pub.stats.sent, flush=True)
"""
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=str(Path(__file__).parents[2]))
    deadline = time.monotonic() + 60
    while not ready.exists():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the publishing process did not start"
        time.sleep(0.05)
    time.sleep(0.5)
    t1 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert time.monotonic() - t1 < 30, "close() after SIGINT took too long"
    assert proc.returncode == 0, err
    sent = int(out.split()[-1])
    s = summarize(path)
    assert s["frames"] == sent >= 50


def test_truth_added_after_the_run(tmp_path):
    path = tmp_path / "truth.rrd"
    results = _results(30)
    truth = np.random.default_rng(5).normal(size=(30, 3))
    err = np.array([np.nan if r.tip_world_m is None else 1e3 * np.linalg.norm(r.tip_world_m - truth[i])
                    for i, r in enumerate(results)])
    with RerunPublisher(record_path=path) as pub:
        pub.start(None)
        for r in results:
            pub.publish(r)
        assert pub.publish_truth([r.frame_index for r in results], [r.t_ns for r in results], truth, err)
        with pytest.raises(InputError, match="differ in length"):
            pub.publish_truth([0], [0, 1], truth[:1])
    rec = read_recording(path)
    tt = rec["world/tip_truth"]
    np.testing.assert_array_equal(tt.frame, np.arange(30))
    np.testing.assert_array_equal(tt.values("positions").reshape(-1, 3), truth.astype(np.float32))
    _, f, e = scalar_series(path, "timeseries/tip_error_mm")
    np.testing.assert_array_equal(f, [r.frame_index for r in results if r.tip_world_m is not None])
    np.testing.assert_allclose(e, err[~np.isnan(err)])


def test_sample_recording_follows_the_schema():
    """recordings/sample.rrd (made by `stereotrack track`) is small, readable and has the
    documented entities on both timelines."""
    from pathlib import Path

    path = Path(__file__).parents[2] / "recordings" / "sample.rrd"
    if not path.exists():
        pytest.skip("recordings/sample.rrd not generated yet (see recordings/README.md)")
    assert path.stat().st_size <= 5_000_000
    s = summarize(path)
    assert s["frames"] > 30 and s["duration_s"] > 2.0
    ents = set(s["entities"])
    for e in ("world/gimbal0", "world/gimbal1", "world/cam0", "world/cam1", "world/tip", "world/markers",
              "world/tip_trail", "timeseries/tip/x", "timeseries/encoder/gimbal0/pan",
              "timeseries/image_error/gimbal1/y", "timeseries/pid/gimbal0/tilt", "timeseries/latency/total",
              "meta/rig"):
        assert e in ents, e
    assert s["images"] and all(n > 0 for n in s["images"].values())
    t_ns, frame, tip = tip_track(path)
    assert len(frame) > 10 and np.all(np.diff(frame) > 0) and np.all(np.diff(t_ns) > 0)
    assert np.all(np.isfinite(tip)) and np.all(np.linalg.norm(tip, axis=1) < 20.0)


@pytest.mark.parametrize("footer", [False, True])
def test_recording_footer_policy(tmp_path, footer):
    """By default the file is written without rerun's footer (the SDK builds it in memory for the
    life of the sink: the recorder's growth in a shift-long soak); with or without it every row
    reads back."""
    path = tmp_path / "f.rrd"
    results = _results(40)
    with RerunPublisher(record_path=path, **({"record_footer": True} if footer else {})) as pub:
        pub.start(None)
        for r in results:
            assert pub.publish(r)
    assert pub.record_footer is footer
    assert (b"FOOT" in path.read_bytes()[-16:]) is footer  # rerun's stream footer: "RRF2FOOT" + version
    t_ns, frame, _ = tip_track(path)
    np.testing.assert_array_equal(frame, [r.frame_index for r in results if r.tip_world_m is not None])
    assert summarize(path)["frames"] == len(results)
