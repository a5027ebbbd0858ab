"""The hot path of issue 15: shared-memory frame rings, detection in worker processes (the same
corners as in-process), the coarse-to-fine full-frame search, N-camera grouping and N-view
triangulation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tracker.detection import MarkerDetection
from tracker.estimation import triangulate_markers
from tracker.measure import triangulate_markers_n
from tracker.sync import FramePairer
from tracker.workers import DetectionProcesses, FrameRing, RingFull
from vision.camera import CameraModel
from vision.transforms import invert_T, look_at

DICT = "DICT_4X4_250"
BOARD_IDS = (0, 1, 2, 3, 4)


def _board_image(side_px: int = 110, origin=(700, 420), shape=(1236, 1626), ids=BOARD_IDS, seed=0) -> np.ndarray:
    """A mono frame with the board's markers in a row (white quiet zones), blurred and noisy."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_250)
    img = np.full(shape, 200, np.uint8)
    x, y = origin
    for k, i in enumerate(ids):
        m = d.generateImageMarker(int(i), side_px, borderBits=1)
        img[y:y + side_px, x + k * (side_px + side_px // 2):x + k * (side_px + side_px // 2) + side_px] = np.where(m > 0, 200, 30)
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    rng = np.random.default_rng(seed)
    return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------- frame ring
def test_frame_ring_round_trip_full_and_release():
    ring = FrameRing((4, 6), 2)
    try:
        other = FrameRing.attach(ring.spec())  # as a worker attaches
        a = np.arange(24, dtype=np.uint8).reshape(4, 6)
        s0 = ring.write(a)
        s1 = ring.write(a[::-1].copy())
        assert {s0, s1} == {0, 1} and ring.free == 0
        np.testing.assert_array_equal(other.view(s0), a)  # the other mapping sees the same bytes
        np.testing.assert_array_equal(other.view(s1), a[::-1])
        with pytest.raises(RingFull):
            ring.write(a)
        ring.release(s0)
        ring.release(s0)  # twice is harmless
        assert ring.free == 1
        assert ring.write(a + 1) == s0
        np.testing.assert_array_equal(other.view(s0), a + 1)
        ring.tag[s1] = 7
        assert other.tag[s1] == 7
        with pytest.raises(ValueError, match="does not fit"):
            ring.write(np.zeros((4, 7), np.uint8))
        other.close()
    finally:
        ring.close()


# ---------------------------------------------------------------------------- worker processes
@pytest.fixture(scope="module")
def procs():
    p = DetectionProcesses(["cam0", "cam1"], DICT, BOARD_IDS, slots=3, pyramid_levels=1).start()
    yield p
    p.close()


def test_worker_detection_gives_the_in_process_corners(procs):
    local = MarkerDetection(DICT, BOARD_IDS, pyramid_levels=1)
    frames = {"cam0": _board_image(seed=1), "cam1": _board_image(96, (300, 700), seed=2)}
    for roi in (None, (650, 380, 900, 220)):
        futs = {c: procs.submit(c, img, roi if c == "cam0" else None, 23) for c, img in frames.items()}
        for c, f in futs.items():
            got = f.result(timeout=60)
            want = local.detect(frames[c], roi if c == "cam0" else None, 23)
            assert got.ids.tolist() == list(BOARD_IDS)
            np.testing.assert_array_equal(got.ids, want.ids)
            np.testing.assert_array_equal(got.corners_px, want.corners_px)  # same code, same pixels: same bits
            assert got.roi == want.roi and got.reacquired == want.reacquired
    assert all(r.free == r.slots for r in procs.rings.values())  # every slot came back


def test_a_cancelled_job_is_skipped_and_its_slot_freed(procs):
    img = _board_image(seed=3)
    futs = [procs.submit("cam1", img, None, 23) for _ in range(3)]
    cancelled = futs[1].cancel()
    done = [f for f in futs if not f.cancelled()]
    for f in done:
        assert f.result(timeout=60).ids.tolist() == list(BOARD_IDS)
    if cancelled:
        assert futs[1].cancelled()
    for _ in range(200):
        if procs.rings["cam1"].free == procs.rings["cam1"].slots:
            break
        import time

        time.sleep(0.05)
    assert procs.rings["cam1"].free == procs.rings["cam1"].slots


# ---------------------------------------------------------------------------- pyramid search
def test_pyramid_search_finds_the_board_with_the_full_resolution_corners():
    img = _board_image(seed=4)
    coarse = MarkerDetection(DICT, BOARD_IDS, pyramid_levels=1)
    box = coarse.candidate_roi(img)
    assert box is not None
    full = MarkerDetection(DICT, BOARD_IDS, pyramid_levels=0).detect(img, None, 23)
    x, y, w, h = box
    pts = full.corners_px.reshape(-1, 2)
    assert (pts[:, 0] > x).all() and (pts[:, 0] < x + w).all() and (pts[:, 1] > y).all() and (pts[:, 1] < y + h).all()
    assert w * h < 0.1 * img.size  # full resolution only around the board
    got = coarse.detect(img, None, 23)
    np.testing.assert_array_equal(got.ids, full.ids)
    np.testing.assert_allclose(got.corners_px, full.corners_px, atol=1e-9)


def test_pyramid_search_falls_back_when_the_reduced_frame_shows_no_board():
    img = _board_image(side_px=22, seed=5)  # 3.7 px modules: too small once halved twice
    det = MarkerDetection(DICT, BOARD_IDS, pyramid_levels=2)
    assert det.candidate_roi(img) is None
    found = det.detect(img, None, 23)
    assert found.ids.tolist() == MarkerDetection(DICT, BOARD_IDS).detect(img, None, 23).ids.tolist()
    assert len(found.ids) >= 3


# ---------------------------------------------------------------------------- N cameras
def _views(n_cams: int):
    cam = CameraModel.from_fov(1626, 1236, 2727.0)
    target = np.array([0.0, 5.0, 1.5])
    eyes = [np.array([x, 0.0, 1.0]) for x in np.linspace(-3.0, 3.0, n_cams)]
    Ts = [look_at(e, target) for e in eyes]
    ids = np.array([3, 7, 9])
    corners = target + np.array([[[-0.05, 0, 0.05], [0.05, 0, 0.05], [0.05, 0, -0.05], [-0.05, 0, -0.05]]]) \
        + np.array([[[-0.3, 0, 0]], [[0.0, 0, 0]], [[0.3, 0, 0]]])
    uv = [cam.project_world(invert_T(T), corners.reshape(-1, 3)).reshape(3, 4, 2) for T in Ts]
    return cam, Ts, ids, corners, uv


def test_n_view_triangulation_uses_every_camera_that_sees_a_marker():
    cam, Ts, ids, corners, uv = _views(4)
    rng = np.random.default_rng(0)
    noisy = [u + rng.normal(0, 0.3, u.shape) for u in uv]
    # marker 9 is seen by one camera only: left out; markers 3 and 7 by three of the four
    dets = [(ids[:2], noisy[0][:2]), (ids[:2], noisy[1][:2]), (ids[:1], noisy[2][:1]), (np.array([9, 7]), noisy[3][[2, 1]])]
    tri = triangulate_markers_n([cam] * 4, Ts, dets)
    assert tri.ids.tolist() == [3, 7]
    err = np.linalg.norm(tri.corners_world_m - corners[:2], axis=-1)
    assert err.max() < 4e-3  # 0.3 px at ~5.5 m: ~0.6 mm across the rays, a few times that along them
    assert np.isfinite(tri.ray_gap_m).all() and (tri.reproj_err_px < 2.0).all()
    # noise-free pixels: every marker seen by all four views comes back exactly
    exact = triangulate_markers_n([cam] * 4, Ts, [(ids, u) for u in uv])
    np.testing.assert_allclose(exact.corners_world_m, corners, atol=1e-7)


def test_n_view_with_two_views_matches_the_two_view_path():
    cam, Ts, ids, corners, uv = _views(2)
    rng = np.random.default_rng(1)
    dets = [(ids, u + rng.normal(0, 0.5, u.shape)) for u in uv]
    a = triangulate_markers([cam, cam], Ts, dets)
    b = triangulate_markers_n([cam, cam], Ts, dets)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_allclose(a.corners_world_m, b.corners_world_m, atol=1e-9)
    np.testing.assert_allclose(a.ray_gap_m, b.ray_gap_m, rtol=1e-6, atol=1e-12)


class _F:
    def __init__(self, camera, t):
        self.camera, self.t_exposure_ns = camera, t


def test_frame_pairer_groups_three_cameras_and_drops_the_stale():
    p = FramePairer(["a", "b", "c"], tolerance_ns=5)
    assert p.push(_F("a", 100)) == [] and p.push(_F("b", 102)) == []
    (group,) = p.push(_F("c", 99))
    assert [f.camera for f in group] == ["a", "b", "c"]
    p.push(_F("a", 200))
    p.push(_F("b", 300))
    assert p.push(_F("c", 301)) == []  # a@200 can never be matched now: dropped
    assert p.unpaired == 1
    (group,) = p.push(_F("a", 302))
    assert [f.t_exposure_ns for f in group] == [302, 300, 301]


def test_n_view_midpoint_matches_the_general_triangulation_with_distortion():
    """The hot path's N-view midpoint (one fast undistortion per view, its rays reused for the
    ray gaps) gives the general path's points, gaps and reprojection errors
    (:func:`vision.triangulation.triangulate_pixels`, :func:`tracker.estimation._ray_distance_m`)."""
    from tracker.estimation import _ray_distance_m
    from vision.triangulation import triangulate_pixels

    _, Ts, ids, corners, _ = _views(4)
    cam = CameraModel(np.array([[2727.0, 0, 812.5], [0, 2727.0, 617.5], [0, 0, 1]]),
                      np.array([-0.1, 0.05, 0.0005, -0.0003, 0.0]), (1626, 1236))
    rng = np.random.default_rng(3)
    uv = [cam.project_world(invert_T(T), corners.reshape(-1, 3)).reshape(3, 4, 2) + rng.normal(0, 0.4, (3, 4, 2))
          for T in Ts]
    # marker 9 unseen by view 1, marker 3 only by views 0 and 3
    dets = [(ids, uv[0]), (ids[:2], uv[1][:2]), (ids[1:], uv[2][1:]), (ids, uv[3])]
    tri = triangulate_markers_n([cam] * 4, Ts, dets)
    assert tri.ids.tolist() == [3, 7, 9]
    full = [np.full((3, 4, 2), np.nan) for _ in range(4)]
    for v, (i, u) in enumerate(dets):
        full[v][[ids.tolist().index(k) for k in i.tolist()]] = u
    full = [f.reshape(-1, 2) for f in full]
    ref = triangulate_pixels([cam] * 4, Ts, full, method="midpoint")
    gap = np.zeros(12)
    for T, u in zip(Ts, full, strict=True):
        s = np.isfinite(u).all(1)
        gap[s] += _ray_distance_m(cam, T, u[s], ref.p_world_m[s])
    np.testing.assert_allclose(tri.corners_world_m.reshape(-1, 3), ref.p_world_m, atol=1e-9)
    np.testing.assert_allclose(tri.ray_gap_m.ravel(), gap, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(tri.reproj_err_px.ravel(), ref.reproj_err_px, rtol=1e-6, atol=1e-9)
    assert (tri.ray_gap_m > 0).all()  # noisy pixels: the rays do not meet
