"""`stereotrack bench track`: throughput and per-stage latency of the tracking loop on the virtual
rig with PRE-RENDERED frames, so that rendering (the simulator's cost, not the tracker's) is not
counted.

Set-up (simulator truth is used here only to stage the scene, as a test would):

1. the virtual rig's servos run on their pty; the gimbals are driven once to look at the crane
   tip and held there (the servo thread of the loop keeps reading the real encoders over the
   DYNAMIXEL protocol at its normal rate, so its cost is in the measurement);
2. ``clip`` stereo pairs of the slewing crane are rendered at 1626x1236 from the cameras' true
   poses (scene time step chosen so the replay at ~100 Hz looks like the real slew speed);
3. a replay driver feeds both cameras' frames with one common, fresh timestamp, back and forth
   through the clip: unpaced, keeping at most ``depth`` pairs in flight (the loop is pipelined:
   detection of the next pair overlaps the estimation of the current one; this measures the
   throughput, and its latency includes the wait behind the pair in flight), and paced
   (``pace_hz``, default 100: the ``<mode>_paced`` runs), one group every 1/pace_hz s whatever
   the loop does, as cameras deliver (the latency a camera at that rate sees; frames the loop
   cannot take are dropped by the bounded queues and counted);
4. the loop runs as in ``stereotrack track`` but without control (the images are fixed), once
   with ROI tracking and once forced to full-frame detection (re-acquisition cost);
5. in the same command: the same two modes on the old single-process path (detection threads in
   the loop's process, full-resolution full-frame search; ``single_process``), on the worker
   processes (``processes``), and on the three- and four-gimbal rigs ``hardware/sim/virtual_rig_3.yaml``,
   ``virtual_rig_4.yaml`` (``cameras_3``, ``cameras_4``), so that ratios come from one sitting.
   The machine's load average is recorded at the start and end of the command
   and of every run (the machine is shared: figures without it mean little).

Latency here is "frame available -> tip published": from the driver's push of the frame (the
frame carries it, so a capture thread that wakes late on a loaded machine is counted; paced: from
the frame's due time, so a driver that wakes late is counted too) to the publish; the replayed frames carry a mid-exposure stamp ``readout_s`` (15 ms) before their
availability, as a real camera's would.

The simulated servos (the virtual rig's DYNAMIXEL bus with its 0.3 ms reply latency) run in a
child process by default (``servo_process=True``): they still share the machine's cores and the pty
with the loop, but not the loop's GIL, like real servos behind a USB adapter. In-process, the
bus thread holds the GIL while it times every reply (a cost of the simulator, not of the
tracker; experiments/README.md says how much); ``servo_process=False`` measures that pessimistic
setup. The driver waits for in-flight pairs on a condition signalled by a sink
(no polling: a polling thread takes the GIL thousands of times a second).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from dataclasses import dataclass, field

from hardware.cameras import Frame

#: the hot path's alternatives, run side by side with ``variants=True`` (default path otherwise)
VARIANTS = {
    "thread_pool": {"detection.inline": False},  # a pool thread detects (the default)
    "inline": {"detection.inline": True},  # the capture thread detects: one hand-over less per frame
    "gil_5ms": {"gil_switch_interval_s": 0.005},  # Python's default switch interval
    # the per-frame angle refinement (tracker.angle_refine, on by default) is the costliest stage
    "no_angle_refine": {"measure.refine_angles": False},
}

RIG_4 = "hardware/sim/virtual_rig_4.yaml"  # relative to the repository root (see _rig_path)
RIG_3 = "hardware/sim/virtual_rig_3.yaml"


@dataclass(frozen=True)
class ReplayFrame(Frame):
    """A replayed frame with the time it became available (the driver's push) [ns]."""

    t_available_ns: int = 0


@dataclass
class _Stats:
    delivered: int = 0
    dropped: int = 0
    stopped: bool = False


@dataclass
class ReplaySource:
    """A FrameSource fed by the replay driver (bounded queue, drop oldest)."""

    name: str
    queue_size: int = 2
    _q: list = field(default_factory=list)
    _cv: threading.Condition = field(default_factory=threading.Condition)
    _stats: _Stats = field(default_factory=_Stats)

    def start(self):
        return self

    def stop(self, timeout_s: float = 0.0) -> None:
        self._stats.stopped = True
        with self._cv:
            self._cv.notify_all()

    def push(self, frame: Frame) -> None:
        with self._cv:
            self._q.append(frame)
            while len(self._q) > self.queue_size:
                self._q.pop(0)
                self._stats.dropped += 1
            self._cv.notify()

    def read(self, timeout_s: float = 1.0):
        with self._cv:
            if not self._q and not self._stats.stopped:
                self._cv.wait(timeout_s)
            if not self._q:
                return None
            self._stats.delivered += 1
            return self._q.pop(0)

    @property
    def stopped(self) -> bool:
        return self._stats.stopped

    @property
    def stats(self) -> _Stats:
        return self._stats


class _Progress:
    """A sink that signals each published result (the replay driver waits on it)."""

    def __init__(self):
        self.cv = threading.Condition()
        self.n = 0

    def publish(self, result) -> None:
        with self.cv:
            self.n += 1
            self.cv.notify_all()

    def wait_for(self, n: int, timeout_s: float) -> None:
        with self.cv:
            self.cv.wait_for(lambda: self.n >= n, timeout_s)


def _servo_process_main() -> None:
    """Child process (``python -c``): the virtual rig's servos on their pty; answers pickled
    requests on stdin ("poses": the cameras' true poses now; anything else: stop)."""
    import pickle

    from hardware.sim.virtual_rig import DEFAULT, VirtualRig

    out, inp = sys.stdout.buffer, sys.stdin.buffer
    sys.stdout = sys.stderr  # nothing else may write to the message pipe
    rig_yaml = sys.argv[1] if len(sys.argv) > 1 and sys.argv[1] else None
    vr = VirtualRig.from_yaml(rig_yaml or DEFAULT)
    vr.start(cameras=False, motion=False)
    try:
        pickle.dump({"port": vr.port, "truth": vr.truth_rig()}, out)
        out.flush()
        while pickle.load(inp) == "poses":
            pickle.dump({c: vr.sim_camera_pose(c) for c in vr.cameras}, out)
            out.flush()
    except (EOFError, OSError):
        pass
    finally:
        vr.stop()


class _ServoProcess:
    """The virtual rig's simulated bus in a child process (``port``, ``truth``, ``poses()``)."""

    def __init__(self, rig_yaml):
        import pickle
        import subprocess

        self._pickle = pickle
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from experiments.bench_track import _servo_process_main; _servo_process_main()",
             str(rig_yaml or "")], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        try:
            info = pickle.load(self._proc.stdout)
        except (EOFError, pickle.UnpicklingError) as exc:
            self.stop()
            raise RuntimeError(f"the simulated servo process did not start: {exc}") from None
        self.port, self.truth = info["port"], info["truth"]

    @property
    def pid(self) -> int:
        return self._proc.pid

    def poses(self) -> dict:
        self._pickle.dump("poses", self._proc.stdin)
        self._proc.stdin.flush()
        return self._pickle.load(self._proc.stdout)

    def stop(self) -> None:
        try:
            self._pickle.dump("stop", self._proc.stdin)
            self._proc.stdin.close()
        except (OSError, ValueError):
            pass
        try:
            self._proc.wait(5.0)
        except Exception:  # pragma: no cover - best effort
            self._proc.terminate()


def load_average() -> dict:
    """The machine's load average {1min, 5min, 15min} (None where the OS has none)."""
    try:
        a = os.getloadavg()
    except OSError:  # pragma: no cover
        return {"1min": None, "5min": None, "15min": None}
    return {"1min": round(a[0], 2), "5min": round(a[1], 2), "15min": round(a[2], 2)}


#: thread name prefix -> the loop's stage it runs (tracker.loop's threads; the pool's "detect_N")
THREAD_STAGES = (("servo", "servo"), ("capture", "capture_roi"), ("detect", "detect"), ("process", "process"),
                 ("MainThread", "driver"))


def thread_cpu_s() -> dict[int, tuple[str, float]]:
    """{thread id: (stage, CPU time [s])} of this process's live Python threads (their own CPU
    clocks: unlike wall time, what a thread costs holds when other processes load the machine)."""
    out = {}
    for th in threading.enumerate():
        try:
            cpu = time.clock_gettime(time.pthread_getcpuclockid(th.ident))
        except (OSError, AttributeError, TypeError, ValueError):  # ended meanwhile, or no per-thread clocks
            continue
        stage = next((st for prefix, st in THREAD_STAGES if th.name.startswith(prefix)), "other")
        out[th.ident] = (stage, cpu)
    return out


def stage_cpu_ms(before: dict, after: dict, n: int) -> dict[str, float]:
    """CPU time per frame group [ms] of each stage's threads between two :func:`thread_cpu_s`."""
    out: dict[str, float] = {}
    for ident, (stage, cpu) in after.items():
        out[stage] = out.get(stage, 0.0) + cpu - before.get(ident, (stage, 0.0))[1]
    return {k: round(1e3 * v / max(1, n), 3) for k, v in sorted(out.items())}


def process_cpu_s(pid: int) -> float | None:
    """User + system CPU time [s] of another process (``/proc``; None where there is none)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _rig_path(rel: str = RIG_4) -> str:
    from pathlib import Path

    return str(Path(__file__).resolve().parent.parent / rel)


class _Staged:
    """A virtual rig staged for the benchmark: servos (child process) on the bus, gimbals pointed
    at the crane tip, ``clip`` frames per camera pre-rendered from their true poses."""

    def __init__(self, rig_yaml, *, clip: int, scene_dt_s: float, servo_process: bool, progress: bool):
        from tqdm import tqdm

        from hardware.dynamixel import DynamixelBus
        from hardware.sim.operator import point_gimbals
        from hardware.sim.scene import motion_from_dict
        from hardware.sim.virtual_rig import DEFAULT, VirtualRig

        self.vr = vr = VirtualRig.from_yaml(rig_yaml or DEFAULT)  # the scene and cameras (renders here)
        self.servos = _ServoProcess(rig_yaml) if servo_process else None
        if self.servos is None:
            vr.start(cameras=False, motion=False)
        port = self.servos.port if self.servos is not None else vr.port
        self.bus = DynamixelBus(port, vr.bus_baudrate)
        self.bus.open()
        try:
            self.truth = self.servos.truth if self.servos is not None else vr.truth_rig()
            t0 = time.monotonic_ns() + 10**9
            motion = motion_from_dict({**((vr.config.get("crane") or {}).get("motion") or {}), "kind": "slew"})
            vr.crane.set_motion(motion, t0_ns=t0)
            tip_mid = vr.truth_tip_world_m(t0 + int(clip / 2 * scene_dt_s * 1e9))
            point_gimbals(vr, self.bus, tip_mid, tol_ticks=2, timeout_s=10.0, truth=self.truth)
            time.sleep(0.3)
            self.images = {c: [] for c in vr.cameras}
            poses = self.servos.poses() if self.servos is not None else {c: vr.sim_camera_pose(c) for c in vr.cameras}
            t_render = time.perf_counter()
            for k in tqdm(range(clip), desc=f"pre-rendering {len(vr.cameras)} cameras", disable=not progress):
                t = t0 + int(k * scene_dt_s * 1e9)
                for c, src in vr.cameras.items():
                    self.images[c].append(src.render_at(t, T_world_cam=poses[c])[0])
            self.render_s = round(time.perf_counter() - t_render, 2)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        try:
            self.bus.set_torque([a.servo_id for g in self.vr.truth_rig().gimbals.values() for a in (g.pan, g.tilt)], False)
        except Exception:  # pragma: no cover - best effort
            pass
        self.bus.close()
        if self.servos is not None:
            self.servos.stop()
        else:
            self.vr.stop()


def _paced(m: dict) -> dict:
    return {"input": m["input"], "stereo_rate_hz": m["stereo_rate_hz"], "latency_ms": m["latency_ms"],
            "dropped": sum(v for k, v in m["dropped"].items() if k != "unpaired")}


def _headline(modes: dict) -> dict:
    """ROI tracking as the normal rate and latency; full-frame detection as the re-acquisition.
    ``stereo_rate_hz`` and ``latency_ms``: unpaced input (the throughput; the latency includes
    the wait behind the groups in flight); ``paced``: the latency with frames coming at a
    camera's rate."""
    out = {}
    if "roi" in modes:
        out["stereo_rate_hz"] = modes["roi"]["stereo_rate_hz"]
        out["latency_ms"] = modes["roi"]["latency_ms"]
    if "roi_paced" in modes:
        out["paced"] = _paced(modes["roi_paced"])
    if "full" in modes:
        out["reacquire"] = {"rate_hz": modes["full"]["stereo_rate_hz"], "latency_ms": modes["full"]["latency_ms"]}
        if "full_paced" in modes:
            out["reacquire"]["paced"] = _paced(modes["full_paced"])
    return out


def _run_modes(staged: _Staged, modes, *, processes: bool, pyramid_levels: int, pace_hz: float | None,
               overrides: dict | None = None, **kw) -> dict:
    """Each mode unpaced and, with ``pace_hz``, paced (``<mode>_paced``)."""
    out = {}
    for mode in modes:
        for name, pace in ((mode, None), (f"{mode}_paced", pace_hz)):
            if name == mode or pace:
                out[name] = _run_mode(mode, staged.truth, staged.bus, staged.images, processes=processes,
                                      pyramid_levels=pyramid_levels, pace_hz=pace, overrides=overrides,
                                      servo_pid=None if staged.servos is None else staged.servos.pid, **kw)
    return out


def run_bench(*, n_pairs: int = 300, clip: int = 60, workers: int = 2, method: str = "midpoint",
              modes=("roi", "full"), depth: int = 2, scene_dt_s: float = 1.0 / 100.0, progress: bool = True,
              rig_yaml=None, readout_s: float = 0.015, roi_margin_px: float | None = None,
              servo_process: bool = True, single_process: bool = False, processes: bool = False,
              compare: bool = True, cameras_4: bool = True, cameras_3: bool = True, pyramid_levels: int = 1,
              pace_hz: float | None = 100.0, variants: bool = False) -> dict:
    """Run the benchmark; returns the JSON-able result (see ``stereotrack bench track``).

    Three paths: "default" (the loop's defaults: detection threads in the loop's process, the
    coarse-to-fine full-frame search), "single_process" (the old path: the same threads, the
    full-resolution full-frame search), "processes" (detection in worker processes through
    shared memory, coarse-to-fine).
    single_process, processes : which path gives the headline figures (default: "default").
    compare : also run the other two paths side by side (their blocks; ``ratio``: each of the new
        paths over the old one).
    cameras_4, cameras_3 : also run the four- and three-gimbal rigs (``cameras_4``, ``cameras_3``
        blocks; the default path).
    pace_hz : also run every mode with frames pushed at this fixed rate (``<mode>_paced``; the
        headline's ``paced``); None: unpaced only.
    variants : also run the default path with each of :data:`VARIANTS` (``variants`` block).
    """
    out: dict = {"load_start": load_average(), "cpu_count": os.cpu_count(), "workers": workers, "method": method,
                 "clip_pairs": clip, "rig": "simulator-truth", "servos": "child process" if servo_process else "in process"}
    kw = dict(n_pairs=n_pairs, clip=clip, workers=workers, method=method, depth=depth, readout_s=readout_s,
              roi_margin_px=roi_margin_px, progress=progress, pace_hz=pace_hz)
    pyr = int(pyramid_levels)
    paths = {"default": {"processes": False, "pyramid_levels": pyr},  # the loop's defaults
             # the old path: a detection thread pool, the full-resolution full-frame search
             "single_process": {"processes": False, "pyramid_levels": 0, "overrides": {"detection.inline": False}},
             "processes": {"processes": True, "pyramid_levels": pyr}}  # detection in worker processes
    head = "single_process" if single_process else "processes" if processes else "default"
    out["path"] = head
    staged = _Staged(rig_yaml, clip=clip, scene_dt_s=scene_dt_s, servo_process=servo_process, progress=progress)
    try:
        out["image_size"] = list(next(iter(staged.vr.true_cameras.values())).image_size)
        out["render_s"] = staged.render_s
        out["modes"] = _run_modes(staged, modes, **paths[head], **kw)
        out.update(_headline(out["modes"]))
        if compare:
            for name, path in paths.items():
                if name != head:
                    m = _run_modes(staged, modes, **path, **kw)
                    out[name] = {"modes": m, **_headline(m)}
            old = out if head == "single_process" else out["single_process"]
            out["ratio"] = {name: _ratios(blk, old) for name, blk in (("default", out.get("default", out)),
                                                                        ("processes", out.get("processes", out)))}
        for name, ov in (VARIANTS if variants else {}).items():
            m = _run_modes(staged, modes, **paths["default"], **kw, overrides=ov)
            out.setdefault("variants", {})[name] = {"settings": ov, "modes": m, **_headline(m)}
    finally:
        staged.close()
    for n, rel, on in ((3, RIG_3, cameras_3), (4, RIG_4, cameras_4)):
        if not on:
            continue
        staged = _Staged(_rig_path(rel), clip=clip, scene_dt_s=scene_dt_s, servo_process=servo_process,
                         progress=progress)
        try:
            m = _run_modes(staged, modes, **paths[head], **kw)
            out[f"cameras_{n}"] = {"cameras": len(staged.images), "render_s": staged.render_s, "modes": m, **_headline(m)}
        finally:
            staged.close()
    out["load_end"] = load_average()
    return out


def _ratios(new: dict, old: dict) -> dict:
    """A path over the old one: rate ratio (> 1 faster) and latency ratios (< 1 better)."""
    r = {}
    if "stereo_rate_hz" in new and old.get("stereo_rate_hz"):
        r["roi_rate"] = new["stereo_rate_hz"] / old["stereo_rate_hz"]
        r["roi_latency_p99"] = new["latency_ms"]["p99"] / old["latency_ms"]["p99"]
    if "reacquire" in new and old.get("reacquire", {}).get("rate_hz"):
        r["reacquire_rate"] = new["reacquire"]["rate_hz"] / old["reacquire"]["rate_hz"]
        r["reacquire_latency_p99"] = new["reacquire"]["latency_ms"]["p99"] / old["reacquire"]["latency_ms"]["p99"]
    return {k: round(v, 3) for k, v in r.items()}


class _GcPauses:
    """The garbage collector's pauses during a run (``gc.callbacks``), per generation."""

    def __init__(self):
        self.pauses: list[tuple[int, int]] = []
        self._t0 = 0

    def _cb(self, phase, info) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
        else:
            self.pauses.append((info["generation"], time.perf_counter_ns() - self._t0))

    def start(self) -> _GcPauses:
        import gc

        gc.callbacks.append(self._cb)
        return self

    def stop(self) -> None:
        import gc

        if self._cb in gc.callbacks:
            gc.callbacks.remove(self._cb)

    def summary(self) -> dict:
        out = {}
        for gen in (0, 1, 2):
            d = [p for g, p in self.pauses if g == gen]
            out[f"gen{gen}"] = {"n": len(d), "max_ms": round(max(d) * 1e-6, 3) if d else 0.0,
                                "total_ms": round(sum(d) * 1e-6, 3)}
        return out


def _drive(sources: dict, images: dict, *, n_pairs: int, clip: int, depth: int, readout_s: float, sink: _Progress,
           pace_hz: float | None, bar) -> None:
    """Feed the clip back and forth to the sources: unpaced (``pace_hz`` None) with at most
    ``depth`` groups in flight (each push waits for the group ``depth`` back to be published:
    the loop's throughput, its latency including the wait behind the groups in flight), or
    paced: group k due at t0 + k / pace_hz whatever the loop does (a camera at its frame rate;
    a group the loop cannot take in time is dropped by the bounded queues and counted)."""
    cams = sorted(images)
    period = 2 * (clip - 1)
    t0 = time.monotonic_ns()
    for k in range(n_pairs):
        j = k % period
        idx = j if j < clip else period - j  # back and forth through the clip
        if pace_hz:
            due = t0 + int(k * 1e9 / pace_hz)
            while (left := due - time.monotonic_ns()) > 0:
                time.sleep(left * 1e-9)
            # available at its due time: a driver that wakes late is counted in the latency
            now = due
        else:
            sink.wait_for(k - depth, 2.0)  # keep at most `depth` groups in flight
            now = time.monotonic_ns()
        # a camera delivers a frame after its exposure (half the exposure + readout): the
        # encoder samples around the exposure time already exist when it arrives
        t = now - int(readout_s * 1e9)
        for c in cams:
            sources[c].push(ReplayFrame(c, k, t, images[c][idx], now))
        bar.update(1)


def _run_mode(mode: str, truth, bus, images: dict, *, n_pairs: int, clip: int, workers: int, method: str, depth: int,
              readout_s: float, roi_margin_px: float | None, progress: bool, processes: bool = True,
              pyramid_levels: int = 1, pace_hz: float | None = None, overrides: dict | None = None,
              servo_pid: int | None = None) -> dict:
    """One mode ("roi" or "full") of the benchmark: the loop on the replayed clip; its figures.
    ``pace_hz``: frames pushed on a fixed schedule at that rate (a camera) instead of as fast as
    the loop takes them."""
    import resource

    from tqdm import tqdm

    from tracker.config import TrackerConfig
    from tracker.loop import Tracker

    load0 = load_average()
    cams = sorted(images)
    sources = {c: ReplaySource(c) for c in cams}
    cfg = TrackerConfig(frame_period_s=0.01).overridden({
        "measure.method": method, "control.enabled": False, "servo.configure": False,
        "servo.torque_off_on_stop": False, "detection.use_roi": mode == "roi", "detection.workers": workers,
        # unpaced: room for the groups in flight; paced: the loop's own queue (a camera's frames)
        "detection.capture_queue": TrackerConfig().detection.capture_queue if pace_hz else depth + 1,
        "detection.processes": processes,
        "detection.pyramid_levels": pyramid_levels, **(overrides or {})})
    if roi_margin_px is not None:
        cfg.detection.roi_margin_px = float(roi_margin_px)
    progress_sink = _Progress()
    tr = Tracker(truth, sources, bus, config=cfg, sinks=[progress_sink])
    tr.start()
    time.sleep(0.3)  # encoder history fills
    t_start = time.perf_counter()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    threads0, servo0 = thread_cpu_s(), None if servo_pid is None else process_cpu_s(servo_pid)
    label = f"bench {mode}{f' paced {pace_hz:g} Hz' if pace_hz else ''} {len(cams)} cams {'processes' if processes else 'single process'}"
    bar = tqdm(total=n_pairs, desc=label, disable=not progress)
    gc_pauses = _GcPauses().start()
    _drive(sources, images, n_pairs=n_pairs, clip=clip, depth=depth, readout_s=readout_s, sink=progress_sink,
           pace_hz=pace_hz, bar=bar)
    progress_sink.wait_for(n_pairs - 1, 1.0 if pace_hz else 5.0)  # paced: some may have been dropped
    elapsed = time.perf_counter() - t_start
    gc_pauses.stop()
    bar.close()
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    threads1, servo1 = thread_cpu_s(), None if servo_pid is None else process_cpu_s(servo_pid)
    tr.stop()
    st = tr.stats()
    # CPU time per frame group holds under load where rates do not: the loop's process (with
    # the replay driver) and, on the worker path, the detection workers' own CPU time
    n = max(1, st.frames)
    cpu = {"loop_process": 1e3 * (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / n}
    w = tr.capture.procs.cpu_s() if tr.capture.procs is not None else None
    cpu["workers"] = None if w is None else 1e3 * w / n
    cpu["total"] = cpu["loop_process"] + (cpu["workers"] or 0.0)
    cpu = {k: None if v is None else round(v, 2) for k, v in cpu.items()}
    # per stage: the loop's threads by what they run, the processing thread's stages, and the
    # simulated servos' process (not the loop's cost: a real bus is a USB adapter)
    cpu["threads"] = stage_cpu_ms(threads0, threads1, n)
    cpu["process_stages"] = {k: round(v["mean"], 3) for k, v in tr.cpu_ms.summary().items()}
    cpu["servo_simulator"] = None if servo0 is None or servo1 is None else round(1e3 * (servo1 - servo0) / n, 2)
    # context switches of the loop's process per group: each thread hand-over (a wake-up, the
    # interpreter lock passed on) is one; a figure of the design that the load changes little
    switches = {"voluntary": (cpu1.ru_nvcsw - cpu0.ru_nvcsw) / n, "involuntary": (cpu1.ru_nivcsw - cpu0.ru_nivcsw) / n}
    lat = st.latency_ms
    stages = {k: {"p50": v["p50"], "p99": v["p99"]} for k, v in lat.items() if k not in ("total", "since_available")}
    res = list(tr.results)
    return {
        "cameras": len(cams),
        "path": "worker-processes" if processes else "single-process",
        "pyramid_levels": pyramid_levels,
        "input": f"paced {pace_hz:g} Hz" if pace_hz else f"unpaced ({depth} groups in flight)",
        "frames": st.frames,
        "stereo_rate_hz": st.stereo_rate_hz,
        "wall_rate_hz": st.frames / elapsed if elapsed > 0 else 0.0,
        "latency_ms": {k: lat.get("since_available", {}).get(k) for k in ("p50", "p99", "max")},
        "stages_ms": stages,
        "encoder_rate_hz": st.encoder_rate_hz,
        "cpu_ms_per_frame": cpu,
        "context_switches_per_frame": {k: round(v, 1) for k, v in switches.items()},
        "dropped": st.dropped,
        "gc": gc_pauses.summary(),
        "tip_fraction": (sum(r.tip_world_m is not None for r in res) / len(res)) if res else 0.0,
        "roi_fraction": (sum(all(v is not None for v in r.roi_px.values()) for r in res) / len(res)) if res else 0.0,
        "faults": {k: v for k, v in st.faults.items() if k in ("reacquisitions", "gated", "lost_frames", "stale_encoder",
                                                                "roi_from_commanded")},
        "load_start": load0,
        "load_end": load_average(),
    }
