"""The lens model chosen by held-out reprojection error (synthetic chessboard views)."""

import calib_synth as cs
import numpy as np
import pytest

from calibration.intrinsics import ViewObservation
from calibration.lens_model import choose_lens_model, held_out_errors, held_out_rms
from vision.camera import CameraModel


def _views(cam: CameraModel, seed: int):
    bv = cs.board_views(cam, n=16, noise_px=0.05, rng=np.random.default_rng(seed))
    return [ViewObservation(f"v{k}", np.arange(len(b.P_board_m)), b.uv_px, b.P_board_m) for k, b in enumerate(bv)]


@pytest.mark.parametrize("prism", [False, True])
def test_a_thin_prism_lens_needs_12_coefficients_a_plain_one_5(prism):
    base = cs.camera()
    d = np.zeros(12)
    d[:5] = base.dist
    if prism:
        d[8:12] = [-0.0008, 0.018, 0.0006, -0.014]  # the virtual rig's cam0 (a tilted element)
    cam = CameraModel(base.K, d, base.image_size)
    ch = choose_lens_model(_views(cam, 3), cam.image_size)
    assert ch.model == ("thin_prism" if prism else "standard"), (ch.reason, ch.candidates)
    assert "held-out" in ch.reason and "structure" in ch.reason
    c = ch.candidates
    if prism:
        assert c["standard"]["structure_p"] < 0.01 < c["thin_prism"]["structure_p"]
        assert c["thin_prism"]["held_out_rms_px"] < c["standard"]["held_out_rms_px"]
        assert c["thin_prism"]["held_out_z_vs_standard"] > 2
    else:  # in-sample the richer models always fit better; on left-out views they are no better
        assert c["thin_prism"]["rms_px"] < c["standard"]["rms_px"]
        assert c["thin_prism"]["held_out_z_vs_standard"] <= 2


def test_held_out_errors_predict_left_out_views_worse_than_in_sample():
    cam = cs.camera()
    views = _views(cam, 5)[:8]
    ho = held_out_errors(views, cam.image_size, "standard", folds=4)
    assert [len(e) for e in ho] == [len(v.corners_px) for v in views]
    r = held_out_rms(views, cam.image_size, "standard", folds=4)
    ch = choose_lens_model(views, cam.image_size, models=("standard",), folds=4)
    assert ch.candidates["standard"]["held_out_rms_px"] == pytest.approx(r)
    # noise 0.05 px per coordinate: ~0.07 px in-sample, a little more on views the fit never saw
    assert ch.candidates["standard"]["rms_px"] < r < 0.1
