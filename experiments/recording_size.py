"""Recording size per hour and ``analyze`` time, from recordings written faster than real time.

:func:`synthetic_recording` writes what ``stereotrack track --record`` writes (the same
:class:`tracker.rerun_stream.RerunPublisher`, the same batches of ``record_batch_s`` of results, the
same image policy) from synthetic stereo results: a tip slewing on a circle with millimetre noise, the
tip board's markers triangulated in every frame, every scalar of the schema, and camera images
rendered by the virtual rig (a few per camera, reused: the JPEG size of a rendered frame is set by
its sensor noise, which every rendering has). Only the wall clock differs: an hour is written in
a few minutes. It also samples the writer's RSS once per simulated minute (``rss_mb``): the
recorder's own memory, without a tracker (how the SDK's ``.rrd`` footer was found to grow it).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

LATENCY_STAGES = ("detect_roi", "wait_detect", "detect_cam0", "detect_cam1", "pose", "triangulate", "fit", "filter",
                  "control", "total", "since_available", "processing")


def _rendered_frames(n_per_camera: int = 3) -> dict[str, list[np.ndarray]]:
    import time as _t

    from hardware.sim.virtual_rig import VirtualRig

    vr = VirtualRig.from_yaml()
    t0 = _t.monotonic_ns()
    return {c: [src.render_at(t0 + k * 33_000_000)[0] for k in range(n_per_camera)] for c, src in vr.cameras.items()}


def _result(i: int, t_ns: int, rate_hz: float, rng: np.random.Generator, n_markers: int):
    from tracker.types import StereoResult

    phi = 2 * math.pi * 0.02 * i / rate_hz
    tip = np.array([6.0 * math.cos(phi), 6.0 * math.sin(phi), 4.0]) + rng.normal(0, 0.001, 3)
    T_cam = {}
    for k, c in enumerate(("cam0", "cam1")):
        T = np.eye(4)
        T[:3, 3] = [(-1) ** k * 1.0, 0.0, 1.5]
        T[:3, :3] = np.array([[math.cos(phi), -math.sin(phi), 0], [math.sin(phi), math.cos(phi), 0], [0, 0, 1]])
        T_cam[c] = T
    ids = np.arange(n_markers)
    corners = tip + rng.normal(0, 0.05, (n_markers, 4, 3))
    det = {c: (ids, rng.uniform(0, 1200, (n_markers, 4, 2))) for c in T_cam}
    T_b = np.eye(4)
    T_b[:3, 3] = tip
    return StereoResult(
        frame_index=i, t_ns=t_ns, T_world_cam=T_cam,
        angles_rad={"gimbal0": (phi, 0.3 + rng.normal(0, 1e-4)), "gimbal1": (phi + 0.1, 0.3 + rng.normal(0, 1e-4))},
        marker_ids=ids, marker_corners_world_m=corners, tip_world_m=tip, tip_filtered_world_m=tip + rng.normal(0, 5e-4, 3),
        tip_velocity_m_s=rng.normal(0, 0.5, 3), T_world_board=T_b,
        boom={"slew_rad": phi, "boom_rad": 0.6, "radius_m": 6.0, "height_m": 4.0},
        image_error_px={g: tuple(rng.normal(0, 5, 2)) for g in ("gimbal0", "gimbal1")},
        control_rad_s={g: tuple(rng.normal(0, 0.05, 2)) for g in ("gimbal0", "gimbal1")},
        detections=det, latency_ms={s: float(rng.uniform(1, 40)) for s in LATENCY_STAGES},
        dropped={"cam0": i // 500, "cam1": i // 700, "unpaired": i // 300, "stale_encoder": 0},
        lost={"cam0": False, "cam1": False}, triangulation_residual=rng.uniform(0, 1e-3, n_markers),
        roi_px={c: (400, 300, 500, 400) for c in T_cam}, reproj_err_px=rng.uniform(0, 0.5, n_markers),
        fit_rms_m=float(rng.uniform(0, 1e-3)), gated=False,
        t_exposure_ns={c: t_ns for c in T_cam}, seq={c: i for c in T_cam},
    )


def synthetic_recording(path: str | Path, minutes: float, *, rate_hz: float = 30.0, images=None,
                        batch_s: float | None = None, n_markers: int = 4, rig=None, seed: int = 0, progress: bool = False,
                        footer: bool | None = None) -> dict:
    """Write ``minutes`` of a tracking recording at ``rate_hz`` to ``path`` as fast as possible.

    ``images``: the :class:`tracker.rerun_stream.ImagePolicy` (default: the recording default,
    :data:`tracker.rerun_stream.RECORD_IMAGES`); ``footer``: write rerun's footer (default
    :data:`tracker.rerun_stream.RECORD_FOOTER`). Returns {path, minutes, frames, bytes,
    mb_per_hour, write_s, images, footer, rss_mb (the process's RSS after each simulated minute)}.
    """
    from tqdm import tqdm

    from experiments.soak import rss_mb as _rss_mb
    from tracker.rerun_stream import RECORD_FOOTER, RECORD_IMAGES, RerunPublisher

    policy = images or RECORD_IMAGES
    path = Path(path)
    if path.exists():
        path.unlink()
    rendered = _rendered_frames()
    rng = np.random.default_rng(seed)
    n = int(round(minutes * 60 * rate_hz))
    period_ns = int(1e9 / rate_hz)
    t0_ns = 10**12
    footer = RECORD_FOOTER if footer is None else bool(footer)
    pub = RerunPublisher(record_path=path, image_every_n=policy.every_n, jpeg_quality=policy.jpeg_quality,
                         flush_s=0.0, record_footer=footer)
    pub.start(rig, recording_name="synthetic recording", worker=False)
    # the file's batches, as the worker sends them (record_batch_s of results)
    per_batch = max(1, int(round((pub.record_batch_s if batch_s is None else batch_s) * rate_hz)))
    t_wall = time.perf_counter()
    n_img = 0
    rss_mb, per_min = [], int(round(60 * rate_hz))
    try:
        for i0 in tqdm(range(0, n, per_batch), disable=not progress, desc="writing", unit="batch"):
            res = [_result(i, t0_ns + i * period_ns, rate_hz, rng, n_markers) for i in range(i0, min(n, i0 + per_batch))]
            imgs = []
            for r in res:
                if r.frame_index % policy.every_n == 0:
                    frames = {c: v[(r.frame_index // policy.every_n) % len(v)] for c, v in rendered.items()}
                    imgs.append((r.frame_index, r.t_ns, frames, r.detections, r.roi_px))
                    n_img += len(frames)
            pub.write_now(res, imgs)
            if (i0 + per_batch) // per_min > i0 // per_min:  # a simulated minute written
                pub.recording.flush()
                rss_mb.append(round(_rss_mb(), 1))
    finally:
        pub.close()
    write_s = time.perf_counter() - t_wall
    size = path.stat().st_size
    return {"path": str(path), "minutes": minutes, "frames": n, "bytes": size,
            "mb_per_hour": size / 2**20 / (minutes / 60.0), "write_s": round(write_s, 1), "images": n_img,
            "policy": {"every_n": policy.every_n, "jpeg_quality": policy.jpeg_quality}, "rate_hz": rate_hz,
            "footer": footer, "rss_mb": rss_mb}


def time_analyze(path: str | Path) -> float:
    """Wall time of ``stereotrack analyze --json`` on a recording in this process (imports warm) [s]."""
    from experiments.analysis import analyze_recording

    t0 = time.perf_counter()
    analyze_recording(path)
    return time.perf_counter() - t0
