"""The region of interest from the filter's prediction and the gimbal motion commanded since the
last encoder reading (tracker/roi.py), and where the capture side runs the detection."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from tracker.config import DetectionConfig, ServoConfig
from tracker.counters import Faults
from tracker.roi import RoiPredictor, commanded_angles, profile_limits
from tracker.sync import EncoderHistory
from tracker.types import EncoderSample
from vision.transforms import apply_T, invert_T, make_T

sys.path.insert(0, str(Path(__file__).parent))  # loop_fakes, whatever the import mode
from loop_fakes import make_board, make_rig  # noqa: E402

MS = 1_000_000


def test_commanded_angles_follow_the_servo_profile():
    v, a = (2.0, 1.0), (10.0, 10.0)
    # from rest: 1/2 a t^2 while accelerating; then at v_max; never past the goal
    assert commanded_angles((0.0, 0.0), None, (1.0, -1.0), 0.1, v, a) == pytest.approx((0.05, -0.05))
    t_acc = 2.0 / 10.0  # pan reaches 2 rad/s after 0.2 s (0.2 rad), then runs at 2 rad/s
    assert commanded_angles((0.0, 0.0), None, (5.0, 0.0), 0.5, v, a)[0] == pytest.approx(0.2 + 2.0 * (0.5 - t_acc))
    assert commanded_angles((0.0, 0.0), None, (0.3, -0.01), 2.0, v, a) == pytest.approx((0.3, -0.01))
    # already moving towards the goal: starts at that speed; moving away: counted as at rest
    assert commanded_angles((0.0, 0.0), (0.5, -0.5), (1.0, 1.0), 0.1, v, a) == pytest.approx((0.05 + 0.05, 0.05))
    # no motion commanded: where the encoders were
    assert commanded_angles((0.2, 0.1), None, (0.2, 0.1), 0.1, v, a) == (0.2, 0.1)


class _Track:
    """The filter's board reference: a tip standing still (a test double of TipTrack)."""

    def __init__(self, tip, T_world_board):
        self.tip, self.T_wb = np.asarray(tip, float), T_world_board

    def board_reference(self, t_ns):
        return (self.tip, np.zeros(3), np.eye(3) * 1e-6), self.T_wb, self.tip


def _setup(goal):
    rig, board = make_rig(), make_board()
    g = "gimbal0"
    gm = rig.gimbals[g]
    cam = rig.cameras[gm.camera]
    # the board 5 m in front of the camera at home, facing it
    T_wc0 = gm.T_world_cam(0.0, 0.0)
    T_wb = T_wc0 @ make_T(np.eye(3), [-0.2, -0.3, 5.0])
    tip = apply_T(T_wb, board.tip_point_m[None])[0]
    history = {g: EncoderHistory([g])}
    for k in range(5):  # at rest at home until 40 ms; the servo thread then stalls
        history[g].append(EncoderSample(t_ns=k * 10 * MS, angles_rad={g: (0.0, 0.0)}, ticks={}))
    faults = Faults()
    limits = {g: profile_limits(gm, ServoConfig())}
    pred = RoiPredictor(_Track(tip, T_wb), {gm.camera: cam}, {gm.camera: (g, gm)}, history, board, DetectionConfig(),
                        goals=(lambda: {g: (40 * MS, goal)}), limits=limits, faults=faults)
    return pred, gm, cam, board, T_wb, history, limits[g], faults


def _box_centre(roi):
    x, y, w, h = roi
    return np.array([x + w / 2, y + h / 2])


def test_roi_moves_with_the_commanded_pan_when_the_encoders_are_stale():
    goal = (0.3, 0.0)
    pred, gm, cam, board, T_wb, history, (v, a), faults = _setup(goal)
    t = 140 * MS  # 100 ms after the last reading
    roi = pred(gm.camera, t)
    # the servo accelerates from rest at the profile's acceleration: 1/2 a t^2 after 100 ms
    pan = 0.5 * a[0] * 0.1**2
    assert 0.02 < pan < 0.3
    pts = apply_T(T_wb, board.corners_board_m.reshape(-1, 3))
    uv = cam.project_world(invert_T(gm.T_world_cam(pan, 0.0)), pts)
    x, y, w, h = roi
    m = DetectionConfig().roi_margin_px - 2
    assert (uv[:, 0] >= x + m).all() and (uv[:, 0] <= x + w - m).all()
    assert (uv[:, 1] >= y + m).all() and (uv[:, 1] <= y + h - m).all()
    assert faults["roi_from_commanded"] == 1
    # the old ROI, from the stale encoder angles, is off by about f * pan and misses the board
    stale = RoiPredictor(pred.track, pred.cameras, pred.gimbals, history, board, DetectionConfig(), faults=Faults())
    roi0 = stale(gm.camera, t)
    shift = np.abs(_box_centre(roi) - _box_centre(roi0))
    assert shift.max() == pytest.approx(cam.fx * pan, rel=0.15)
    x0, _, w0, _ = roi0
    assert not ((uv[:, 0] >= x0).all() and (uv[:, 0] <= x0 + w0).all())
    # a goal written later than the reading moves the gimbal only from then on
    late = RoiPredictor(pred.track, pred.cameras, pred.gimbals, history, board, DetectionConfig(),
                        goals=(lambda: {pred.gimbals[gm.camera][0]: (90 * MS, goal)}), limits=pred.limits)
    shift_late = np.abs(_box_centre(late(gm.camera, t)) - _box_centre(roi0)).max()
    assert shift_late == pytest.approx(cam.fx * 0.5 * a[0] * 0.05**2, rel=0.15)


def test_roi_uses_measured_angles_when_a_reading_covers_the_exposure():
    pred, gm, cam, board, T_wb, history, _, faults = _setup((0.3, 0.0))
    g = pred.gimbals[gm.camera][0]
    history[g].append(EncoderSample(t_ns=150 * MS, angles_rad={g: (0.0, 0.0)}, ticks={}))  # the gimbal did not move
    stale = RoiPredictor(pred.track, pred.cameras, pred.gimbals, history, board, DetectionConfig())
    assert pred(gm.camera, 140 * MS) == stale(gm.camera, 140 * MS)
    assert faults["roi_from_commanded"] == 0


def test_inline_detection_runs_in_the_capture_thread_without_a_pool():
    """``detection.inline``: the capture thread detects itself; a failure degrades like the pool's."""
    import threading
    import time

    from tracker.detection import Capture

    class _Detection:
        _factory = object()  # a custom detector: never worker processes
        dictionary, board_ids = "DICT_4X4_250", frozenset({0})

        def detect(self, image, roi, window):
            if roi is None:
                raise RuntimeError("no frame")
            return threading.get_ident(), roi, window

    cap = Capture({"cam0": None}, _Detection(), DetectionConfig(inline=True), lambda c, t: None, Faults(),
                  time.monotonic_ns)
    cap.start()
    try:
        assert cap.pool is None and cap.procs is None
        fut = cap._submit("cam0", np.zeros((8, 8), np.uint8), (0, 0, 8, 8))
        assert fut.done() and fut.result() == (threading.get_ident(), (0, 0, 8, 8), 23)
        bad = cap._submit("cam0", np.zeros((8, 8), np.uint8), None)
        assert bad.done() and isinstance(bad.exception(), RuntimeError)
    finally:
        cap.shutdown()
    pooled = Capture({"cam0": None}, _Detection(), DetectionConfig(), lambda c, t: None, Faults(), time.monotonic_ns)
    pooled.start()
    try:
        assert pooled.pool is not None
        assert pooled._submit("cam0", np.zeros((8, 8), np.uint8), (0, 0, 8, 8)).result(5.0)[0] != threading.get_ident()
    finally:
        pooled.shutdown()


def test_a_frame_is_dropped_before_its_detection_while_the_processing_thread_is_behind():
    """``Capture.admit``: with ``capture_queue`` jobs waiting, a new frame costs no ROI and no
    detection; the first camera of a group decides for all its frames (no unpaired partner)."""
    import threading
    import time

    from tracker.detection import Capture

    stop = threading.Event()

    class _Source:
        def __init__(self, frames):
            self.frames, self.stopped = list(frames), False

        def read(self, timeout_s):
            if self.frames:
                return self.frames.pop(0)
            self.stopped = True
            stop.set()  # this camera's frames are all delivered: its capture thread returns
            return None

    class _Frame:
        def __init__(self, t):
            self.t_exposure_ns, self.seq, self.image = t, t, np.zeros((4, 4), np.uint8)

    class _Detection:
        _factory = object()
        calls: list = []

        def detect(self, image, roi, window):
            self.calls.append(roi)
            return roi

    periods = [k * 10 * MS for k in range(6)]
    srcs = {"cam0": _Source(_Frame(t) for t in periods), "cam1": _Source(_Frame(t + MS) for t in periods)}
    det = _Detection()
    rois: list = []
    cap = Capture(srcs, det, DetectionConfig(inline=True, capture_queue=2), lambda c, t: rois.append((c, t)), Faults(),
                  time.monotonic_ns)
    cap.group_tolerance_ns = 5 * MS
    cap.start()
    cap.run("cam0", stop)  # nobody takes the jobs: the processing thread is behind
    stop.clear()
    with cap._cv:  # meanwhile the processing thread takes cam0's first job
        cap._jobs["cam0"].popleft()
        cap._arrivals.remove("cam0")
    cap.run("cam1", stop)
    # two frames of each camera detected, the other four dropped unseen; cam1 followed cam0's
    # decisions although its own queue had room for its third frame
    assert len(det.calls) == 4 and len(rois) == 4
    assert cap.dropped() == {"cam0": 4, "cam1": 4}
    assert [j.t_exposure_ns for j in cap._jobs["cam1"]] == [MS, 11 * MS]
    with cap._cv:
        cap._jobs["cam0"].clear()
        cap._jobs["cam1"].clear()
    assert cap.admit("cam0", 100 * MS) and cap.admit("cam1", 101 * MS)  # caught up: kept again
    cap.shutdown()
