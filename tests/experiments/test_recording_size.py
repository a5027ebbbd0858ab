"""`experiments.recording_size.synthetic_recording`: the recorder written faster than real time
(the size-per-hour and writer-memory figures of recordings/README.md and experiments/README.md)."""

from __future__ import annotations

from experiments.recording_size import synthetic_recording
from tracker.recording import summarize


def test_synthetic_recording_keeps_every_frame_and_samples_the_writer(tmp_path):
    path = tmp_path / "syn.rrd"
    out = synthetic_recording(path, 2.0, rate_hz=4.0)
    assert out["frames"] == 480 and out["bytes"] == path.stat().st_size > 0
    assert out["footer"] is False and b"FOOT" not in path.read_bytes()[-16:]
    assert len(out["rss_mb"]) == 2 and all(m > 0 for m in out["rss_mb"])  # one sample per simulated minute
    s = summarize(path)
    assert s["frames"] == 480 and s["tip_samples"] == 480
    assert s["images"] and all(n == 480 // 30 for n in s["images"].values()), s["images"]
