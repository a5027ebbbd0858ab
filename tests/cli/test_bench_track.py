"""`stereotrack bench track --json`: the fields issue 15 asks for, from a tiny run (the paths,
unpaced and paced input, two, three and four cameras, the load at start and end). Slow (~1-2 min: two rigs staged and rendered):
``python -m pytest -q tests/cli/test_bench_track.py -m slow``."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from vision.errors import InputError


def _latency_ok(lat: dict) -> None:
    assert lat["p50"] > 0 and lat["p99"] >= lat["p50"]


@pytest.mark.slow
def test_bench_track_json_has_the_issue_fields():
    out = subprocess.run([sys.executable, "-m", "stereotrack", "bench", "track", "--json", "--frames", "12", "--clip", "3"],
                         capture_output=True, text=True, timeout=900, env=os.environ.copy())
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout)
    for block in (res, res["single_process"], res["processes"], res["cameras_3"], res["cameras_4"]):
        assert block["stereo_rate_hz"] > 0
        _latency_ok(block["latency_ms"])
        assert block["reacquire"]["rate_hz"] > 0
        _latency_ok(block["reacquire"]["latency_ms"])
        for paced in (block["paced"], block["reacquire"]["paced"]):  # frames at 100 Hz, as from a camera
            assert paced["input"] == "paced 100 Hz" and paced["stereo_rate_hz"] >= 0 and paced["dropped"] >= 0
        for name, m in block["modes"].items():
            # paced input: what a loaded machine cannot take in time is dropped (not a fixed count)
            assert m["frames"] >= (1 if name.endswith("_paced") else 6)
            assert m["load_start"]["1min"] is not None and m["load_end"]["1min"] is not None
            _latency_ok(m["latency_ms"])
    assert res["path"] == "default" and res["modes"]["roi"]["cameras"] == 2
    assert res["modes"]["full"]["pyramid_levels"] == 1 and res["single_process"]["modes"]["full"]["pyramid_levels"] == 0
    assert res["single_process"]["modes"]["roi"]["path"] == "single-process"
    assert res["processes"]["modes"]["roi"]["path"] == "worker-processes"
    assert res["processes"]["modes"]["roi"]["cpu_ms_per_frame"]["workers"] > 0
    assert res["cameras_4"]["modes"]["full"]["cameras"] == 4 and res["cameras_3"]["modes"]["roi_paced"]["cameras"] == 3
    assert set(res["modes"]["roi"]["gc"]) == {"gen0", "gen1", "gen2"}
    cpu = res["modes"]["roi"]["cpu_ms_per_frame"]  # per stage: the loop's threads, the processing thread's stages
    assert {"servo", "capture_roi", "detect", "process"} <= set(cpu["threads"]) and cpu["threads"]["detect"] > 0
    assert {"measure", "filter", "publish"} <= set(cpu["process_stages"]) and cpu["servo_simulator"] is not None
    for r in res["ratio"].values():
        assert set(r) == {"roi_rate", "roi_latency_p99", "reacquire_rate", "reacquire_latency_p99"}
    for k in ("load_start", "load_end"):
        assert set(res[k]) == {"1min", "5min", "15min"}


def test_bench_track_rejects_bad_arguments():
    from stereotrack.commands.bench_track import _bench

    class A:
        modes, frames, clip, pyramid_levels = "roi,fast", 100, 10, 1

    with pytest.raises(InputError, match="--modes"):
        _bench(A())
    A.modes, A.pyramid_levels = "roi", 7
    with pytest.raises(InputError, match="--pyramid-levels"):
        _bench(A())


def test_stage_cpu_is_each_stage_threads_own_cpu_time_per_group():
    """The per-stage CPU figures of ``bench track``: a thread's own CPU clock, grouped by the
    loop's thread names; a thread that sleeps costs nothing, one that computes does."""
    import threading
    import time

    from experiments.bench_track import stage_cpu_ms, thread_cpu_s

    go, done = threading.Event(), threading.Event()

    def busy():
        go.wait()
        t_end = time.thread_time() + 0.05
        while time.thread_time() < t_end:
            pass
        done.wait()

    workers = [threading.Thread(target=busy, name="process", daemon=True),
               threading.Thread(target=done.wait, name="capture-cam0", daemon=True)]
    for th in workers:
        th.start()
    before = thread_cpu_s()
    go.set()
    for _ in range(200):  # a loaded machine may take a while to give the thread its 50 ms
        time.sleep(0.05)
        per_group = stage_cpu_ms(before, thread_cpu_s(), 10)
        if per_group["process"] >= 4.9:
            break
    done.set()
    assert 4.9 <= per_group["process"] < 50  # 50 ms of CPU over 10 groups
    assert per_group["capture_roi"] < 1.0  # waited on an event: no CPU
    assert "driver" in per_group  # the calling (main) thread
