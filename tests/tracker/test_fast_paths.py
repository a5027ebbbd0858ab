"""The loop's hot-path shortcuts agree with the general implementations, and the latencies a
sink receives are final."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))  # loop_fakes, whatever the import mode

from loop_fakes import FakeDetector, build, fake_config  # noqa: E402

from tracker.board import _rigid_fit  # noqa: E402
from tracker.estimation import fast_undistort_normalized, stereo_corners, triangulate_markers  # noqa: E402
from tracker.loop import Tracker  # noqa: E402
from vision.camera import CameraModel  # noqa: E402
from vision.fit import rigid_transform  # noqa: E402
from vision.transforms import exp_so3, invert_T, look_at  # noqa: E402
from vision.triangulation import triangulate_pixels  # noqa: E402


def _camera(dist):
    return CameraModel.from_fov(1626, 1236, 2727.0, dist=np.asarray(dist, float))


@pytest.mark.parametrize("dist", [[-0.1, 0.12, 4e-4, -3e-4, 0.0], [-0.45, 0.9, 0.0, 0.0, -1.5]])
def test_fast_undistort_matches_the_exact_method(dist):
    cam = _camera(dist)
    w, h = cam.image_size
    uv = np.stack(np.meshgrid(np.linspace(0, w - 1, 33), np.linspace(0, h - 1, 25)), -1).reshape(-1, 2)
    np.testing.assert_allclose(fast_undistort_normalized(cam, uv), cam.undistort_normalized(uv), atol=1e-10, rtol=0)


def test_midpoint_fast_path_matches_triangulate_pixels():
    rng = np.random.default_rng(3)
    cams = [_camera([-0.1, 0.12, 4e-4, -3e-4, 0.0]), _camera([-0.09, 0.1, -3e-4, 5e-4, 0.0])]
    target = np.array([2.0, 5.0, 1.0])
    Ts = [look_at([0.0, 0.0, 1.0], target), look_at([4.0, 0.3, 1.2], target)]
    p = target + rng.normal(scale=0.2, size=(3 * 4, 3))
    uv = [cam.project_world(invert_T(T), p) + rng.normal(scale=0.3, size=(len(p), 2)) for cam, T in zip(cams, Ts, strict=True)]
    ids = np.array([4, 1, 7])
    dets = [(ids, u.reshape(3, 4, 2)) for u in uv]
    fast = triangulate_markers(cams, Ts, dets, method="midpoint")
    order = np.argsort(ids)
    ref = triangulate_pixels(cams, Ts, [u.reshape(3, 4, 2)[order].reshape(-1, 2) for u in uv], method="midpoint")
    np.testing.assert_array_equal(fast.ids, np.sort(ids))
    np.testing.assert_allclose(fast.corners_world_m.reshape(-1, 3), ref.p_world_m, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fast.ray_gap_m.ravel(), ref.residual, atol=1e-12, rtol=0)
    np.testing.assert_allclose(fast.reproj_err_px.ravel(), ref.reproj_err_px, atol=1e-9, rtol=0)
    # the refinement's re-triangulation at other poses from the pair's undistorted corners
    corners = stereo_corners(cams, dets)
    Ts2 = [look_at([0.01, 0.0, 1.0], target), look_at([4.0, 0.32, 1.2], target)]
    again = triangulate_markers(cams, Ts2, dets, method="midpoint", corners=corners)
    ref2 = triangulate_pixels(cams, Ts2, [u.reshape(3, 4, 2)[order].reshape(-1, 2) for u in uv], method="midpoint")
    np.testing.assert_allclose(again.corners_world_m.reshape(-1, 3), ref2.p_world_m, atol=1e-12, rtol=0)
    np.testing.assert_allclose(again.reproj_err_px.ravel(), ref2.reproj_err_px, atol=1e-9, rtol=0)
    # the second camera turned round: the points lie behind it, reprojection error inf (as
    # CameraModel.project's NaN gave), not OpenCV's mirrored projection
    behind = [Ts[0], look_at([4.0, 0.3, 1.2], 2 * np.array([4.0, 0.3, 1.2]) - target)]
    far = triangulate_markers(cams, behind, dets, method="midpoint", corners=corners)
    assert len(far) == 3 and np.isinf(far.reproj_err_px).all()


def test_lean_board_fit_matches_rigid_transform():
    rng = np.random.default_rng(5)
    for k in range(20):
        A = rng.normal(size=(20, 3)) * [0.2, 0.3, 0.0 if k % 2 else 0.05]  # coplanar boards too
        R = exp_so3(rng.normal(size=3))
        B = A @ R.T + rng.normal(size=3) * 5 + rng.normal(size=A.shape) * 1e-3
        np.testing.assert_allclose(_rigid_fit(A, B), rigid_transform(A, B).T, atol=1e-12, rtol=0)
    with pytest.raises(ValueError):
        _rigid_fit(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.outer(np.arange(5.0), [1.0, 0.0, 0.0]))


class _RecordingSink:
    def __init__(self):
        self.seen = []

    def publish(self, result):
        self.seen.append((result.latency_ms, dict(result.latency_ms)))


def test_sinks_get_final_latencies():
    rig, board, scene, servos, bus, cams = build(seed=1)
    sink = _RecordingSink()
    tr = Tracker(rig, cams, bus, board=board, detector_factory=FakeDetector, config=fake_config(), sinks=[sink])
    scene.t0_ns = time.monotonic_ns()
    st = tr.run(1.5)
    assert len(sink.seen) >= 10
    for d, at_publish in sink.seen:
        assert d == at_publish  # nothing added or changed after the hand-over
        assert {"total", "since_available", "processing", "triangulate"} <= set(d)
        assert d["total"] >= d["since_available"] >= 0.0
    assert "publish" in st.latency_ms  # the publish itself is in the tracker's statistics
    assert [r.latency_ms for r in tr.results][-1] is sink.seen[-1][0]
