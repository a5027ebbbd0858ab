"""The bearing diagnostic finds the experiment's case by table, condition and run."""

import pytest

from experiments.bearing_diagnose import _case


def test_case_lookup():
    c = _case("III", "330 deg", 7)
    assert (c.seed, c.yaw_deg, c.random_landing) == (35007, -30, True)
    t = _case("IV", "traditional", 12)
    assert (t.seed, t.n_tiers, t.random_landing) == (3012, 1, False)
    with pytest.raises(SystemExit, match="no case"):
        _case("III", "45 deg", 0)
