import json

import pytest

from stereotrack.cli import main


def test_bench_geometry_json_scores_against_truth(capsys):
    rc = main(["bench", "geometry", "--repeats", "10", "--points", "4", "--circle-points", "60", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    tri = out["triangulation"]
    assert set(tri) == {"midpoint", "dlt", "optimal", "reprojection"}
    for s in tri.values():
        assert s["median_ms"] > 0 and s["p99_ms"] >= s["median_ms"]
        # The measured error agrees with the first-order prediction from the pixel noise.
        assert s["rms_err_mm"] == pytest.approx(out["predicted_rms_err_mm"], rel=0.1)
    for s in out["circle_3d"].values():
        assert abs(s["radius_err_mm"]) < 5 and s["center_err_mm"] < 5


def test_bench_geometry_bad_arguments(capsys):
    assert main(["bench", "geometry", "--repeats", "1"]) == 2
    assert "--repeats >= 10" in capsys.readouterr().err
