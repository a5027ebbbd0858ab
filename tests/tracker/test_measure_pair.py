"""The pure pair -> measurements step of the loop (tracker.measure.measure_pair), without threads:
exact detections from known gimbal angles give the true tip; each degraded case (no encoder
reading, a fast axis, one camera blind, a bad fit, unsynchronised exposures) gives what the loop
counts for it."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))  # loop_fakes, whatever the import mode

from loop_fakes import Scene, make_board, make_rig  # noqa: E402

from hardware.gimbal import aim_angles  # noqa: E402
from tracker.config import MeasureConfig  # noqa: E402
from tracker.measure import PairInput, measure_pair  # noqa: E402
from vision.transforms import apply_T, invert_T  # noqa: E402

T0 = 10**9


def _setup(noise_px: float = 0.0, seed: int = 0):
    rig, board = make_rig(), make_board()
    scene = Scene(board, t0_ns=0)
    T_wb = scene.T_world_board(T0)
    cams = {g.camera: rig.cameras[g.camera] for g in rig.gimbals.values()}
    gimbals = {g.camera: g for g in rig.gimbals.values()}
    angles, markers = {}, {}
    rng = np.random.default_rng(seed)
    for c, g in gimbals.items():
        a = aim_angles(g, scene.tip_world_m(T0))
        angles[c] = a
        pts = apply_T(T_wb, board.corners_board_m.reshape(-1, 3))
        uv = cams[c].project_world(invert_T(g.T_world_cam(*a)), pts).reshape(-1, 4, 2)
        markers[c] = (board.ids.copy(), uv + rng.normal(0, noise_px, uv.shape))
    pair = PairInput(markers, {c: T0 for c in cams}, angles, {c: (0.0, 0.0) for c in cams})
    return pair, cams, gimbals, board, scene.tip_world_m(T0)


def _measure(pair, cams, gimbals, board, **cfg):
    cfg.setdefault("refine_angles", False)  # the encoder angles as they are, unless a test asks
    return measure_pair(pair, cameras=cams, gimbals=gimbals, board=board, config=MeasureConfig(**cfg))


def test_exact_detections_give_the_true_tip():
    pair, cams, gimbals, board, tip = _setup()
    m = _measure(pair, cams, gimbals, board)
    assert m.events == [] and not m.fast and m.mono is None
    assert sorted(m.T_world_cam) == sorted(cams) and len(m.markers) == len(board.ids)
    assert np.linalg.norm(m.tip_world_m - tip) < 1e-6
    assert set(m.latency_ms) == {"pose", "triangulate", "fit"}
    # with 0.2 px of corner noise the tip stays within a few mm at ~5 m
    pair, *_ = _setup(noise_px=0.2, seed=3)
    m = _measure(pair, cams, gimbals, board)
    assert 0 < np.linalg.norm(m.tip_world_m - tip) < 5e-3


def test_missing_encoder_reading_gives_no_triangulation():
    pair, cams, gimbals, board, _ = _setup()
    c = next(iter(cams))
    m = _measure(replace(pair, angles_rad={**pair.angles_rad, c: None}), cams, gimbals, board)
    assert m.events[0] == "stale_encoder" and len(m.markers) == 0 and m.tip_world_m is None
    assert list(m.T_world_cam) != [c]
    # the other camera still sees the board: its PnP tip keeps the track (coarse in depth)
    assert m.mono is not None


def test_fast_axis_keeps_the_markers_but_not_the_tip():
    pair, cams, gimbals, board, _ = _setup()
    c = next(iter(cams))
    fast = replace(pair, rates_rad_s={**pair.rates_rad_s, c: (0.0, 0.5)})
    m = _measure(fast, cams, gimbals, board)
    assert m.fast and m.events == ["fast_gimbal_frames"] and m.tip_world_m is None and m.mono is None
    assert len(m.markers) == len(board.ids)
    assert _measure(fast, cams, gimbals, board, max_measure_rate_rad_s=None).tip_world_m is not None


def test_one_blind_camera_gives_the_single_camera_tip():
    pair, cams, gimbals, board, tip = _setup()
    c = next(iter(cams))
    blind = replace(pair, markers={**pair.markers, c: (np.zeros(0, np.int64), np.zeros((0, 4, 2)))})
    m = _measure(blind, cams, gimbals, board)
    assert m.tip_world_m is None and m.mono is not None
    assert np.linalg.norm(m.mono[0] - tip) < 1e-4  # exact corners: PnP is exact too
    assert _measure(blind, cams, gimbals, board, mono_sigma_m=None).mono is None


def test_a_fit_worse_than_the_limit_is_rejected():
    pair, cams, gimbals, board, _ = _setup(noise_px=0.2, seed=1)
    m = _measure(pair, cams, gimbals, board)
    assert m.pose is not None and m.pose.rms_m > 0
    strict = _measure(pair, cams, gimbals, board, max_fit_rms_m=0.5 * m.pose.rms_m)
    assert strict.events == ["fit_rejected"] and strict.pose is None and strict.tip_world_m is None
    assert strict.mono is not None  # no stereo tip: the single-camera one keeps the track


def test_motion_compensation_makes_unsynchronised_exposures_simultaneous():
    """The board moves at v; camera A exposes dt/2 before the pair time, camera B dt/2 after.
    With the filter's velocity the triangulation recovers the tip at the pair time; without it,
    the rays of two different board positions do not."""
    pair, cams, gimbals, board, tip = _setup()
    v = np.array([1.0, -0.5, 0.2])  # m/s, about the crane tip's speed
    dt_s = 3e-3
    T_wb0 = Scene(board, t0_ns=0).T_world_board(T0)
    markers, t_exp = {}, {}
    for c, offset_s in zip(cams, (-dt_s / 2, dt_s / 2), strict=True):
        pts = apply_T(T_wb0, board.corners_board_m.reshape(-1, 3)) + v * offset_s
        uv = cams[c].project_world(invert_T(gimbals[c].T_world_cam(*pair.angles_rad[c])), pts).reshape(-1, 4, 2)
        markers[c] = (board.ids, uv)
        t_exp[c] = T0 + int(round(offset_s * 1e9))
    moved = replace(pair, markers=markers, t_exposure_ns=t_exp, velocity_m_s=v)
    assert moved.t_pair_ns == T0
    comp = _measure(moved, cams, gimbals, board)
    plain = _measure(moved, cams, gimbals, board, motion_compensation=False)
    assert np.linalg.norm(comp.tip_world_m - tip) < 1e-5
    assert np.linalg.norm(plain.tip_world_m - tip) > 1e-4


def test_angle_refinement_hook_corrects_a_differential_angle_error():
    """With MeasureConfig.refine_angles (tracker.angle_refine; the default) opposite angle errors
    of the two cameras, which the encoders do not see, are taken out by the board in both views (a
    common tilt of both is a rigid motion of the scene: no image shows it, the prior keeps it)."""
    assert MeasureConfig().refine_angles

    pair, cams, gimbals, board, tip = _setup(noise_px=0.2, seed=5)
    c0, c1 = list(cams)
    wrong = dict(pair.angles_rad)
    wrong[c0] = (wrong[c0][0] + np.radians(0.05), wrong[c0][1] + np.radians(0.04))
    wrong[c1] = (wrong[c1][0] - np.radians(0.05), wrong[c1][1] - np.radians(0.04))
    e_noise = np.linalg.norm(_measure(pair, cams, gimbals, board).tip_world_m - tip)  # true angles
    pair = replace(pair, angles_rad=wrong)
    plain = _measure(pair, cams, gimbals, board)
    ref = measure_pair(pair, cameras=cams, gimbals=gimbals, board=board, config=MeasureConfig())
    e_plain, e_ref = np.linalg.norm(plain.tip_world_m - tip), np.linalg.norm(ref.tip_world_m - tip)
    # the relative rotation comes from the board's orientation in each view, which a 0.3 m board
    # at 5 m gives to ~0.05 deg: the prior keeps part of the error (measured: 15 -> 5.8 mm, noise alone 0.7)
    assert e_ref < 0.5 * e_plain and e_noise < e_ref, (e_ref, e_plain, e_noise)
