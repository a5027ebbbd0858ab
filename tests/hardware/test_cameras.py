"""Camera sources: frames with increasing seq and sane mid-exposure timestamps, bounded queues that
drop the oldest frame and count it, bad images reported and skipped, sources that stop reported."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from hardware.cameras import FolderSource, Frame, FrameSource, VideoCaptureSource, open_source
from hardware.sim.sim_camera import SimCameraSettings, SimCameraSource
from vision.camera import CameraModel
from vision.errors import InputError


def _drain(src: FrameSource, timeout_s: float = 10.0) -> list[Frame]:
    frames = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = src.read(timeout_s=0.5)
        if f is None:
            if src.stopped:
                break
            continue
        frames.append(f)
    return frames


def _pictures(n: int, size=(64, 48)) -> list[np.ndarray]:
    return [np.full((size[1], size[0]), 10 * i, np.uint8) for i in range(n)]


def test_folder_source_delivers_in_order_and_skips_corrupt(tmp_path):
    for i, img in enumerate(_pictures(5)):
        cv2.imwrite(str(tmp_path / f"img{i:02d}.png"), img)
    (tmp_path / "img02b.png").write_bytes(b"not a png at all")  # corrupt, sorted between 02 and 03
    src = FolderSource(str(tmp_path / "*.png"), "cam0", rate_hz=100.0, queue_size=10)
    t0 = time.monotonic_ns()
    with src:
        frames = _drain(src)
    assert [int(f.image[0, 0]) for f in frames] == [0, 10, 20, 30, 40]
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    ts = np.array([f.t_exposure_ns for f in frames])
    assert np.all(np.diff(ts) > 0) and ts[0] >= t0 and ts[-1] <= time.monotonic_ns()
    # paced at the rate: 5 frames at 100 Hz take >= 40 ms
    assert (ts[-1] - ts[0]) >= 0.9 * 4 * 1e7
    st = src.stats
    assert st.stopped and st.errors == 1 and "img02b.png" in st.last_error and st.delivered == 5
    assert src.read(timeout_s=0.01) is None  # stopped and empty: no wait, no exception


def test_folder_source_bad_glob_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="no images match"):
        FolderSource(str(tmp_path / "*.png")).start()


def test_queue_drops_oldest_and_counts(tmp_path):
    for i, img in enumerate(_pictures(8)):
        cv2.imwrite(str(tmp_path / f"img{i:02d}.png"), img)
    src = FolderSource(str(tmp_path / "*.png"), rate_hz=1000.0, queue_size=2)
    src.start()
    deadline = time.monotonic() + 5
    while not src.stopped and time.monotonic() < deadline:
        time.sleep(0.01)
    frames = _drain(src, 1.0)
    st = src.stats
    assert st.dropped == 6 and st.delivered == 2 and st.produced == 8
    assert [int(f.image[0, 0]) for f in frames] == [60, 70]  # the newest two survive


def test_video_capture_source_reads_a_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (64, 48))
    if not w.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for img in _pictures(6):
        w.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    w.release()
    src = VideoCaptureSource(str(path), "cam1", exposure_s=0.01, realtime=True, queue_size=10)
    t0 = time.monotonic_ns()
    with src:
        frames = _drain(src)
    assert len(frames) == 6
    assert [f.seq for f in frames] == list(range(6))
    assert all(f.image.ndim == 2 and f.image.dtype == np.uint8 and f.camera == "cam1" for f in frames)
    assert np.allclose([f.image.mean() for f in frames], [10 * i for i in range(6)], atol=3)
    ts = np.array([f.t_exposure_ns for f in frames])
    # mid-exposure = grab time - exposure/2: before now, after start - exposure/2; paced at 50 Hz
    assert np.all(np.diff(ts) > 0) and ts[0] >= t0 - 5e6 and ts[-1] < time.monotonic_ns()
    assert np.median(np.diff(ts)) == pytest.approx(2e7, rel=0.3)
    assert src.stats.stopped and src.stats.reason == "end of file"


def test_video_capture_missing_file_and_open_source(tmp_path):
    with pytest.raises(InputError, match="not found"):
        VideoCaptureSource(str(tmp_path / "nope.avi")).start()
    assert isinstance(open_source(str(tmp_path)), FolderSource)
    assert isinstance(open_source("0"), VideoCaptureSource)


# ----------------------------------------------------------------------------- simulated camera
class _Checker:
    """A scene double: one textured square 2 m in front of the camera."""

    def __init__(self):
        from vision.render import PlanarTarget

        tex = np.kron((np.indices((8, 8)).sum(0) % 2 * 255).astype(np.uint8), np.ones((16, 16), np.uint8))
        self.target = PlanarTarget(tex, (0.5, 0.5))
        self.T = np.eye(4)
        self.T[:3, 3] = [-0.25, -0.25, 2.0]

    def __call__(self, t_ns, times):
        return [(self.target, [self.T for _ in times])]


def _sim_camera(**kw):
    cam = CameraModel.from_fov(320, 240, 300.0)
    settings = SimCameraSettings(frame_rate_hz=kw.pop("rate", 40.0), exposure_s=0.004, timestamp_jitter_s=0.0006,
                                 motion_blur_samples=kw.pop("samples", 1))
    return SimCameraSource("cam0", cam, lambda t: np.eye(4), _Checker(), settings, **kw)


def test_sim_camera_frames_seq_timestamps_and_truth():
    seen = []
    src = _sim_camera(on_frame=lambda f, t_true, delivered: seen.append((f.seq, f.t_exposure_ns, t_true, delivered)))
    t0 = time.monotonic_ns()
    src.start()
    frames = []
    while len(frames) < 12:
        f = src.read(timeout_s=2.0)
        assert f is not None, src.stats
        frames.append(f)
    src.stop()
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    ts = np.array([f.t_exposure_ns for f in frames])
    assert ts[0] > t0 and ts[-1] < time.monotonic_ns()
    d = np.diff(ts) / np.diff(seqs) / 1e6  # per frame period, robust to a frame dropped under load
    assert np.median(d) == pytest.approx(25.0, abs=1.0)  # 40 Hz
    # the stamps carry jitter around the true mid-exposure, sigma 0.6 ms
    err = np.array([s[1] - s[2] for s in seen]) / 1e6
    assert 0 < np.std(err) < 2.0 and np.abs(err).max() < 5 * 0.6
    assert frames[0].image.shape == (240, 320) and frames[0].image[100:140, 140:180].std() > 50  # the checker


def test_sim_camera_drops_are_counted_and_kill_stops():
    src = _sim_camera(seed=3)
    src.drop_probability = 0.5
    src.start()
    frames = [f for f in (src.read(timeout_s=2.0) for _ in range(10)) if f is not None]
    st = src.stats
    assert st.dropped > 0
    seqs = [f.seq for f in frames]
    assert seqs == sorted(seqs) and seqs[-1] - seqs[0] + 1 > len(seqs)  # gaps where frames were lost
    src.kill()
    deadline = time.monotonic() + 2
    while not src.stopped and time.monotonic() < deadline:
        time.sleep(0.01)
    assert src.stopped and "killed" in src.stats.reason
    _drain(src, 1.0)
    assert src.read(timeout_s=0.05) is None
    src.stop()


def test_sim_camera_prerendered_replay():
    src = _sim_camera()
    src.prerender(3, replay_rate_hz=200.0)
    src.start()
    frames = [src.read(timeout_s=1.0) for _ in range(9)]
    src.stop()
    assert all(f is not None for f in frames)
    assert [f.seq for f in frames] == sorted(f.seq for f in frames)
    ts, seqs = np.array([f.t_exposure_ns for f in frames]), np.array([f.seq for f in frames])
    assert (ts[-1] - ts[0]) / (seqs[-1] - seqs[0]) == pytest.approx(5e6, rel=0.4)  # 200 Hz


def test_sim_camera_motion_blur_only_for_moving_patches():
    checker = _Checker()

    def moving(t_ns, times):  # sideways at 2 m, f = 300 px
        out = []
        for t in times:
            T = checker.T.copy()
            T[0, 3] += (t - times[-1]) * 1e-9 * speed_m_s
            out.append(T)
        return [(checker.target, out)]

    cam = CameraModel.from_fov(320, 240, 300.0)
    settings = SimCameraSettings(frame_rate_hz=30.0, exposure_s=0.008, motion_blur_samples=4, noise_sigma_dn=0.0)
    speed_m_s = 0.5 * 8  # 4 m/s: 4.8 px of smear
    static_src = SimCameraSource("cam0", cam, lambda t: np.eye(4), checker, settings)
    img_static, _ = static_src.render_at(0)
    assert static_src.renderer.last_info["samples"] == 1  # not moving: drawn once
    moving_src = SimCameraSource("cam0", cam, lambda t: np.eye(4), moving, settings)
    img_moving, _ = moving_src.render_at(0)
    assert moving_src.renderer.last_info["samples"] == 4
    # the frame is the average of the renders at the exposure's sample poses (t_start + (k + 1/2) exp / 4)
    renders = []
    for k in range(4):
        t_k = int((k + 0.5) * 0.008e9 / 4)
        T_k = moving(0, [t_k, int(0.004e9)])[0][1][0]
        one = SimCameraSource("cam0", cam, lambda t: np.eye(4), lambda t, ts, T_k=T_k: [(checker.target, [T_k] * len(ts))],
                              settings)
        renders.append(one.render_at(0)[0].astype(float))
    assert np.abs(img_moving.astype(float) - np.mean(renders, axis=0)).max() <= 1.0
    # and it is visibly smeared: vertical edges lose horizontal gradient energy
    gx = lambda im: (np.diff(im[100:140, 110:210].astype(float), axis=1) ** 2).sum()  # noqa: E731
    assert gx(img_moving) < 0.75 * gx(img_static)
