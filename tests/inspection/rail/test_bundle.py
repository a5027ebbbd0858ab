"""The station/mounting bundle adjustment: a known pose perturbation (an imprecise CNC and the
arch's mounting errors, drawn as the simulator draws them) is recovered from synthetic feature
tracks; the priors hold the gauge; feature tracks come out of rendered views."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hardware.rail_arch import nominal_poses, parse_label
from hardware.sim.rail_bench import true_poses
from inspection.rail.bundle import PosePriors, adjust_poses
from inspection.rail.tracks import _triangulated, feature_tracks
from tests.inspection.rail.conftest import small_rig

CFG = parse_label("30-3-(0-30-60)-1")


def _synthetic_tracks(rig, T_true, T_nominal, noise_px, rng, n_points=400):
    """Points on a wavy half-cylinder around the arch axis, seen by every view that faces them."""
    x = rng.uniform(-0.01, rig.travel_m + 0.01, n_points)
    th = rng.uniform(0.0, np.pi / 2, n_points)
    r = 0.04 + 0.004 * np.sin(5 * th)
    X = np.c_[x, -r * np.cos(th), rig.centre_height_m + r * np.sin(th)]
    N = np.c_[np.zeros(n_points), -np.cos(th), np.sin(th)]
    cam = rig.camera
    view, point, xy = [], [], []
    for s in range(T_true.shape[0]):
        for j in range(T_true.shape[1]):
            T = T_true[s, j]
            pc = (X - T[:3, 3]) @ T[:3, :3]
            uv = cam.project(pc)
            i = np.flatnonzero((pc[:, 2] > 0) & (np.einsum("ij,ij->i", N, T[:3, 3] - X) > 0) & cam.in_image(uv, 5))
            view.append(np.tile([s, j], (len(i), 1)))
            point.append(i)
            xy.append(cam.undistort_normalized(uv[i] + rng.normal(0, noise_px, (len(i), 2))))
    view, point, xy = np.concatenate(view), np.concatenate(point), np.concatenate(xy)
    keep = np.isin(point, np.flatnonzero(np.bincount(point, minlength=n_points) >= 2))
    _, point = np.unique(point[keep], return_inverse=True)
    return _triangulated(view[keep], point, xy[keep], T_nominal, cam.fx, 50.0, 0)


def _station_error_m(T, T_true):
    """RMS over stations of the camera-mean centre error, its mean over stations removed (the
    station-to-station error that bends a cloud; the common part is the gauge)."""
    e = (T[..., :3, 3] - T_true[..., :3, 3]).mean(1)
    return float(np.sqrt(np.mean(np.sum((e - e.mean(0)) ** 2, 1))))


@pytest.fixture(scope="module")
def imprecise():
    rig = small_rig(travel_m=0.06)
    rig = replace(rig, errors={**rig.errors, "cnc_position_sigma_m": 3e-4, "cnc_straightness_sigma_m": 3e-4})
    T_nom = nominal_poses(rig, CFG)
    T_true = true_poses(rig, CFG, seed=11)
    tracks = _synthetic_tracks(rig, T_true, T_nom, 0.2, np.random.default_rng(5))
    adj = adjust_poses(tracks, T_nom, rig.arch_centre(0.0), PosePriors.from_errors(rig.errors), rig.camera.fx,
                       sigma_px=0.2)
    return rig, T_nom, T_true, tracks, adj


def test_imprecise_cnc_station_errors_are_recovered(imprecise):
    _, T_nom, T_true, tracks, adj = imprecise
    before, after = _station_error_m(T_nom, T_true), _station_error_m(adj.T_world_cam, T_true)
    assert before > 2e-4  # the drawn CNC errors: ~0.3 mm per axis
    assert after < 0.15 * before, (before, after)
    # The reprojection error falls to the feature noise (0.2 px per axis: 0.28 px RMS in 2-D).
    assert adj.rms_before_px > 1.0
    assert adj.rms_after_px < 0.35, adj.summary()


def test_relative_camera_pointing_is_recovered(imprecise):
    """The cameras' pointing relative to each other (the common part is the gauge)."""
    _, T_nom, T_true, _, adj = imprecise

    def relative_deg(T):
        R01 = T[0, 0, :3, :3].T @ T[0, 1, :3, :3]
        R01t = T_true[0, 0, :3, :3].T @ T_true[0, 1, :3, :3]
        return np.rad2deg(np.arccos(np.clip((np.trace(R01.T @ R01t) - 1) / 2, -1, 1)))

    assert relative_deg(adj.T_world_cam) < 0.3 * relative_deg(T_nom)


def test_exact_data_leaves_the_nominal_poses(rng):
    """Perfect build, noiseless tracks: nothing to correct, and the priors hold the gauge."""
    rig = small_rig(travel_m=0.04)
    T_nom = nominal_poses(rig, CFG)
    tracks = _synthetic_tracks(rig, T_nom, T_nom, 0.0, rng, n_points=200)
    adj = adjust_poses(tracks, T_nom, rig.arch_centre(0.0), PosePriors.from_errors(rig.errors), rig.camera.fx)
    assert np.abs(adj.station_shift_m).max() < 1e-6
    assert np.abs(adj.T_world_cam[..., :3, 3] - T_nom[..., :3, 3]).max() < 1e-6


def test_feature_tracks_of_rendered_views(rig_small):
    from hardware.sim.rail_scene import make_rail_scene, render_view

    cfg = parse_label("30-2-(30-60)-1")
    rig = replace(rig_small, travel_m=0.02)
    T = nominal_poses(rig, cfg)
    scene = make_rail_scene("56E1", 0.06, seed=4)
    imgs = np.stack([[render_view(scene, rig.camera, T[s, j], rng=np.random.default_rng([s, j]))
                      for j in range(2)] for s in range(T.shape[0])])
    tr = feature_tracks(imgs, T, cfg, rig.camera, downscale=1, n_features=1500)
    assert tr.n_tracks > 200
    views = set(map(tuple, tr.view))
    assert len(views) == 6  # every view takes part
    # Tracks link the two cameras, not only the stations of one camera.
    cams_per_track = np.zeros((tr.n_tracks, 2), bool)
    cams_per_track[tr.point, tr.view[:, 1]] = True
    assert cams_per_track.all(1).sum() > 20
    # With the exact poses the triangulated tracks on the rail (not the bed) lie on its outline.
    from hardware.rail_profile import profile_polyline

    outline = profile_polyline(scene.section, 2e-4)
    from scipy.spatial import cKDTree

    on_rail = tr.p_world_m[:, 2] > 3e-3
    assert on_rail.sum() > 100
    d, _ = cKDTree(outline).query(tr.p_world_m[on_rail, 1:])
    assert np.median(d) < 3e-4, np.median(d)
