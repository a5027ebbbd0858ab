"""`stereotrack rail evaluate` on two clouds with a known answer; bad input is one line, exit 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from inspection.cloud_io import Cloud, write_cloud

TEMPLE = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "middlebury_templeSparseRing"


def run(*args):
    return subprocess.run([sys.executable, "-m", "stereotrack", "rail", *args], capture_output=True, text=True,
                          timeout=300)


def test_evaluate_json_on_offset_planes(tmp_path):
    g = np.arange(-0.02, 0.02, 5e-4)
    x, y = np.meshgrid(g, g)
    gt = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    write_cloud(tmp_path / "gt.ply", Cloud(gt, normals=np.tile([0, 0, 1.0], (len(gt), 1))))
    write_cloud(tmp_path / "ex.ply", Cloud(gt[::3] + [0, 0, 3e-4]))
    r = run("evaluate", str(tmp_path / "ex.ply"), str(tmp_path / "gt.ply"), "--json", "--out", str(tmp_path / "ev"))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["ex_gt_mean_mm"] == pytest.approx(0.3, abs=1e-6)
    assert out["ex_gt_std_mm"] == pytest.approx(0.0, abs=1e-6)
    assert out["gt_ex_mean_mm"] == pytest.approx(0.3, abs=1e-6)
    assert {"ex_gt_std_mm", "gt_ex_std_mm"} <= set(out)
    assert (tmp_path / "ev" / "ex_gt.png").stat().st_size > 10000


def test_bad_input_is_one_line(tmp_path):
    r = run("evaluate", str(tmp_path / "missing.ply"), str(tmp_path / "b.ply"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "missing.ply" in r.stderr
    r = run("simulate", "--label", "38-4-(30-60-120)-1", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "Y says 4 cameras but (Z) lists 3 angles" in r.stderr
    r = run("sweep", "--groups", "16")
    assert r.returncode == 2 and "16 is not a group" in r.stderr
    r = run("refine", "--rig", str(tmp_path / "nope.yaml"))
    assert r.returncode == 2 and "nope.yaml" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run("refine", "--group", "0")
    assert r.returncode == 2 and "groups 1-15" in r.stderr


@pytest.mark.skipif(not TEMPLE.is_dir(), reason="../shared/data/middlebury_templeSparseRing not present")
def test_middlebury_known_pose_inside_the_box_and_consistent(tmp_path):
    r = run("middlebury", "--data", str(TEMPLE), "--json", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["points"] > 10000
    assert out["inside_bbox_fraction"] > 0.95
    assert out["reprojection_median_px"] <= 1.0
    assert (tmp_path / "temple.png").is_file()
