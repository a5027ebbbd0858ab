"""The refinement benchmark's pairs and figures (experiments.refine_bench; no timing asserted)."""

import numpy as np

from experiments.refine_bench import run_bench, synthetic_pairs


def test_bench_pairs_see_the_board_and_both_solvers_agree():
    pairs = synthetic_pairs(2, seed=3)
    for p in pairs:
        assert all(len(ids) >= 4 for ids, _uv in p["pair_markers"].values())
        assert all(np.all(np.isfinite(uv)) for _ids, uv in p["pair_markers"].values())
    out = run_bench(8, seed=0)
    assert out["pairs"] == 8 and set(out["solvers"]) == {"gauss-newton", "scipy"}
    assert all(r["ms_per_pair_median"] > 0 for r in out["solvers"].values())
    assert out["solvers_max_angle_difference_deg"] < 0.01  # the same MAP problem
    for r in out["solvers"].values():  # the board takes out part of the differential angle error
        # (on average: one pair whose encoders happen to be good can come out worse, at the images' ~0.03 deg)
        assert r["differential_angle_error_deg_rms"] < out["encoder_differential_angle_error_deg_rms"]
