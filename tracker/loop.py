"""The live tracking loop: the small piece that wires the parts together.

Threads (all daemon, all ended by :meth:`Tracker.stop`)::

    capture-<cam> (xN)   FrameSource.read -> ROI from the filter's prediction and the camera pose
                          at the exposure (tracker.roi) -> submit detection -> per-camera bounded
                          job queue (tracker.detection)
    detect               a thread pool (default): marker detection inside the ROI, else coarse
                          to fine in the full frame; or in the capture thread (detection.inline),
                          or a process per camera fed through shared memory (detection.processes,
                          tracker.workers)
    servo                sync read of every encoder at a steady rate -> EncoderHistory per gimbal
                          (through the backlash model, tracker.play); sync write of the latest
                          goals, every cycle                                  (tracker.servo_io)
    process              group the N cameras' jobs by exposure time -> measurements of the group
                          (tracker.measure, a pure function) -> Kalman -> boom -> gimbal control
                          and search (tracker.acquisition) -> publish to the sinks

The loop reads only pixels, timestamps, encoder ticks and the rig file; never simulator truth.
Settings: :class:`tracker.config.TrackerConfig`, one section per part.

Faults degrade, never crash: a servo that stops answering leaves a gap in its encoder history
(frames inside the gap get no pose and no triangulation; the filter bridges; its goals are held);
frames a camera drops are counted and the pairer skips their partners; an occluded board makes
the filter predict, the gimbals follow the prediction, and the full-frame search re-acquires.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import replace

import numpy as np

from hardware.rig import CraneArm
from tracker.acquisition import Acquisition, default_gains
from tracker.board import BoardModel, board_model_from_rig
from tracker.config import TrackerConfig
from tracker.counters import AlarmMonitor, Faults, Latencies, ms
from tracker.detection import Capture, Detected, Job, MarkerDetection, wait_detections
from tracker.estimation import boom_configuration
from tracker.kalman import TipTrack
from tracker.measure import PairInput, PairMeasurement, measure_pair, rig_for_models, stereo_result
from tracker.play import PlayModel
from tracker.roi import RoiPredictor, profile_limits
from tracker.servo_io import ServoIO
from tracker.sync import EncoderHistory, FramePairer, group_tolerance_ns, stamp_offsets_ns
from tracker.types import StereoResult, TrackerStats

log = logging.getLogger(__name__)


class Tracker:
    """The real-time loop on a rig (the virtual one or real hardware).

    Parameters
    ----------
    rig : :class:`hardware.rig.Rig` (cameras, gimbals, boards, T_world_crane).
    cameras : {camera name: FrameSource}; names as in ``rig.cameras`` (one per gimbal, two or more).
    bus : an open DYNAMIXEL bus (:class:`hardware.dynamixel.DynamixelBus` interface), or None
        to run without servos (then feed :attr:`history` yourself, e.g. in a replay).
    board : the tip board (:class:`tracker.board.BoardModel`); default from
        ``rig.boards["tip_board"]``.
    config : :class:`tracker.config.TrackerConfig`.
    sinks : objects with ``publish(StereoResult)`` (must not block: e.g. the rerun publisher).
    arm : the crane arm model for the boom angle (default: the rig file's ``crane_arm``; none:
        the boom angle is not reported).
    clock : the monotonic clock [ns].
    detector_factory : ``f(dictionary) -> detector`` with ``detect(image, roi)``; one is made per
        detection thread. Default :class:`vision.markers.MarkerDetector`.
    """

    def __init__(self, rig, cameras: dict, bus=None, *, board: BoardModel | None = None,
                 config: TrackerConfig | None = None, sinks=(), arm: CraneArm | None = None,
                 clock=time.monotonic_ns, detector_factory=None):
        self.config = cfg = config or TrackerConfig()
        self.rig = rig = rig_for_models(rig, cfg.measure)
        self.clock = clock
        self.bus = bus
        self.sinks = list(sinks)
        self.arm = arm if arm is not None else getattr(rig, "crane_arm", None)
        if len(rig.gimbals) < 2:
            raise ValueError(f"the tracker needs two or more gimbals, the rig has {sorted(rig.gimbals)}")
        self.gimbal_names = sorted(rig.gimbals)
        self.camera_of = {g: rig.gimbals[g].camera for g in self.gimbal_names}
        self.gimbal_of = {c: g for g, c in self.camera_of.items()}
        self.camera_names = [self.camera_of[g] for g in self.gimbal_names]
        missing = [c for c in self.camera_names if c not in cameras]
        if missing:
            raise ValueError(f"no frame source for camera(s) {missing}; got {sorted(cameras)}")
        self.sources = {c: cameras[c] for c in self.camera_names}
        self.models = {c: rig.cameras[c] for c in self.camera_names}
        self.board = board if board is not None else board_model_from_rig(rig)
        self.gimbal_models = {g: rig.gimbals[g] for g in self.gimbal_names}
        self._gimbal_of_camera = {c: self.gimbal_models[self.gimbal_of[c]] for c in self.camera_names}

        m = cfg.measure
        self.history = {g: EncoderHistory([g], capacity=4096, smoothing_window_ns=int(m.encoder_smoothing_s * 1e9),
                                          max_gap_ns=int(m.max_interp_gap_s * 1e9))
                        for g in self.gimbal_names}
        self.track = TipTrack(cfg.filter)
        self.pairer = FramePairer(self.camera_names, tolerance_ns=group_tolerance_ns(cfg.frame_period_s, len(self.camera_names)))
        self._last_seen_ns = {c: None for c in self.camera_names}

        self.faults = Faults()
        self.latency = Latencies()
        #: the processing thread's own CPU time per stage of a group [ms] (wall-clock latencies
        #: include the waits for the interpreter lock and a core; this does not)
        self.cpu_ms = Latencies(maxlen=2048)
        self.alarm_monitor: AlarmMonitor | None = None
        self._frame_print: dict = {}  # camera -> its previous image
        self._alarms_sent: set[str] = set()
        self._last_exposure_ns: dict[str, int] = {}
        self.play = PlayModel(rig, cfg.play)
        self.servo_io: ServoIO | None = None
        self.detection = MarkerDetection(getattr(self.board, "dictionary", None) or "DICT_4X4_250", self.board.ids,
                                         detector_factory, pyramid_levels=cfg.detection.pyramid_levels)
        self.roi = RoiPredictor(self.track, self.models, {c: (self.gimbal_of[c], self._gimbal_of_camera[c])
                                                          for c in self.camera_names},
                                self.history, self.board, cfg.detection, goals=self._commanded_goals,
                                limits={g: profile_limits(self.gimbal_models[g], cfg.servo) for g in self.gimbal_names},
                                faults=self.faults)
        self.capture = Capture(self.sources, self.detection, cfg.detection, self._roi_for, self.faults, clock)
        self.capture.group_tolerance_ns = self.pairer.tolerance_ns
        if m.time_offsets:
            self.capture.stamp_offset_ns = stamp_offsets_ns(rig, self.camera_names)
        self.acquisition: Acquisition | None = None
        if cfg.control.enabled:
            self.gains = cfg.control.gains
            if self.gains is None:
                self.gains = default_gains(rig, self.gimbal_names[0], cfg.servo, cfg.frame_period_s)
            self.acquisition = Acquisition(self.gimbal_models, {g: (self.camera_of[g], self.models[self.camera_of[g]])
                                                                for g in self.gimbal_names},
                                           self.history, self.board, self.gains, cfg.control, self._set_goal, self.faults)

        self._stop = threading.Event()
        self._stopped = False
        self._started = False
        self._threads: list[threading.Thread] = []
        self.results: deque[StereoResult] = deque(maxlen=cfg.keep_results)
        self.latest: StereoResult | None = None
        self._frame_index = 0
        self._t_start_ns: int | None = None
        self._t_stop_ns: int | None = None
        self._first_result_ns: int | None = None
        self._last_result_ns: int | None = None

    @property
    def frames(self) -> int:
        """Stereo results published so far."""
        return self._frame_index

    @property
    def controllers(self) -> dict:
        return {} if self.acquisition is None else self.acquisition.controllers

    def _set_goal(self, gimbal: str, goal_rad) -> None:
        if self.servo_io is not None:
            self.servo_io.set_goal(gimbal, goal_rad)

    def backlash_offsets_rad(self) -> dict[int, float]:
        """{servo id: estimated gear output minus encoder angle [rad]} at the last encoder reading:
        the start state of a later loop on the same gimbals (``PlayConfig.offset_rad``)."""
        return self.play.offsets_rad()

    def encoder_rate_hz(self) -> float:
        return 0.0 if self.servo_io is None else self.servo_io.encoder_rate_hz()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> Tracker:
        if self._started:
            return self
        self._started = True
        cfg = self.config
        if cfg.gil_switch_interval_s:
            # the servo thread's sync read and the simulated bus hand the GIL back and forth per
            # packet; Python's default 5 ms switch interval would stretch each read to ~10 ms
            self._old_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(cfg.gil_switch_interval_s)
        if cfg.detection.opencv_threads is not None:
            import cv2

            self._old_cv_threads = cv2.getNumThreads()
            cv2.setNumThreads(int(cfg.detection.opencv_threads))
        self._open_servos(time)
        if self.servo_io is not None:
            self._spawn(self.servo_io.run, "servo", self._stop, write_goals=cfg.control.enabled)
        self.capture.start()
        for c, src in self.sources.items():
            try:
                src.start()
            except Exception as exc:  # a camera that does not open: the run degrades
                log.error("camera %s did not start: %s", c, exc)
                self.faults.add("camera_start_failures")
        for c in self.sources:
            self._spawn(self.capture.run, f"capture-{c}", c, self._stop)
        self._spawn(self._process_main, "process")
        return self

    def _open_servos(self, timebase) -> None:
        from hardware.rig import Alarms

        cfg = self.config
        self._t_start_ns = self.clock()
        self.alarm_monitor = AlarmMonitor(getattr(self.rig, "alarms", None) or Alarms(), self.camera_names, self.faults,
                                          self.clock, servo_ok=self._servo_ok if self.bus is not None else None,
                                          dropped=self._camera_drops,
                                          servo_faulty=(lambda: set(self.servo_io.faulty) if self.servo_io else ()))
        # "never seen" counts from the start: give the cameras a moment before searching
        self._last_seen_ns = {c: self._t_start_ns for c in self.camera_names}
        if self.bus is not None:
            self.servo_io = ServoIO(self.bus, self.rig, self.gimbal_names, self.history, cfg.servo, self.play,
                                    self.faults, self.clock)
            self.servo_io.timebase = timebase
            self.servo_io.open(configure=cfg.servo.configure and cfg.control.enabled)

    # ------------------------------------------------------------------ lock step (simulated time)
    def start_lockstep(self, timebase) -> Tracker:
        """Set up as :meth:`start` does, but start no thread: a lock-step driver then calls
        :meth:`step_servo` and :meth:`step_frame` in the order of simulated time, the loop's
        clock being that simulation's (``timebase``: its ``monotonic()`` and ``sleep()``, used
        while homing). Same code path as the threads, one step at a time: deterministic."""
        if self._started:
            raise RuntimeError("the tracker is already started")
        self._started = True
        self._open_servos(timebase)
        return self

    def step_servo(self) -> None:
        """One servo cycle (encoder read + goal write) at the clock's time."""
        if self.servo_io is not None:
            self.servo_io.cycle(write_goals=self.config.control.enabled)

    def step_frame(self, cam: str, frame) -> None:
        """A frame of ``cam`` available now: detect it here (no pool), pair it, process any pair."""
        from concurrent.futures import Future

        t_exp = self.capture.exposure_ns(cam, frame)
        roi = self._roi_for(cam, t_exp)
        fut: Future = Future()
        fut.set_result(self.detection.detect(frame.image, roi, self.config.detection.roi_threshold_window_px))
        job = Job(cam, t_exp, int(frame.seq), frame.image, self.clock(), fut)
        if not self._frame_ok(job):  # as the process thread does: repeats, time going back, alarms
            return
        for group in self.pairer.push(job):
            self._process_pair(*group)

    def step_alarms(self) -> None:
        """Evaluate the alarms now and hand changes to the sinks, as the process thread does
        every 0.1 s (also while no pair comes)."""
        if self.alarm_monitor is not None:
            self._alarms_to_sinks(self.alarm_monitor.active(), self.clock())

    def _spawn(self, fn, name: str, *args, **kw) -> None:
        th = threading.Thread(target=self._guard, args=(fn, name, *args), kwargs=kw, name=name, daemon=True)
        self._threads.append(th)
        th.start()

    def _guard(self, fn, name: str, *args, **kw) -> None:
        try:
            fn(*args, **kw)
        except Exception:  # a thread must never take the run down silently
            log.exception("tracker thread %s failed", name)
            self.faults.add(f"thread_failed_{name}")

    def request_stop(self) -> None:
        """Ask the loop to end (safe from a signal handler); :meth:`run` then returns."""
        self._stop.set()

    def stop(self) -> None:
        """Stop every thread, turn the torque off (config), stop the cameras. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._stop.set()
        self.capture.wake()
        for src in self.sources.values():
            try:
                src.stop()
            except Exception:  # pragma: no cover - best effort
                log.exception("stopping a camera")
        for th in self._threads:
            th.join(timeout=3.0)
        self.capture.shutdown()
        if self.servo_io is not None:
            self.servo_io.close(torque_off=self.config.servo.torque_off_on_stop)
        if getattr(self, "_old_switch_interval", None):
            sys.setswitchinterval(self._old_switch_interval)
        if getattr(self, "_old_cv_threads", None) is not None:
            import cv2

            cv2.setNumThreads(self._old_cv_threads)
        self._t_stop_ns = self.clock()

    def __enter__(self) -> Tracker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self, duration_s: float | None = None, *, status=None, status_period_s: float = 0.5) -> TrackerStats:
        """Start (if needed), run for ``duration_s`` (None: until :meth:`stop` or Ctrl-C), stop.

        ``status(tracker)`` is called every ``status_period_s`` from the calling thread.
        KeyboardInterrupt stops the loop cleanly and is re-raised after the shutdown.
        """
        self.start()
        t_end = None if duration_s is None else time.monotonic() + float(duration_s)
        try:
            while not self._stop.is_set():
                left = status_period_s if t_end is None else min(status_period_s, t_end - time.monotonic())
                if left <= 0:
                    break
                self._stop.wait(left)
                if status is not None:
                    status(self)
        finally:
            self.stop()
        return self.stats()

    # ------------------------------------------------------------------ alarms
    def alarms(self) -> dict:
        """The alarms up now ({kind: what}, :class:`tracker.counters.AlarmMonitor`)."""
        return {} if self.alarm_monitor is None else self.alarm_monitor.active()

    def _alarms_to_sinks(self, alarms: dict, t_ns: int) -> None:
        """Alarms that changed since the last result: to the sinks that take them (the recorder
        logs them even while no pair comes)."""
        last = self.latest.alarms if self.latest is not None else {}
        if set(alarms) == set(last) or set(alarms) == self._alarms_sent:
            return
        self._alarms_sent = set(alarms)
        for s in self.sinks:
            fn = getattr(s, "publish_alarms", None)
            if fn is not None:
                try:
                    fn(alarms, t_ns)
                except Exception as exc:
                    self.faults.add("sink_errors")
                    log.debug("sink failed: %s", exc)

    def _servo_ok(self, now_ns: int) -> dict[str, bool]:
        limit_ns = int(self.alarm_monitor.cfg.servo_silent_s * 1e9)
        out = {}
        for g, h in self.history.items():
            s = h.latest()
            out[g] = s is not None and now_ns - s.t_ns <= limit_ns
        return out

    def _camera_drops(self) -> dict[str, int]:
        out = self.capture.dropped()
        for c, src in self.sources.items():
            try:
                out[c] = out.get(c, 0) + int(src.stats.dropped)
            except Exception:  # a source without stats
                pass
        return out

    def _frame_ok(self, job: Job) -> bool:
        """Refuse frames a camera stamps earlier than its previous one (clock gone back); count
        frames it repeats (frozen: the same pixels again). Either way the camera does not count as
        delivering (the ``camera_stalled`` alarm)."""
        c = job.camera
        last = self._last_exposure_ns.get(c)
        if last is not None and job.t_exposure_ns <= last:
            self.faults.add("camera_time_backwards")
            self._last_exposure_ns[c] = job.t_exposure_ns  # follow the camera's new clock
            return False
        self._last_exposure_ns[c] = job.t_exposure_ns
        img = job.image
        if getattr(img, "dtype", None) == "uint8" and img.ndim >= 2 and min(img.shape[:2]) >= 64:
            prev = self._frame_print.get(c)
            # identical to the camera's previous frame, every pixel: a repeat (sensor noise makes
            # every real exposure differ); a sparse sample first, the whole image only if it matches
            if (prev is not None and prev.shape == img.shape and np.array_equal(prev[::16, ::16], img[::16, ::16])
                    and np.array_equal(prev, img)):
                # counted, and not a new frame for the alarms (a camera that only repeats itself
                # stalls); still processed: one repeat is harmless, and the simulator's renderer
                # can return the same picture of a scene that did not move
                self.faults.add("camera_frozen_frames")
                return True
            self._frame_print[c] = img
        if self.alarm_monitor is not None:
            self.alarm_monitor.frame(c)
        return True

    # ------------------------------------------------------------------ capture side
    def _roi_for(self, cam: str, t_ns: int) -> tuple[int, int, int, int] | None:
        """The region of interest of the board in ``cam`` at ``t_ns`` (:mod:`tracker.roi`);
        None: search the full frame."""
        if not self.config.detection.use_roi:
            return None
        return self.roi(cam, t_ns)

    def _commanded_goals(self) -> dict:
        """{gimbal: (time written, goal)} of the goals the servos were sent (empty when the loop
        commands nothing)."""
        if self.servo_io is None or not self.config.control.enabled:
            return {}
        return self.servo_io.sent_goals()

    # ------------------------------------------------------------------ processing thread
    def _process_main(self) -> None:
        t_alarms = 0
        while not self._stop.is_set():
            job = self.capture.next_job(0.1)
            if self.alarm_monitor is not None and self.clock() - t_alarms > 100_000_000:
                t_alarms = self.clock()  # also when no pair comes any more (a camera stalled)
                self._alarms_to_sinks(self.alarm_monitor.active(), t_alarms)
            if job is None or not self._frame_ok(job):
                continue
            n_unpaired = self.pairer.unpaired
            for group in self.pairer.push(job):
                self._process_pair(*group)
            if self.pairer.unpaired > n_unpaired:
                log.debug("unpaired frames: %d", self.pairer.unpaired)

    def _collect(self, jobs: dict[str, Job], lat: dict) -> dict[str, Detected]:
        """Wait for the pair's detections; note their latencies and which cameras saw the board."""
        t_wait0 = self.clock()
        dets = wait_detections(jobs)
        lat["wait_detect"] = ms(t_wait0, self.clock())
        for c, d in dets.items():
            lat[f"detect_{c}"] = d.roi_ms + d.full_ms
            if d.roi is not None:
                self.latency.add("detect_roi", d.roi_ms)
            if d.full_ms > 0:
                self.latency.add("detect_full", d.full_ms)
            if d.reacquired:
                self.faults.add("reacquisitions")
            if self.detection.sees_board(d.ids):
                self._last_seen_ns[c] = jobs[c].t_exposure_ns
        return dets

    def _pair_input(self, jobs: dict[str, Job], dets: dict[str, Detected]) -> PairInput:
        """What the loop knows about the pair: markers, exposure times, encoder angles and rates."""
        m = self.config.measure
        angles, rates = {}, {}
        for c, j in jobs.items():
            g = self.gimbal_of[c]
            a = self.history[g].angles_at(j.t_exposure_ns)
            angles[c] = None if a is None else a[g]
            if a is not None and m.max_measure_rate_rad_s:
                w = self.history[g].velocity_at(j.t_exposure_ns)
                rates[c] = None if w is None else w[g]
        pair = PairInput({c: (dets[c].ids, dets[c].corners_px) for c in jobs},
                         {c: j.t_exposure_ns for c, j in jobs.items()}, angles, rates)
        if m.motion_compensation and all(a is not None for a in angles.values()):
            pred = self.track.predict(pair.t_pair_ns)
            pair.velocity_m_s = None if pred is None else pred[1]
        return pair

    def _filter(self, t_pair: int, meas: PairMeasurement):
        """Fuse the pair's tip (or the single-camera tip) into the filter; returns its output."""
        pose = meas.pose
        out = self.track.fuse(t_pair, meas.tip_world_m, None if pose is None else pose.T_world_board, meas.mono,
                              self.config.measure.mono_sigma_m)
        if meas.tip_world_m is None and meas.mono is not None:
            self.faults.add("mono_updates")
        if out.gated:
            self.faults.add("gated")
        if meas.tip_world_m is None:
            self.faults.add("lost_frames")
        return out

    def _process_pair(self, *group: Job) -> None:
        """One synchronised group of frames, one per camera (a pair with two cameras)."""
        jobs = {j.camera: j for j in group}
        lat: dict[str, float] = {}
        c0 = time.thread_time_ns()
        dets = self._collect(jobs, lat)
        t0 = self.clock()
        c1 = time.thread_time_ns()
        pair = self._pair_input(jobs, dets)
        t_input = self.clock()
        c2 = time.thread_time_ns()
        meas = measure_pair(pair, cameras=self.models, gimbals=self._gimbal_of_camera, board=self.board,
                            config=self.config.measure, clock=self.clock)
        c3 = time.thread_time_ns()
        lat.update(meas.latency_ms)
        lat["pose"] += ms(t0, t_input)  # the encoder look-ups are part of the pose stage
        for e in meas.events:
            self.faults.add(e)
        t3 = self.clock()
        out = self._filter(pair.t_pair_ns, meas)
        t4 = self.clock()
        c4 = time.thread_time_ns()
        lat["filter"] = ms(t3, t4)
        tip = meas.tip_world_m
        boom = None
        est = tip if tip is not None else out.position_m
        if est is not None and self.rig.T_world_crane is not None:
            boom = boom_configuration(est, self.rig.T_world_crane, self.arm)
        image_error, control = {}, {}
        if self.acquisition is not None:
            now = self.clock()
            pred = self.track.predict(now)
            image_error, control = self.acquisition.step(now, pred, dets, pair.t_exposure_ns, self._last_seen_ns)
        t5 = self.clock()
        lat["control"] = ms(t4, t5)
        angles = {self.gimbal_of[c]: a for c, a in pair.angles_rad.items() if a is not None}
        c5 = time.thread_time_ns()
        self._publish(jobs, dets, meas, out, boom, angles, image_error, control, lat, t0)
        self.cpu_ms.add_many({"collect": ms(c0, c1), "input": ms(c1, c2), "measure": ms(c2, c3), "filter": ms(c3, c4),
                              "control": ms(c4, c5), "publish": ms(c5, time.thread_time_ns())})

    def _publish(self, jobs, dets, meas: PairMeasurement, out, boom, angles, image_error, control, lat, t0) -> None:
        """Build the pair's :class:`StereoResult`, keep it, hand it to the sinks."""
        dropped = self.capture.dropped()
        dropped["unpaired"] = self.pairer.unpaired
        dropped["stale_encoder"] = int(self.faults["stale_encoder"])
        # the result's latencies end just before the publish: the dict handed to the sinks is
        # final (the publish itself goes to the tracker's statistics only)
        t6 = self.clock()
        lat["total"] = ms(max(j.t_exposure_ns for j in jobs.values()), t6)
        lat["since_available"] = ms(max(j.t_available_ns for j in jobs.values()), t6)
        lat["processing"] = ms(t0, t6)
        result = stereo_result(self._frame_index, jobs, dets, meas, out, boom=boom, angles_rad=angles,
                               image_error_px=image_error, control_rad_s=control, latency_ms=lat, dropped=dropped,
                               camera_names=self.camera_names, tracked_id=self.board.tracked_id)
        cov = getattr(out, "cov_position_m2", None)
        sigma = None if cov is None else math.sqrt(max(float(max(cov[0][0], cov[1][1], cov[2][2])), 0.0))
        if self.alarm_monitor is not None:
            self.alarm_monitor.tip(meas.tip_world_m is not None, sigma)
            result = replace(result, alarms=self.alarm_monitor.active(), tip_sigma_m=sigma)
        self._frame_index += 1
        self.results.append(result)
        self.latest = result
        for s in self.sinks:
            try:
                s.publish(result)
            except Exception as exc:  # a sink (viewer, recording) failing must not stop tracking
                self.faults.add("sink_errors")
                log.debug("sink failed: %s", exc)
        t7 = self.clock()
        self.latency.add_many(lat)
        self.latency.add("publish", ms(t6, t7))
        # the rate in capture time, as a recording's analysis computes it (publish instants add
        # the first and last frames' latency, the first one's warm-up included)
        if self._first_result_ns is None:
            self._first_result_ns = result.t_ns
        self._last_result_ns = result.t_ns

    # ------------------------------------------------------------------ statistics
    def stats(self) -> TrackerStats:
        now = self._t_stop_ns or self.clock()
        n = self._frame_index
        rate = 0.0
        if n > 1 and self._first_result_ns is not None and self._last_result_ns > self._first_result_ns:
            rate = (n - 1) / ((self._last_result_ns - self._first_result_ns) * 1e-9)
        dropped = self.capture.dropped()
        faults = self.faults.snapshot()
        for c, src in self.sources.items():
            try:
                dropped[f"{c}_source"] = int(src.stats.dropped)
            except Exception:  # pragma: no cover - a source without stats
                pass
        dropped["unpaired"] = self.pairer.unpaired
        if self.bus is not None:
            kinds: dict[str, int] = {}
            for f in list(getattr(self.bus, "faults", []) or []):
                k = getattr(f, "kind", "fault")
                kinds[k] = kinds.get(k, 0) + 1
            faults["bus_faults"] = kinds
        return TrackerStats(
            frames=n,
            duration_s=((now - self._t_start_ns) * 1e-9) if self._t_start_ns else 0.0,
            stereo_rate_hz=rate,
            encoder_rate_hz=self.encoder_rate_hz(),
            latency_ms=self.latency.summary(),
            dropped=dropped,
            faults=faults,
        )
