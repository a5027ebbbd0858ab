"""Streaming the live tracker to rerun (viewer, gRPC server and/or ``.rrd`` file).

The loop calls :meth:`RerunPublisher.publish` once per stereo result; that only puts the result
on a bounded queue (drop-newest when full, counted) and returns at once, so the loop never
blocks on rerun. A worker thread drains the queue every ``batch_s`` and sends each
entity of the batch as *columns* (``send_columns``): one rerun call per entity per batch instead
of one ``rr.log`` per entity per frame (about 0.13 ms each, which at 100 Hz and ~30 entities would
eat a core). Camera images are decimated (every ``image_every_n``-th call of
:meth:`publish_images`), JPEG-encoded in the worker with OpenCV (which releases the GIL) and
logged with the detections drawn over them.

Recording policy: when a ``.rrd`` file and a live view are both wanted, the file has a stream of
its own (same recording id) with longer batches (``record_batch_s``: every chunk costs ~1.3 kB in
the file whatever its row count, so 0.2 s batches of ~60 entities alone would take ~1.3 GB per
hour) and its own image policy (:data:`RECORD_IMAGES`); scalars and 3D go to both at the loop's
full rate. The sinks are flushed every ``flush_s`` (a killed process leaves a recording readable
up to the last flush); a recording disk with less than ``min_free_bytes`` left stops the images
of the file (counted, logged at ``meta/log``), never the loop. The file is written without rerun's
footer by default (``record_footer``, :data:`RECORD_FOOTER`): the SDK builds that footer (a manifest
of every chunk) in memory for the life of the sink, so a recording with it grows the process by
~4 MB per minute at the tracker's rate, without bound; without it the file is the stream a killed
process leaves (readable, analyze reads it somewhat slower), and memory stays flat for a shift.

Everything goes to a dedicated :class:`rerun.RecordingStream` (never the global one), so several
publishers can coexist (tests, replays). Entity names, components and units are the schema in
``recordings/README.md``; :data:`tracker.rerun_entities.SCHEMA` lists them too. Two timelines: ``frame`` (sequence = the
stereo frame index) and ``capture_time`` (duration = the pair's monotonic capture time [ns]).
"""

from __future__ import annotations

import collections
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker.counters import ALARM_KINDS
from tracker.rerun_entities import (
    CAPTURE_TIMELINE,
    FRAME_TIMELINE,
    Batch,
    add_result,
    alarm_text,
    blueprint,
    log_static,
    log_trail_and_boom,
)
from tracker.rerun_images import Offered, log_images, match_offered_frames
from tracker.types import StereoResult
from vision.errors import InputError, StereotrackError


@dataclass(frozen=True)
class ImagePolicy:
    """Which camera images a destination gets: one in ``every_n`` frames per camera, JPEG
    ``jpeg_quality`` (1..100). Scalars and 3D entities always go at the loop's full rate."""

    every_n: int
    jpeg_quality: int

    def __post_init__(self) -> None:
        if int(self.every_n) < 1:
            raise InputError(f"image decimation must be >= 1, got {self.every_n}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise InputError(f"JPEG quality must be within 1..100, got {self.jpeg_quality}")


#: the recording's default: one image per camera per second at 30 Hz, JPEG 70. With the
#: scalars and 3D at full rate an hour on the virtual rig takes ~0.5 GB (an 8-hour shift ~4 GB,
#: measured figures in recordings/README.md); the live view keeps its own, denser policy
RECORD_IMAGES = ImagePolicy(every_n=30, jpeg_quality=70)

#: write rerun's ``.rrd`` footer? The SDK (0.46) keeps every chunk's manifest row in memory until
#: the file closes (~1.6 kB per chunk and more with many components, i.e. about the file's own
#: growth rate: rerun-io/rerun#12623), so only bounded recordings may ask for it; a recording of a
#: shift must not. ``rerun rrd optimize F.rrd -o G.rrd`` adds one afterwards.
RECORD_FOOTER = False


@dataclass
class PublisherStats:
    published: int = 0  # results accepted onto the queue
    dropped: int = 0  # results refused because the queue was full
    sent: int = 0  # results sent to rerun by the worker
    images_sent: int = 0
    images_dropped: int = 0
    batches: int = 0
    worker_s: float = 0.0  # time the worker spent sending [s]
    errors: int = 0
    flushes: int = 0
    disk_full: int = 0  # flushes that found the recording's disk (nearly) full


def viewer_available() -> tuple[bool, str]:
    """Can a rerun viewer window be spawned here? (binary on PATH or next to Python, and a display)."""
    exe = Path(sys.executable).with_name("rerun")
    import shutil

    if not (exe.exists() or shutil.which("rerun")):
        return False, "the rerun viewer binary is not installed (pip install rerun-sdk provides `rerun`)"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False, "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    return True, ""


@dataclass(frozen=True)
class _Truth:
    frame: np.ndarray
    t_ns: np.ndarray
    tip_world_m: np.ndarray
    error_mm: np.ndarray | None


@dataclass(frozen=True)
class _AlarmEvent:
    alarms: dict
    t_ns: int


@dataclass(frozen=True)
class _AlarmRow:
    frame_index: int
    t_ns: int
    alarms: dict


class _Outlet:
    """One rerun stream and what it gets: its batch period and its image policy."""

    def __init__(self, name: str, rec, batch_s: float, images: ImagePolicy) -> None:
        self.name = name
        self.rec = rec
        self.batch_s = float(batch_s)
        self.images = images
        self.pending: list = []  # (result, tip_err_mm, truth) waiting for this outlet's next batch
        self.trail: collections.deque = collections.deque()
        self.t_next = 0.0
        self.images_off = False  # the recording's disk is full


class RerunPublisher:
    """Publishes :class:`~tracker.types.StereoResult` s to rerun from a worker thread.

    Parameters
    ----------
    spawn : spawn a rerun viewer and stream to it (raises :class:`InputError` with one clear line
        when no viewer can be spawned here, e.g. no display).
    record_path : also write an ``.rrd`` file.
    connect_url : stream to an already running viewer/server at this gRPC url (e.g. the loopback
        ``rerun --serve-web`` child of :mod:`tracker.web_viewer`: the SDK's own server listens on every
        interface).
    image_every_n, jpeg_quality : the live view's images: one in N frames per camera, JPEG
        quality (also the recording's when ``record_images`` is None).
    record_images : :class:`ImagePolicy` of the ``.rrd`` file (e.g. :data:`RECORD_IMAGES`).
    record_batch_s : batch period of the file (module docstring).
    record_footer : write rerun's footer into the file (:data:`RECORD_FOOTER`; memory grows with
        the recording's length while it is open: bounded recordings only).
    flush_s : flush the sinks this often [s] (0: only at close).
    min_free_bytes : below this free space on the recording's disk the file gets no more images.
    max_queue : capacity of the result queue; a full queue drops the new result (counted).
    batch_s : the live view's batch period (its lag). Each entity costs ~0.3 ms per batch
        whatever its row count, so with ~40 entities a 0.2 s batch keeps the worker near 6 % of
        a core at any frame rate.
    trail_s : length of the tip trail [s].
    recording_id : rerun recording id (default: a random one); it becomes the catalog segment id.
    match_tolerance_ns : an offered frame is logged with the result whose capture time is within
        this of its exposure time (half a frame period at 30 Hz is ~17 ms).
    """

    def __init__(
        self,
        *,
        spawn: bool = False,
        record_path: str | Path | None = None,
        connect_url: str | None = None,
        application_id: str = "stereotrack",
        recording_id: str | None = None,
        image_every_n: int = 10,
        max_queue: int = 256,
        batch_s: float = 0.2,
        trail_s: float = 5.0,
        jpeg_quality: int = 75,
        match_tolerance_ns: int = 20_000_000,
        record_images: ImagePolicy | None = None,
        record_batch_s: float = 2.0,
        flush_s: float = 2.0,
        min_free_bytes: int = 64 * 2**20,
        record_footer: bool = RECORD_FOOTER,
    ) -> None:
        if image_every_n < 1:
            raise InputError(f"image_every_n must be >= 1, got {image_every_n}")
        if max_queue < 1:
            raise InputError(f"max_queue must be >= 1, got {max_queue}")
        if spawn:
            ok, why = viewer_available()
            if not ok:
                raise InputError(f"cannot spawn a rerun viewer: {why}; use --web (a browser) or record the stream instead")
        self.spawn = bool(spawn)
        self.record_path = Path(record_path) if record_path is not None else None
        self.connect_url = connect_url
        self.application_id = application_id
        self.recording_id = recording_id
        self.image_every_n = int(image_every_n)
        self.live_images = ImagePolicy(int(image_every_n), int(jpeg_quality))
        self.record_images = record_images or self.live_images
        self.record_batch_s = float(record_batch_s)
        self.record_footer = bool(record_footer)
        self.flush_s = float(flush_s)
        self.min_free_bytes = int(min_free_bytes)
        self.batch_s = float(batch_s)
        self.trail_s = float(trail_s)
        self.jpeg_quality = int(jpeg_quality)
        self.match_tolerance_ns = int(match_tolerance_ns)
        self.stats = PublisherStats()
        self.url: str | None = None
        # results: a deque the worker polls every batch_s. A queue.Queue would wake the waiting
        # worker on every put (a futex syscall, ~50 µs on the loop's thread); append is ~0.1 µs.
        self._results: collections.deque = collections.deque()
        self.max_queue = int(max_queue)
        self._wake = threading.Event()
        self._stopping = False
        self._images: queue.Queue = queue.Queue(maxsize=4)
        self._image_calls = 0
        self._frames: queue.Queue = queue.Queue(maxsize=8)  # offered camera frames (decimated)
        self._frame_calls: dict[str, int] = {}
        self._pending_frames: list = []
        self._recent: collections.deque = collections.deque(maxlen=64)  # (frame, t_ns, detections, roi)
        self._last_index: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._outlets: list[_Outlet] = []
        self._alarms_up: set[str] = set()
        self._rec = None
        self._sync = False
        self._closed = False
        self._pause = threading.Event()  # tests: stall the worker
        self._pause.set()
        self._log_lock = threading.Lock()
        self._T_world_crane: np.ndarray | None = None
        self.enabled = bool(spawn or record_path is not None or connect_url)

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> RerunPublisher:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _live_sinks(self, rr, rec) -> list:
        sinks = []
        if self.spawn:
            rr.spawn(connect=False, recording=rec)
            sinks.append(rr.GrpcSink())
        if self.connect_url:
            sinks.append(rr.GrpcSink(self.connect_url))
            self.url = self.connect_url
        return sinks

    def start(self, rig=None, *, recording_name: str | None = None, rig_yaml: str | None = None,
              worker: bool = True) -> None:
        """Open the sinks, log the static scene of ``rig`` (a :class:`hardware.rig.Rig`, or None)
        and the blueprint, and start the worker thread (``worker=False``: no thread; the caller
        writes with :meth:`write_now`)."""
        if self._thread is not None or self._outlets:
            raise StereotrackError("RerunPublisher.start() called twice")
        if not self.enabled:
            return
        import rerun as rr

        def stream(sinks):
            rec = rr.RecordingStream(self.application_id, recording_id=self.recording_id)
            self.recording_id = rec.get_recording_id()
            # no time-based log clock: the two timelines of the schema are the only indexes
            rec.set_log_time_enabled(False)
            rec.set_log_tick_enabled(False)
            if callable(sinks):
                sinks = sinks(rec)
            rec.set_sinks(*sinks)
            rec.send_blueprint(blueprint(rig), make_active=True, make_default=True)
            if recording_name:
                rec.send_recording_name(recording_name)
            log_static(rec, rig, rig_yaml)
            return rec

        if self.record_path is not None:
            self.record_path.parent.mkdir(parents=True, exist_ok=True)
            self._outlets.append(_Outlet("file", stream([rr.FileSink(str(self.record_path), write_footer=self.record_footer)]), self.record_batch_s,
                                         self.record_images))
        if self.spawn or self.connect_url:
            self._outlets.append(_Outlet("live", stream(lambda rec: self._live_sinks(rr, rec)), self.batch_s,
                                         self.live_images))
        self._rec = self._outlets[0].rec
        self._T_world_crane = None if rig is None or rig.T_world_crane is None else np.asarray(rig.T_world_crane, float)
        if not worker:
            self._sync = True
            return
        self._thread = threading.Thread(target=self._worker, name="rerun-publisher", daemon=True)
        self._thread.start()

    def write_now(self, results, images=()) -> None:
        """Send ``results`` (StereoResults, one batch) and ``images`` ((frame_index, t_ns,
        {camera: image}, detections, rois) each, already decimated) from the caller's thread:
        for writers faster than real time (synthetic recordings). Needs ``start(worker=False)``."""
        if not self._sync or self._closed:
            raise StereotrackError("write_now() needs start(worker=False)")
        items = [(r, None, None) for r in results]
        if items:
            self._last_index = (int(items[-1][0].frame_index), int(items[-1][0].t_ns))
            for o in self._outlets:
                self._send_results(o, items)
            self.stats.published += len(items)
        for f, t, frames, dets, rois in images:
            self._log_images(int(f), int(t), frames, dets or {}, rois or {}, tuple(range(len(self._outlets))))

    def close(self, timeout_s: float = 5.0) -> None:
        """Send everything queued (within ``timeout_s``), flush and close the sinks, so the
        recording is complete and readable. Safe to call twice and from a SIGINT handler's
        ``finally``."""
        if self._closed:
            return
        self._closed = True
        if not self._outlets:
            return
        deadline = time.monotonic() + timeout_s
        if self._thread is not None:
            self._pause.set()
            self._stopping = True
            self._wake.set()
            self._thread.join(max(0.1, deadline - time.monotonic()))
            if self._thread.is_alive():  # out of time: what is still queued is lost, say how much
                self.stats.dropped += len(self._results)
        for o in self._outlets:
            try:
                o.rec.flush(timeout_sec=max(0.5, deadline - time.monotonic()))
            finally:
                o.rec.disconnect()

    # ------------------------------------------------------------------ hot path
    def publish(self, result: StereoResult, *, tip_error_mm: float | None = None,
                truth_tip_world_m: np.ndarray | None = None) -> bool:
        """Queue one result; never blocks. Returns False when it was dropped (queue full, or
        the publisher is closed/disabled). ``tip_error_mm``/``truth_tip_world_m`` only when the
        caller knows the truth (virtual rig scoring)."""
        if self._thread is None or self._closed:
            return False
        self._last_index = (int(result.frame_index), int(result.t_ns))
        if len(self._results) >= self.max_queue:
            self.stats.dropped += 1
            return False
        self._results.append((result, tip_error_mm, truth_tip_world_m))  # atomic under the GIL
        self.stats.published += 1
        return True

    def publish_alarms(self, alarms: dict, t_ns: int) -> bool:
        """The alarms changed while no result came (e.g. a camera stalled): log them at the last
        result's frame and ``t_ns`` (alarm scalars and a ``meta/log`` event)."""
        if self._thread is None or self._closed:
            return False
        self._results.append(_AlarmEvent(dict(alarms), int(t_ns)))
        return True

    def publish_truth(self, frame_index, t_ns, truth_tip_world_m, tip_error_mm=None) -> bool:
        """Add the simulator's truth to the recording after a run (scoring, not estimation):
        ``world/tip_truth`` and ``timeseries/tip_error_mm`` on the same two timelines.

        Parameters
        ----------
        frame_index, t_ns : (N,) the results' frame numbers and capture times.
        truth_tip_world_m : (N, 3) true tip positions [m].
        tip_error_mm : (N,) |measured - truth| [mm], NaN where there was no measurement.

        Queued behind the results (not subject to ``max_queue``); call before :meth:`close`.
        """
        if self._thread is None or self._closed:
            return False
        f = np.asarray(frame_index, dtype=np.int64).ravel()
        t = np.asarray(t_ns, dtype=np.int64).ravel()
        p = np.asarray(truth_tip_world_m, dtype=float).reshape(-1, 3)
        if not len(f) == len(t) == len(p):
            raise InputError(f"publish_truth: frame_index, t_ns and truth_tip_world_m differ in length "
                             f"({len(f)}, {len(t)}, {len(p)})")
        e = None if tip_error_mm is None else np.asarray(tip_error_mm, dtype=float).ravel()
        self._results.append(_Truth(f, t, p, e))
        return True

    def publish_images(self, frames: dict, detections: dict | None = None, *, frame_index: int | None = None,
                       t_ns: int | None = None, roi_px: dict | None = None) -> bool:
        """Offer camera images (decimated per outlet: one call in ``every_n`` is kept).

        ``frames``: camera name -> uint8 image or an object with ``.image`` (a
        :class:`hardware.cameras.Frame`); ``detections``: camera name -> (ids, corners_px) or a
        :class:`vision.markers.MarkerDetection`. The time is ``frame_index``/``t_ns`` or, if not
        given, the last published result's. Returns True when the images were queued.
        Encoding happens in the worker; this only keeps references (frames must not be mutated).
        """
        if self._thread is None or self._closed:
            return False
        self._image_calls += 1
        dest = self._destination(self._image_calls - 1)
        if dest is None:
            return False
        if frame_index is None or t_ns is None:
            if self._last_index is None:
                return False
            frame_index, t_ns = self._last_index
        try:
            self._images.put_nowait((int(frame_index), int(t_ns), dict(frames), dict(detections or {}), dict(roi_px or {}),
                                     dest))
        except queue.Full:
            self.stats.images_dropped += 1
            return False
        return True

    def offer_frame(self, frame) -> bool:
        """Offer one camera frame (a :class:`hardware.cameras.Frame`: ``camera``,
        ``t_exposure_ns``, ``image``) as it is read; never blocks. Each outlet keeps one in its
        ``every_n`` per camera; the worker logs it at the stereo result whose capture time is
        nearest its exposure (within ``match_tolerance_ns``), with that result's detections and
        ROI drawn. :class:`ImageTap` calls this for every frame a source delivers."""
        if self._thread is None or self._closed:
            return False
        cam = frame.camera
        n = self._frame_calls.get(cam, 0)
        self._frame_calls[cam] = n + 1
        dest = self._destination(n)
        if dest is None:
            return False
        try:
            self._frames.put_nowait(Offered(frame, dest))
        except queue.Full:
            self.stats.images_dropped += 1
            return False
        return True

    def _destination(self, n: int) -> tuple[int, ...] | None:
        """The outlets (indices) that take the ``n``-th image of a camera (None: none)."""
        dest = tuple(i for i, o in enumerate(self._outlets) if not o.images_off and n % o.images.every_n == 0)
        return dest or None

    def log_text(self, text: str, level: str = "INFO", *, frame_index: int | None = None, t_ns: int | None = None) -> None:
        """An event line at ``meta/log`` (rare events only: it is logged from the caller's thread)."""
        if not self._outlets or self._closed:
            return
        import rerun as rr

        fi, t = (frame_index, t_ns) if frame_index is not None else (self._last_index or (0, 0))
        with self._lock():
            for o in self._outlets:
                o.rec.set_time(FRAME_TIMELINE, sequence=int(fi))
                o.rec.set_time(CAPTURE_TIMELINE, duration=np.timedelta64(int(t), "ns"))
                o.rec.log("meta/log", rr.TextLog(text, level=level))

    @property
    def recording(self):
        """The recording's :class:`rerun.RecordingStream` (the file's, else the live view's; None
        before :meth:`start`), for the few extra entities a caller adds itself (e.g. experiment
        metadata, ``experiments.entities``). rerun streams are thread-safe; set the time on your
        own thread or use ``send_columns``."""
        return self._rec

    def _lock(self) -> threading.Lock:
        return self._log_lock

    # ------------------------------------------------------------------ worker
    def pause_worker(self, paused: bool = True) -> None:
        """Stall (or resume) the worker: for tests of the non-blocking hot path."""
        if paused:
            self._pause.clear()
        else:
            self._pause.set()

    def _flush(self) -> None:
        """Flush the sinks (what a killed process leaves readable) and check the recording's disk."""
        for o in self._outlets:
            o.rec.flush(timeout_sec=max(1.0, self.flush_s))
        self.stats.flushes += 1
        if self.record_path is None:
            return
        try:
            st = os.statvfs(self.record_path.parent)
        except OSError:
            return
        free = st.f_bavail * st.f_frsize
        if free >= self.min_free_bytes:
            return
        self.stats.disk_full += 1
        o = self._outlets[0]
        if not o.images_off:
            o.images_off = True
            msg = f"recording disk nearly full ({free / 2**20:.1f} MB left): images are no longer recorded"
            print(f"stereotrack: rerun publisher: {msg}", file=sys.stderr)
            self.log_text(msg, "WARN")

    def _worker(self) -> None:
        t_flush = time.monotonic() + self.flush_s
        period = min(self.batch_s, *(o.batch_s for o in self._outlets))  # images are taken every batch_s
        while True:
            self._wake.wait(period)  # close() wakes it at once
            self._wake.clear()
            if not self._pause.is_set():
                self._pause.wait()
                continue
            stop = self._stopping
            t0 = time.perf_counter()
            try:
                self._drain(stop)
            except Exception as exc:  # a rerun hiccup must not kill the stream
                self.stats.errors += 1
                if self.stats.errors <= 3:  # say it, but do not flood the terminal
                    print(f"stereotrack: rerun publisher: {type(exc).__name__}: {exc}", file=sys.stderr)
            if self.flush_s > 0 and time.monotonic() >= t_flush and not stop:
                t_flush = time.monotonic() + self.flush_s
                try:
                    self._flush()
                except Exception as exc:
                    self.stats.errors += 1
                    if self.stats.errors <= 3:
                        print(f"stereotrack: rerun publisher: flush: {type(exc).__name__}: {exc}", file=sys.stderr)
            self.stats.worker_s += time.perf_counter() - t0
            if stop and not self._results:
                return
            if len(self._results) > 4096:
                self._wake.set()  # more than one batch waiting: no pause

    def _drain(self, stop: bool) -> None:
        """One worker cycle: take the queued results, send each outlet's batch when it is due,
        then the images."""
        items = []
        while self._results and len(items) < 4096:
            items.append(self._results.popleft())
        truths = [it for it in items if isinstance(it, _Truth)]
        events = [it for it in items if isinstance(it, _AlarmEvent)]
        items = [it for it in items if isinstance(it, tuple)]
        for r, _, _ in items:
            self._recent.append((int(r.frame_index), int(r.t_ns), r.detections, r.roi_px))
            self._log_alarm_changes(r)
        now = time.monotonic()
        for o in self._outlets:
            o.pending.extend(items)
            if o.pending and (stop or now >= o.t_next or len(o.pending) >= 4096):
                batch, o.pending = o.pending, []
                o.t_next = now + o.batch_s
                self._send_results(o, batch)
        for tr in truths:
            self._send_truth(tr)
        for ev in events:
            self._send_alarm_event(ev)
        self._send_images()
        self._send_offered_frames(final=stop)

    def _log_alarm_changes(self, r) -> None:
        """An event at ``meta/log`` when an alarm goes up or clears (the scalars are per frame)."""
        alarms = getattr(r, "alarms", None) or {}
        up, prev = set(alarms), self._alarms_up
        if up == prev:
            return
        self._alarms_up = up
        if up - prev:
            self.log_text(f"ALARM {alarm_text({k: alarms[k] for k in up - prev})}", "WARN",
                          frame_index=int(r.frame_index), t_ns=int(r.t_ns))
        if prev - up:
            self.log_text(f"cleared: {', '.join(sorted(prev - up))}", "INFO", frame_index=int(r.frame_index),
                          t_ns=int(r.t_ns))

    def _send_results(self, o: _Outlet, items) -> None:
        b = Batch()
        last_boom = None
        for r, tip_err_mm, truth in items:
            trail = add_result(b, r, tip_err_mm, truth, self.stats.dropped)
            if trail is not None:
                o.trail.append(trail)
            if r.boom:
                last_boom = (int(r.frame_index), int(r.t_ns), r)
        b.send(o.rec)
        f_last, t_last = int(items[-1][0].frame_index), int(items[-1][0].t_ns)
        with self._lock():
            while o.trail and o.trail[0][0] < t_last - int(self.trail_s * 1e9):
                o.trail.popleft()
            log_trail_and_boom(o.rec, f_last, t_last, o.trail, last_boom, self._T_world_crane)
        if o is self._outlets[0]:
            self.stats.sent += len(items)
            self.stats.batches += 1

    def _send_alarm_event(self, ev: _AlarmEvent) -> None:
        """Alarm scalars between results: on the capture_time timeline only (a row at an
        existing frame number would merge with that frame's in a frame-indexed query)."""
        import rerun as rr

        f = self._last_index[0] if self._last_index else 0
        self._log_alarm_changes(_AlarmRow(f, ev.t_ns, ev.alarms))
        idx = [rr.TimeColumn(CAPTURE_TIMELINE, duration=np.array([ev.t_ns], dtype="timedelta64[ns]"))]
        for o in self._outlets:
            for kind in ALARM_KINDS:
                o.rec.send_columns(f"timeseries/alarm/{kind}", indexes=idx,
                                   columns=rr.Scalars.columns(scalars=[1.0 if kind in ev.alarms else 0.0]))

    def _send_truth(self, tr: _Truth) -> None:
        for o in self._outlets:
            if o.pending:  # the results before their truth
                batch, o.pending = o.pending, []
                self._send_results(o, batch)
            b = Batch()
            for i in range(len(tr.frame)):
                f, t = int(tr.frame[i]), int(tr.t_ns[i])
                b.point("world/tip_truth", f, t, tr.tip_world_m[i])
                if tr.error_mm is not None:
                    b.scalar("timeseries/tip_error_mm", f, t, tr.error_mm[i])
            b.send(o.rec)

    def _send_offered_frames(self, final: bool) -> None:
        """Log offered frames that match a recent result by time; drop those too old to match."""
        while True:
            try:
                self._pending_frames.append(self._frames.get_nowait())
            except queue.Empty:
                break
        if not self._pending_frames:
            return
        matched, keep = match_offered_frames(self._pending_frames, self._recent, self.match_tolerance_ns, final)
        for fr, (f, t, dets, rois) in matched:
            cam = fr.camera
            self._log_images(f, t, {cam: fr.image}, {cam: dets[cam]} if cam in (dets or {}) else {},
                             {cam: rois[cam]} if cam in (rois or {}) else {}, fr.dest)
        self._pending_frames = keep[-16:]

    def _send_images(self) -> None:
        while True:
            try:
                f, t, frames, dets, rois, dest = self._images.get_nowait()
            except queue.Empty:
                return
            self._log_images(f, t, frames, dets, rois, dest)

    def _log_images(self, f: int, t: int, frames: dict, dets: dict, rois: dict, dest: tuple[int, ...]) -> None:
        sent = False
        for i in dest:
            o = self._outlets[i]
            if o.images_off:
                continue
            with self._lock():
                log_images(o.rec, f, t, frames, dets, rois, jpeg_quality=o.images.jpeg_quality)
            sent = True
        if sent:
            self.stats.images_sent += 1
