"""`bench soak` for one minute (CI; the 30-minute figures are in experiments/README.md:
``nice -n 10 python -m stereotrack bench soak --minutes 30 --record /tmp/soak.rrd --json``).

Memory is not asserted from the RSS of one noisy minute on a shared machine: the test shrinks
every ring so that it wraps within the minute and asserts that each then stays at its capacity
(what keeps a shift-long run flat), that threads and open files do not change once running, that
the queues stay within their bounds, that every figure is reported and the recording opens.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from experiments.soak import RSS_FLAT_MB_PER_MIN, AllocationGrowth, rss_trend, run_soak


def test_one_minute_soak_rings_wrap_and_stay_bounded(tmp_path):
    from experiments.analysis import analyze_recording

    rec = tmp_path / "soak.rrd"
    res = run_soak(1.0, sample_s=2.0, record_path=rec, frame_rate_hz=15.0,
                   config_overrides={"keep_results": 60}, truth_frames=120)
    for key in ("rss_mb_start", "rss_mb_end", "rss_slope_mb_per_min", "rss_trend", "latency_p99_ms_per_min", "faults",
                "threads_per_min", "open_files_per_min", "queue_depth_max_per_min", "samples", "bounded"):
        assert key in res, key
    assert len(res["per_minute"]) == 1 and res["per_minute"][0]["frames"] > 60
    b = res["bounded"]
    assert b["results"] == [60, 60] and b["truth_frames"] == [120, 120]  # wrapped, held at capacity
    assert all(held <= cap for held, cap in b.values())
    rows = np.array(res["samples"]["rows"])
    running = rows[rows[:, 0] > 20.0]  # past start-up (homing, worker pools)
    assert len(running) >= 5
    assert np.ptp(running[:, 2]) == 0 and np.ptp(running[:, 3]) == 0, running  # threads, open files
    q = res["queue_depth_max_per_min"][0]
    assert q["capture_cam0"] <= 2 and q["capture_cam1"] <= 2 and "publisher" in q
    assert res["torque_off"] is True and res["recording_bytes"] > 0
    assert res["recording_footer"] is False  # rerun's footer would grow the writer all shift
    assert analyze_recording(rec)["tracking"]["frames"] > 60


def test_rss_trend_verdicts():
    rng = np.random.default_rng(3)
    flat = list(300 + rng.normal(0, 1.0, 30))
    growing = list(300 + 2.0 * np.arange(30) + rng.normal(0, 1.0, 30))
    t = rss_trend(flat, 10)
    assert t["verdict"] == "flat" and t["minutes_fitted"] == 20
    assert t["slope_ci95_mb_per_min"][0] < 0 < t["slope_ci95_mb_per_min"][1] < RSS_FLAT_MB_PER_MIN
    g = rss_trend(growing, 10)
    assert g["verdict"] == "growing" and g["slope_mb_per_min"] == pytest.approx(2.0, abs=0.1)
    assert rss_trend(flat[:5], 3)["verdict"] == "undecided"  # two minutes: no interval


def test_allocation_growth_names_the_growing_site():
    g = AllocationGrowth(top=5)
    keep = []
    g.minute()
    line = sys._getframe().f_lineno + 1
    keep.extend(bytearray(1000) for _ in range(2000))  # ~2 MB from this very line
    g.minute()
    rep = g.report()
    top = rep["top_growth"][0]
    assert top["site"] == f"tests/experiments/test_soak.py:{line}", rep["top_growth"]
    assert top["grown_mb"] > 1.5 and top["grown_blocks"] >= 2000
    assert len(rep["traced_mb_per_min"]) == 2 and keep
