"""`stereotrack bearing plan|measure` through the real command line."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from inspection.cloud_io import write_cloud
from stereotrack.cli import main

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "inspection" / "bearing"))
from test_measure import _bearing_cloud  # noqa: E402


def _run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_plan_json(capsys):
    code, out, _ = _run(capsys, "bearing", "plan", "--overlap", "0.7", "--json")
    assert code == 0
    d = json.loads(out)
    # eq 10 with W_w at the minimum distance
    assert d["b_base_m"] == pytest.approx(d["fov_width_m"] * 0.3 / 3)
    assert d["camera_step_m"] <= 3 * d["b_base_m"] + 1e-9
    assert d["torque"]["eq9_torque_nm"] == pytest.approx(0.011985, abs=2e-6)
    assert d["torque"]["printed_torque_nm"] == 0.01028
    arc = d["base_plate_seen_half_arc_deg"]
    assert 90 < arc["any_incidence"] < 100 and arc["within_70deg_incidence"] < arc["any_incidence"]


def test_measure_labelled_clouds(tmp_path, capsys):
    rng = np.random.default_rng(8)
    a = write_cloud(tmp_path / "a.ply", _bearing_cloud(rng))
    b = write_cloud(tmp_path / "b.pcd", _bearing_cloud(rng, d_m=0.002))
    code, out, _ = _run(capsys, "bearing", "measure", str(a), str(b), "--ref-length-mm", "150",
                        "--out", str(tmp_path / "res"), "--pictures", "--json")
    assert code == 0
    rows = json.loads(out)["rows"]
    assert [r["displacement_mm"] for r in rows] == pytest.approx([6.0, 4.0], abs=0.15)
    assert (tmp_path / "res" / "table.csv").is_file()
    assert (tmp_path / "res" / "site_000" / "measurement.png").stat().st_size > 10000


def test_measure_errors_name_the_input(tmp_path, capsys):
    rng = np.random.default_rng(9)
    p = write_cloud(tmp_path / "noref.ply", _bearing_cloud(rng, with_ref=False))
    code, _, err = _run(capsys, "bearing", "measure", str(p), "--ref-length-mm", "150")
    assert code == 2 and "noref.ply" in err and "reference" in err
    code, _, err = _run(capsys, "bearing", "measure", str(p))
    assert code == 2 and "--ref-length-mm" in err
    code, _, err = _run(capsys, "bearing", "measure", str(tmp_path / "missing.ply"))
    assert code == 2 and "missing.ply" in err


def test_experiment_reduced_form(tmp_path, capsys):
    """CI's reduced form of `bearing experiment` (full form: experiments/README.md): one Table II
    flight on coarse images with a small segmenter, scored against the simulator's truth."""
    from experiments.bearing_study import segmenter_training_clouds
    from inspection.bearing.segment import save_segmenter, train_segmenter

    seg = train_segmenter(segmenter_training_clouds(2, binning=6), n_augmented=4, max_iter=30, points_per_cloud=2000)
    save_segmenter(seg, tmp_path / "seg.pkl")
    code, out, _ = _run(capsys, "bearing", "experiment", "--tables", "II", "--runs", "1", "--binning", "6",
                        "--model", str(tmp_path / "seg.pkl"), "--workdir", str(tmp_path / "w"), "--json")
    assert code == 0
    rows = {r["table"]: r for r in json.loads(out)["rows"]}
    assert set(rows) == {"I", "II"}
    ii = rows["II"]
    assert ii["runs"] == 1 and ii["failed"] == 0 and ii["ground_truth_mm"] == pytest.approx(6.0, abs=0.5)
    for k in ("mean_mm", "std_mm", "rmse_mm", "max_error_mm"):
        assert np.isfinite(ii[k])
    assert ii["rmse_mm"] < 1.0  # coarse images: far looser than the full form's 0.2 mm target
    assert 0.5 < rows["I"]["accuracy"] <= 1 and 0 < rows["I"]["miou"] <= 1
