"""Per-camera capture and marker detection of the loop.

One capture thread per camera reads frames, asks for the region of interest the filter predicts
(``roi_for``), submits the detection to a small thread pool (OpenCV releases the GIL: the two
cameras' detections run in parallel) and queues the job for the processing thread; each
camera's queue is bounded (the oldest job is dropped and counted).

A detection looks inside the ROI first, with one adaptive-threshold window; if no board marker
is found there, with OpenCV's full threshold sweep; if still none, in the whole frame (the board
is not where the filter predicted: re-acquisition). The full-frame search runs coarse to fine:
board markers are first looked for in the frame reduced by ``2**pyramid_levels`` (a 1626x1236
frame: ~4 ms instead of ~55 ms for OpenCV's threshold sweep at full resolution), then detected at
full resolution only in the box around them; a reduced frame without any board marker gets the
whole full-resolution search (a board too small for the reduced image is still found).

The detections run in a thread pool (default), in the capture thread itself (``inline``: one
hand-over less per frame), or in one worker process per camera (``processes``,
:mod:`tracker.workers`, frames through shared memory; not with a custom detector).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from tracker.counters import Faults, ms

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Detected:
    """The markers one camera saw in one frame, and what it took."""

    ids: np.ndarray
    corners_px: np.ndarray
    roi: tuple[int, int, int, int] | None
    roi_ms: float
    full_ms: float  # 0 when the full frame was not searched
    reacquired: bool

    @classmethod
    def nothing(cls) -> Detected:
        return cls(np.zeros(0, np.int64), np.zeros((0, 4, 2)), None, 0.0, 0.0, False)


@dataclass
class Job:
    """A frame in flight: its detection future and timing (FramePairer needs camera, t_exposure_ns)."""

    camera: str
    t_exposure_ns: int
    seq: int
    image: np.ndarray
    t_available_ns: int
    future: Future


class MarkerDetection:
    """Board-marker detection with one detector per thread (OpenCV detectors are not shared).

    Parameters
    ----------
    dictionary : the ArUco dictionary name of the board.
    board_ids : the board's marker ids (a detection without any of them is "not found").
    detector_factory : ``f(dictionary) -> detector`` with ``detect(image, roi)``; default
        :class:`vision.markers.MarkerDetector` (custom detectors get no threshold tuning and no
        pyramid search).
    pyramid_levels : halvings of the frame for the first pass of a full-frame search (module
        docstring); 0: none.
    """

    def __init__(self, dictionary: str, board_ids, detector_factory=None, *, pyramid_levels: int = 0) -> None:
        self.dictionary = dictionary
        self.board_ids = frozenset(int(i) for i in board_ids)  # np.isin is ~20 us per call
        self._factory = detector_factory
        self.pyramid_levels = int(pyramid_levels) if detector_factory is None else 0
        self._local = threading.local()

    def sees_board(self, ids) -> bool:
        return not self.board_ids.isdisjoint(np.asarray(ids).tolist())

    def detector(self, window_px: int | str | None = None):
        """This thread's detector; ``window_px``: one adaptive-threshold window (ROI detection);
        "coarse": the pyramid's first pass (no corner refinement: only the box is used)."""
        dets = getattr(self._local, "detectors", None)
        if dets is None:
            dets = self._local.detectors = {}
        det = dets.get(window_px)
        if det is None:
            if self._factory is None:
                from vision.markers import MarkerDetector

                if window_px == "coarse":
                    det = MarkerDetector(self.dictionary, refine="none")
                else:
                    tuning = {} if window_px is None else {"adaptiveThreshWinSizeMin": window_px,
                                                            "adaptiveThreshWinSizeMax": window_px}
                    det = MarkerDetector(self.dictionary, **tuning)
            elif window_px is None:
                det = self._factory(self.dictionary)
            else:
                det = self.detector(None)  # a custom detector: no tuning
            dets[window_px] = det
        return det

    def _in_roi(self, image: np.ndarray, roi, window_px: int | None):
        """Detect inside ``roi``: one threshold window first, the full sweep if that sees no board."""
        if window_px is not None:
            found = self.detector(window_px).detect(image, roi)
            if self.sees_board(found.ids):
                return found
        return self.detector().detect(image, roi)

    def candidate_roi(self, image: np.ndarray, margin_px: float = 16.0) -> tuple[int, int, int, int] | None:
        """The full-resolution box (x, y, w, h) around the board markers found in the frame
        reduced ``pyramid_levels`` times by 2, grown by a quarter of a marker side and
        ``margin_px``; None when the reduced frame shows no board marker."""
        import cv2

        from vision.markers import _gray

        small = _gray(image)
        for _ in range(self.pyramid_levels):
            small = cv2.pyrDown(small)
        found = self.detector("coarse").detect(small, None)
        on = [k for k, i in enumerate(np.asarray(found.ids).tolist()) if i in self.board_ids]
        if not on:
            return None
        scale = 2.0 ** self.pyramid_levels
        pts = (np.asarray(found.corners_px, float)[on] + 0.5) * scale - 0.5
        side = np.linalg.norm(pts - np.roll(pts, 1, axis=1), axis=2).max()
        lo = pts.reshape(-1, 2).min(0) - (0.25 * side + margin_px + scale)
        hi = pts.reshape(-1, 2).max(0) + (0.25 * side + margin_px + scale)
        return int(lo[0]), int(lo[1]), int(math.ceil(hi[0] - lo[0])), int(math.ceil(hi[1] - lo[1]))

    def search_full(self, image: np.ndarray, window_px: int | None = None):
        """The whole frame, coarse to fine (module docstring)."""
        if self.pyramid_levels > 0:
            box = self.candidate_roi(image)
            if box is not None:
                found = self._in_roi(image, box, window_px)
                if self.sees_board(found.ids):
                    return found
        return self.detector().detect(image, None)

    def detect(self, image: np.ndarray, roi, window_px: int | None = None) -> Detected:
        t0 = time.perf_counter_ns()
        if roi is not None:
            found = self._in_roi(image, roi, window_px)
        else:
            found = self.search_full(image, window_px)
        t1 = time.perf_counter_ns()
        roi_ms = ms(t0, t1) if roi is not None else 0.0
        full_ms = 0.0 if roi is not None else ms(t0, t1)
        reacquired = False
        if roi is not None and not self.sees_board(found.ids):
            # the board is not where the filter predicted: search the whole frame now
            found = self.search_full(image, window_px)
            full_ms = ms(t1, time.perf_counter_ns())
            reacquired = True
        return Detected(np.asarray(found.ids, np.int64), np.asarray(found.corners_px, float), roi, roi_ms, full_ms,
                        reacquired)


class Capture:
    """The capture threads' side: frames -> detection jobs in per-camera bounded queues, taken
    in arrival order by the processing thread (:meth:`next_job`).

    Parameters
    ----------
    sources : {camera: FrameSource}.
    detection : the :class:`MarkerDetection`.
    config : :class:`tracker.config.DetectionConfig`.
    roi_for : ``f(camera, t_exposure_ns) -> roi or None`` (the filter's prediction).
    faults : the loop's fault counters.
    clock : the monotonic clock [ns].
    """

    def __init__(self, sources: dict, detection: MarkerDetection, config, roi_for: Callable, faults: Faults,
                 clock) -> None:
        self.sources = sources
        self.detection = detection
        self.config = config
        self.roi_for = roi_for
        self.faults = faults
        self.clock = clock
        self.pool: ThreadPoolExecutor | None = None
        self.procs = None  # tracker.workers.DetectionProcesses when detecting in worker processes
        self._jobs = {c: deque() for c in sources}
        self._cv = threading.Condition()
        self._arrivals: deque[str] = deque()  # camera of each queued job, in arrival order
        self._dropped = {c: 0 for c in sources}
        #: {camera: stamp minus true mid-exposure [ns]} (the rig file's camera_time_offsets)
        self.stamp_offset_ns: dict[str, int] = {}
        #: frames of the cameras within this of each other are one group: one admission decision
        #: for all of them (:meth:`admit`; the loop sets the pairer's tolerance; None: per camera)
        self.group_tolerance_ns: int | None = None
        self._decisions: deque[tuple[int, bool]] = deque(maxlen=8 * max(1, len(sources)))

    def exposure_ns(self, cam: str, frame) -> int:
        """The frame's true mid-exposure time [ns]: its stamp less the camera's calibrated offset
        (pairing, encoder interpolation and the results all use this time)."""
        return int(frame.t_exposure_ns) - self.stamp_offset_ns.get(cam, 0)

    @property
    def uses_processes(self) -> bool:
        return bool(getattr(self.config, "processes", False)) and self.detection._factory is None

    def start(self) -> None:
        if self.uses_processes:
            from tracker.workers import DetectionProcesses

            self.procs = DetectionProcesses(list(self.sources), self.detection.dictionary, sorted(self.detection.board_ids),
                                            slots=max(2, int(self.config.ring_slots)),
                                            opencv_threads=self.config.opencv_threads,
                                            pyramid_levels=self.detection.pyramid_levels).start()
        elif not getattr(self.config, "inline", False):
            self.pool = ThreadPoolExecutor(max_workers=max(1, self.config.workers), thread_name_prefix="detect")

    def _submit(self, cam: str, image: np.ndarray, roi) -> Future | None:
        window = self.config.roi_threshold_window_px
        if self.procs is None and self.pool is None:  # inline: detect here, in the capture thread
            fut: Future = Future()
            try:
                fut.set_result(self.detection.detect(image, roi, window))
            except Exception as exc:  # as a pool would: the pair degrades
                fut.set_exception(exc)
            return fut
        if self.procs is None:
            return self.pool.submit(self.detection.detect, image, roi, window)
        from tracker.workers import RingFull

        try:
            return self.procs.submit(cam, image, roi, window)
        except RingFull:
            return None

    def wake(self) -> None:
        """Wake the processing thread waiting in :meth:`next_job` (at stop)."""
        with self._cv:
            self._cv.notify_all()

    def shutdown(self) -> None:
        """End the detection pool (after the capture threads have ended)."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        if self.procs is not None:
            self.procs.close()

    def dropped(self) -> dict[str, int]:
        """{camera: jobs dropped from its full queue}."""
        with self._cv:
            return dict(self._dropped)

    def admit(self, cam: str, t_exposure_ns: int) -> bool:
        """Whether a new frame of ``cam`` gets its ROI and detection: not while ``capture_queue``
        of its jobs already wait for the processing thread. Such a frame is dropped (and counted)
        before any work: dropping the oldest waiting job instead throws away a detection already
        paid for under the interpreter lock, and at a camera's fixed rate that waste made a loop
        that fell behind fall further behind (experiments/README.md "Hot path"). The first camera
        of a group decides for all its frames (within ``group_tolerance_ns``), so that a group is
        dropped or kept whole and no partner is left unpaired."""
        tol = self.group_tolerance_ns
        with self._cv:
            keep = None
            if tol:
                keep = next((k for t, k in self._decisions if abs(t - t_exposure_ns) <= tol), None)
            if keep is None:
                keep = len(self._jobs[cam]) < self.config.capture_queue
                self._decisions.append((t_exposure_ns, keep))
            if not keep:
                self._dropped[cam] += 1
            return keep

    def run(self, cam: str, stop: threading.Event) -> None:
        """The capture thread of ``cam``."""
        src = self.sources[cam]
        while not stop.is_set():
            frame = src.read(0.2)
            if frame is None:
                if src.stopped:
                    if stop.wait(0.1):
                        return
                    continue
                self.faults.add("camera_timeouts")
                continue
            # a source that stamps the frame's arrival (``t_available_ns``, e.g. its driver's
            # callback) keeps the latency honest when this thread wakes late on a loaded machine
            t_avail = getattr(frame, "t_available_ns", None) or self.clock()
            t_exp = self.exposure_ns(cam, frame)
            if not self.admit(cam, t_exp):
                continue
            roi = self.roi_for(cam, t_exp)
            fut = self._submit(cam, frame.image, roi)
            if fut is None:  # the camera's worker is a whole ring behind: drop the frame
                with self._cv:
                    self._dropped[cam] += 1
                continue
            job = Job(cam, t_exp, int(frame.seq), frame.image, t_avail, fut)
            with self._cv:
                q = self._jobs[cam]
                q.append(job)
                self._arrivals.append(cam)
                while len(q) > self.config.capture_queue:
                    old = q.popleft()
                    self._arrivals.remove(cam)
                    old.future.cancel()
                    self._dropped[cam] += 1
                self._cv.notify()

    def next_job(self, timeout_s: float) -> Job | None:
        with self._cv:
            if not self._arrivals:
                self._cv.wait(timeout_s)
            if not self._arrivals:
                return None
            cam = self._arrivals.popleft()
            return self._jobs[cam].popleft()


def wait_detections(jobs: dict[str, Job], timeout_s: float = 2.0) -> dict[str, Detected]:
    """Each job's detection; a cancelled or failed one counts as nothing seen (the pair degrades)."""
    dets = {}
    for c, j in jobs.items():
        try:
            dets[c] = j.future.result(timeout=timeout_s)
        except Exception as exc:
            log.debug("detection failed for %s: %s", c, exc)
            dets[c] = Detected.nothing()
    return dets
