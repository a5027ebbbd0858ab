"""Endurance (soak) runs of the tracking loop on the virtual rig, and the session they share with
the fault-matrix tests.

:class:`VirtualSession` builds what ``stereotrack track`` builds on the virtual rig (simulated
bus on a pty, rendered cameras, the real :class:`tracker.loop.Tracker`, optionally the rerun
recorder), with every imperfection of the honest rig switched off by default
(:func:`hardware.sim.virtual_rig.ideal_config`) so a test or a soak adds only the fault it is
about. The gimbals are pre-aimed at the tip through the simulator's truth (staging, as an operator
pointing the cameras at start; the loop never sees truth).

:func:`run_soak` samples once per ``sample_s`` and reports per minute: RSS [MB], threads, open
file descriptors, queue depths (publisher, capture jobs, camera queues) and the p99 of the
exposure -> tip latency, plus the slopes of RSS, threads and open files (least squares over the
minutes after the first, which holds the start-up allocations), the RSS trend after a warm-up with
its 95 % interval and a verdict (:func:`rss_trend`), and the fill of every ring (``bounded``).

Where memory goes: each minute also has glibc's heap (``malloc_mb``: in use, free in its arenas,
mapped apart) and the rest of the RSS (``rss_outside_malloc_mb``); ``trace_top`` adds the Python
allocation sites that grew since minute 1 (:class:`AllocationGrowth`, tracemalloc).
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """This process's resident set size [MB]."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class _MallInfo2(__import__("ctypes").Structure):
    _fields_ = [(n, __import__("ctypes").c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                             "fsmblks", "uordblks", "fordblks", "keepcost")]


def _malloc_mb() -> dict[str, float] | None:
    """glibc's view of the C heap [MB]: ``in_use`` (allocated, Python's and native: OpenCV,
    rerun, numpy), ``free_in_arenas`` (freed but kept: fragmentation), ``mmapped`` (large blocks
    mapped apart). Tells a native leak (in_use grows) from fragmentation (free grows). None off glibc."""
    import ctypes

    try:
        fn = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return None
    fn.restype = _MallInfo2
    m = fn()
    return {"in_use": round(m.uordblks / 2**20, 1), "free_in_arenas": round(m.fordblks / 2**20, 1),
            "mmapped": round(m.hblkhd / 2**20, 1)}


def _open_files() -> int:
    return len(os.listdir("/proc/self/fd"))


class VirtualSession:
    """The virtual rig, its bus, the tracker and (optionally) the recorder, ready to run.

    Parameters
    ----------
    ideal : switch every imperfection off (:func:`~hardware.sim.virtual_rig.ideal_config`).
    frame_rate_hz : camera frame rate (None: the YAML's).
    record_path : write a rerun recording there (the publisher of ``track --record``).
    publisher_kw : extra :class:`tracker.rerun_stream.RerunPublisher` arguments.
    config_overrides : dotted :class:`tracker.config.TrackerConfig` overrides.
    config_edit : ``f(yaml mapping)`` applied to the virtual rig's mapping before it is built.
    aim : pre-aim the gimbals at the tip (through truth) before the loop starts.
    clock : "real" (threads, :meth:`start`) or "sim" (lock step on simulated time,
        :meth:`run_lockstep`).
    """

    def __init__(self, *, ideal: bool = True, frame_rate_hz: float | None = None, record_path=None,
                 publisher_kw: dict | None = None, config_overrides: dict | None = None, config_edit=None,
                 aim: bool = True, clock: str = "real") -> None:
        from experiments.setup import open_bus
        from hardware.sim.operator import point_gimbals
        from hardware.sim.sim_clock import SimClock
        from hardware.sim.virtual_rig import DEFAULT, VirtualRig, ideal_config, load_config
        from tracker.config import TrackerConfig
        from tracker.loop import Tracker

        if clock not in ("real", "sim"):
            raise ValueError(f"clock must be 'real' or 'sim', got {clock!r}")
        cfg = load_config(DEFAULT)
        if ideal:
            cfg = ideal_config(cfg)
        if config_edit is not None:
            config_edit(cfg)
        self.vr = vr = VirtualRig(cfg, where=str(DEFAULT), frame_rate_hz=frame_rate_hz,
                                  clock=SimClock() if clock == "sim" else None)
        self.pub = None
        self.bus = None
        vr.start(cameras=False, motion=False)
        try:
            self.rig = vr.truth_rig()
            self.bus = open_bus(vr)
            self.bus.open()
            if aim:
                point_gimbals(vr, self.bus, vr.truth_tip_world_m(), truth=self.rig)
            cameras = dict(vr.cameras)
            if record_path is not None:
                from tracker.rerun_images import ImageTap
                from tracker.rerun_stream import RECORD_IMAGES, RerunPublisher

                self.pub = RerunPublisher(record_path=record_path, **{"record_images": RECORD_IMAGES,
                                                                      **(publisher_kw or {})})
                self.pub.start(self.rig, recording_name="stereotrack virtual session")
                cameras = {k: ImageTap(s, self.pub) for k, s in cameras.items()}
            prof = vr.servo_profile
            over = {"servo.profile_velocity": int(prof.get("profile_velocity", 300)),
                    "servo.profile_acceleration": int(prof.get("profile_acceleration", 80))}
            over.update(config_overrides or {})
            tcfg = TrackerConfig(frame_period_s=1.0 / vr.camera_settings.frame_rate_hz).overridden(over)
            self.tracker = Tracker(self.rig, cameras, self.bus, config=tcfg,
                                   sinks=[self.pub] if self.pub is not None else [],
                                   **({"clock": vr.clock} if clock == "sim" else {}))
        except BaseException:
            self.close()
            raise

    def start(self) -> VirtualSession:
        from hardware.sim.scene import motion_from_dict

        self.tracker.start()
        self.vr.crane.set_motion(motion_from_dict(self.vr.config["crane"]["motion"]))
        return self

    def run_lockstep(self, duration_s: float, *, on_time=None, frame_hook=None):
        """Start the crane's motion and run the loop in lock step for ``duration_s`` of simulated
        time (:func:`experiments.lockstep.run_lockstep`; ``clock="sim"``); returns the stats."""
        from experiments.lockstep import run_lockstep
        from hardware.sim.scene import motion_from_dict

        self.vr.crane.set_motion(motion_from_dict(self.vr.config["crane"]["motion"]))
        run_lockstep(self.vr, self.tracker, self.vr.clock, duration_s, on_time=on_time, frame_hook=frame_hook)
        return self.tracker.stats()

    def torque(self) -> dict[int, bool | None]:
        """{servo id: torque enabled} read over the bus (None: the servo did not answer)."""
        out = {}
        for i in sorted(self.vr.servos):
            try:
                out[i] = bool(self.bus.torque_enabled(i))
            except Exception:
                out[i] = None
        return out

    def close(self) -> None:
        """Stop the loop (torque off), close the bus and the recorder, stop the rig. Idempotent."""
        tr = getattr(self, "tracker", None)
        if tr is not None:
            tr.stop()
        if self.pub is not None:
            self.pub.close()
        if self.bus is not None:
            try:
                self.bus.close()
            except Exception:
                pass
        self.vr.stop()

    def __enter__(self) -> VirtualSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _MinuteLatency:
    """A sink: the exposure -> tip latencies of the minute going on (emptied every minute)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency_ms: list[float] = []

    def publish(self, r) -> None:
        with self.lock:
            self.latency_ms.append(r.latency_ms.get("total", np.nan))


def _queue_depths(tr, pub) -> dict[str, int]:
    q = {f"capture_{c}": len(tr.capture._jobs[c]) for c in tr.camera_names}
    for c, src in tr.sources.items():
        inner = getattr(src, "_source", src)
        qq = getattr(inner, "_queue", None)
        if qq is not None and hasattr(qq, "qsize"):
            q[f"camera_{c}"] = int(qq.qsize())
    if pub is not None:
        q["publisher"] = len(pub._results)
        q["publisher_images"] = pub._frames.qsize()
    return q


class AllocationGrowth:
    """Where the Python heap grows: a :mod:`tracemalloc` statistic per allocation site at the end of
    every minute, diffed against the end of the warm-up (the first minute). Only the per-site sums
    are kept between minutes (a snapshot of every trace would itself weigh tens of MB). With it on
    the RSS includes tracemalloc's own bookkeeping (~ tens of bytes per live block), so the RSS
    figures of a traced run are not the loop's; the sites and the traced totals are."""

    def __init__(self, top: int = 15, nframes: int = 1) -> None:
        import tracemalloc

        self._tm = tracemalloc
        self.top = int(top)
        self._root = str(Path(__file__).resolve().parents[1]) + os.sep
        self._base: dict | None = None
        self._last: dict = {}
        self.traced_mb_per_min: list[float] = []
        if not tracemalloc.is_tracing():
            tracemalloc.start(nframes)

    def _sites(self) -> dict[str, tuple[int, int]]:
        snap = self._tm.take_snapshot().filter_traces([self._tm.Filter(False, self._tm.__file__),
                                                        self._tm.Filter(False, __file__)])
        out = {}
        for st in snap.statistics("lineno"):
            fr = st.traceback[0]
            out[f"{fr.filename.replace(self._root, '')}:{fr.lineno}"] = (st.size, st.count)
        return out

    def minute(self) -> None:
        self.traced_mb_per_min.append(round(self._tm.get_traced_memory()[0] / 2**20, 1))
        self._last = self._sites()
        if self._base is None:
            self._base = self._last

    def report(self) -> dict:
        base, last = self._base or {}, self._last
        grown = []
        for site, (size, count) in last.items():
            s0, c0 = base.get(site, (0, 0))
            grown.append((size - s0, count - c0, size, site))
        grown.sort(reverse=True)
        self._tm.stop()
        return {"traced_mb_per_min": self.traced_mb_per_min,
                "since": "end of minute 1",
                "top_growth": [{"site": site, "grown_mb": round(d / 2**20, 3), "grown_blocks": dc,
                                "size_mb": round(size / 2**20, 3)} for d, dc, size, site in grown[:self.top]]}


def _slope_per_min(values: list[float]) -> float | None:
    """Least-squares slope [unit/min] over the minutes after the first (start-up)."""
    v = np.asarray(values[1:], float)
    if len(v) < 2:
        v = np.asarray(values, float)
    if len(v) < 2:
        return None
    return float(np.polyfit(np.arange(len(v)), v, 1)[0])


#: RSS slope [MB/min] below which a soak counts as flat: 0.2 MB/min is under 100 MB over an 8-hour
#: shift, a third of the loop's working set, and below what the rings' contents alone can vary
RSS_FLAT_MB_PER_MIN = 0.2


def rss_trend(rss_mb_per_min: list[float], warmup_min: int) -> dict:
    """The RSS slope over the minutes after ``warmup_min`` with its 95 % confidence interval
    (ordinary least squares on the per-minute values, Student's t), and the verdict: ``flat`` when
    the interval's upper end is below :data:`RSS_FLAT_MB_PER_MIN` (growth, if any, within noise
    and under that bound), ``growing`` when its lower end is above it, else ``undecided``
    (too few minutes or too noisy to tell)."""
    from scipy import stats

    y = np.asarray(rss_mb_per_min[warmup_min:], float)
    out = {"warmup_min": warmup_min, "minutes_fitted": int(len(y)), "flat_below_mb_per_min": RSS_FLAT_MB_PER_MIN}
    if len(y) < 3:
        return {**out, "slope_mb_per_min": None, "slope_ci95_mb_per_min": None, "verdict": "undecided"}
    fit = stats.linregress(np.arange(len(y), dtype=float), y)
    half = float(stats.t.ppf(0.975, len(y) - 2) * fit.stderr)
    lo, hi = fit.slope - half, fit.slope + half
    verdict = "flat" if hi < RSS_FLAT_MB_PER_MIN else "growing" if lo > RSS_FLAT_MB_PER_MIN else "undecided"
    return {**out, "slope_mb_per_min": round(float(fit.slope), 3),
            "slope_ci95_mb_per_min": [round(float(lo), 3), round(float(hi), 3)],
            "verdict": verdict}


def _bounds(s: VirtualSession) -> dict[str, list[int]]:
    """[held, capacity] of every structure that fills as the run goes on (each a ring)."""
    tr = s.tracker
    out = {"results": [len(tr.results), tr.results.maxlen],
           "truth_frames": [len(s.vr.truth), s.vr.truth.max_frames],
           "latency_samples": [tr.latency.held(), tr.latency.maxlen],
           "bus_faults": [len(s.bus.faults), s.bus.faults.maxlen]}
    for g, h in tr.history.items():
        out[f"encoder_history_{g}"] = [len(h), h.capacity]
    return out


def run_soak(minutes: float, *, sample_s: float = 5.0, record_path: str | Path | None = None,
             frame_rate_hz: float | None = None, progress: bool = False, trace_top: int = 0,
             warmup_min: int | None = None, config_overrides: dict | None = None,
             truth_frames: int | None = None) -> dict:
    """Track on the virtual rig for ``minutes`` and report the per-minute resource figures.

    ``trace_top`` > 0: also the allocation sites that grew most (:class:`AllocationGrowth`).
    ``warmup_min``: minutes left out of the RSS trend (default a third of the run, at most 10).
    ``config_overrides`` / ``truth_frames``: ring sizes (e.g. ``{"keep_results": 100}``) so that
    a short run wraps them."""
    from tqdm import tqdm

    from hardware.sim.truth import TruthRecorder

    per_min: list[dict] = []
    samples: list[dict] = []
    series: list[list[float]] = []  # [t_s, rss_mb, threads, open_files] every sample
    minute = _MinuteLatency()
    bar = tqdm(total=int(round(minutes * 60)), unit="s", disable=not progress, desc="soak")
    growth = AllocationGrowth(trace_top) if trace_top > 0 else None
    warmup_min = min(10, int(minutes // 3)) if warmup_min is None else int(warmup_min)

    with VirtualSession(record_path=record_path, frame_rate_hz=frame_rate_hz, config_overrides=config_overrides) as s:
        if truth_frames is not None:
            s.vr.truth = TruthRecorder(truth_frames)
        tr = s.tracker
        tr.sinks.append(minute)
        rss_start = rss_mb()
        state = {}

        def close_minute(now: float) -> None:
            with minute.lock:
                lat, minute.latency_ms = minute.latency_ms, []
            depth = {}
            for smp in samples:
                for k, v in smp["queues"].items():
                    depth[k] = max(depth.get(k, 0), v)
            rss = samples[-1]["rss_mb"] if samples else rss_mb()
            heap = _malloc_mb()
            per_min.append({
                "minute": len(per_min) + 1,
                "frames": len(lat),
                "rss_mb": round(rss, 1),
                "malloc_mb": heap,
                # what the C heap does not hold: code, Python's object arenas, and the allocators of
                # the native libraries (rerun's and arrow's mimalloc); the recorder's growth shows here
                "rss_outside_malloc_mb": None if heap is None else round(rss - sum(heap.values()), 1),
                "threads": max((x["threads"] for x in samples), default=threading.active_count()),
                "open_files": max((x["open_files"] for x in samples), default=_open_files()),
                "queue_depth_max": depth,
                "latency_p99_ms": float(np.nanpercentile(lat, 99)) if len(lat) else None,
                "t_s": round(now - state["t0"], 1),
            })
            samples.clear()
            if growth is not None:
                growth.minute()

        def status(_tr) -> None:
            now = time.monotonic()
            smp = {"rss_mb": rss_mb(), "threads": threading.active_count(), "open_files": _open_files(),
                   "queues": _queue_depths(tr, s.pub)}
            samples.append(smp)
            series.append([round(now - state["t0"], 1), round(smp["rss_mb"], 1), smp["threads"], smp["open_files"]])
            bar.update(int(now - state["last"]))
            state["last"] = now - (now - state["last"]) % 1.0
            if now >= state["next_min"]:
                close_minute(now)
                state["next_min"] += 60.0

        s.start()  # set-up and homing count in minute 1
        state.update(t0=time.monotonic(), last=time.monotonic(), next_min=time.monotonic() + 60.0)
        stats = tr.run(minutes * 60.0, status=status, status_period_s=sample_s)
        if samples and (not per_min or time.monotonic() - state["t0"] > per_min[-1]["t_s"] + 30.0):
            close_minute(time.monotonic())
        torque = s.torque()
        bounds = _bounds(s)
    bar.close()
    rss = [m["rss_mb"] for m in per_min]
    out = {
        "minutes": minutes,
        "frames": stats.frames,
        "stereo_rate_hz": round(stats.stereo_rate_hz, 2),
        "rss_mb_start": round(rss_start, 1),
        "rss_mb_end": rss[-1] if rss else round(rss_mb(), 1),
        "rss_slope_mb_per_min": _slope_per_min(rss),
        "rss_trend": rss_trend(rss, warmup_min),
        "threads_per_min": [m["threads"] for m in per_min],
        "threads_slope_per_min": _slope_per_min([m["threads"] for m in per_min]),
        "open_files_per_min": [m["open_files"] for m in per_min],
        "open_files_slope_per_min": _slope_per_min([m["open_files"] for m in per_min]),
        "latency_p99_ms_per_min": [None if m["latency_p99_ms"] is None else round(m["latency_p99_ms"], 1)
                                   for m in per_min],
        "queue_depth_max_per_min": [m["queue_depth_max"] for m in per_min],
        "bounded": bounds,
        "faults": stats.faults,
        "torque_off": not any(torque.values()),
        "per_minute": per_min,
        "samples": {"columns": ["t_s", "rss_mb", "threads", "open_files"], "rows": series},
        "rig": "virtual rig, ideal_config (imperfections off), gimbals pre-aimed",
        "load_avg": os.getloadavg(),
    }
    if growth is not None:
        out["allocation_growth"] = growth.report()
    if record_path is not None:
        out["recording"] = str(record_path)
        out["recording_bytes"] = Path(record_path).stat().st_size if Path(record_path).exists() else None
        out["recording_footer"] = s.pub.record_footer  # rerun's footer grows the writer (tracker/rerun_stream.py)
    return out
