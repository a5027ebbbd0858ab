"""Settings of the tracking loop, one section per part of it (defaults suit the virtual rig at
30 frames/s).

=================  ==============================  ============================================
section            part                            module
=================  ==============================  ============================================
``servo``          servo I/O thread                :mod:`tracker.servo_io`
``play``           gear backlash (play) model      :mod:`tracker.play`
``detection``      per-camera capture, detection   :mod:`tracker.detection`
``measure``        one pair -> measurements        :mod:`tracker.measure`
``filter``         tip Kalman filter               :mod:`tracker.kalman`
``control``        gimbal control, search          :mod:`tracker.acquisition`
=================  ==============================  ============================================

A field is addressed as ``section.field`` (e.g. ``measure.method``): :meth:`TrackerConfig.overridden`
takes ``{"section.field": value}``, the form the experiments' ``tracker_config`` uses.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field

from vision.errors import InputError


@dataclass
class ServoConfig:
    """The servo thread (:class:`tracker.servo_io.ServoIO`).

    rate_hz : encoder sync-read rate.
    max_encoder_rtt_s : encoder reads slower than this (request -> reply) are dropped.
    silent_probe_s, silent_after_misses : a servo that missed ``silent_after_misses`` reads in a
        row is only probed every ``silent_probe_s`` until it answers.
    read_retries : the bus driver's retries during the loop (None: unchanged).
    nice : niceness of the servo thread (negative = higher priority; None: unchanged).
    configure : switch the servos to extended position mode with the profile below at start.
    profile_velocity, profile_acceleration : DYNAMIXEL profile written at start (0.229 rpm,
        214.577 rpm^2 units at the motor).
    torque_off_on_stop : torque off when the loop stops (also on SIGINT).
    homing : resolve the power-up ambiguity at start (:func:`hardware.homing.resolve_power_up`:
        behind the 3:1 gear the servo's one-turn position leaves the axis angle known only
        modulo 120 deg); False only when the turn count is known to be right (e.g. a second
        loop in the same session after homing).
    """

    rate_hz: float = 250.0
    max_encoder_rtt_s: float = 0.02
    silent_probe_s: float = 0.25
    silent_after_misses: int = 12
    read_retries: int | None = 0
    nice: int | None = None
    configure: bool = True
    profile_velocity: int = 300
    profile_acceleration: int = 80
    torque_off_on_stop: bool = True
    homing: bool = True


@dataclass
class PlayConfig:
    """Gear backlash compensation (:class:`tracker.play.PlayModel`).

    backlash_rad : backlash at the gimbal axis (one value, or per servo id) compensated with a
        play model on the encoder angles; None: each axis's ``backlash_rad`` of the rig file
        (what calibration measured); 0: none.
    last_move_ticks : {servo id: signed size [ticks] of each axis's last move before the loop
        started}, e.g. the aiming move (``hardware.sim.operator.point_gimbals`` returns it). The
        loop does not see that move, yet it decides where the gear output rests in its dead
        band: a move longer than the backlash leaves it against that edge, half the backlash
        behind the encoder. Unknown (no entry, None, or a shorter move without ``offset_rad``):
        the play model starts centred and is right only after the axis has moved one backlash
        in one direction; until then a still axis is off by up to half its backlash.
    offset_rad : {servo id: output minus encoder angle [rad]} before that move, e.g.
        ``Tracker.backlash_offsets_rad()`` of the previous loop on the same gimbals; the move is
        replayed through the play model from there (so short moves keep the side known).
    flank_moves : at start (after homing, when the loop drives the servos) move every free axis
        whose flank is still unknown by 1.5 backlash in one direction
        (:func:`tracker.play.run_flank_setting_moves`): the play model then starts on the flank
        that move engaged instead of centred (up to half a backlash wrong until the axis moves).
    gravity_balance : a preloaded tilt (``gravity_flank``) whose rig file gives its dead band
        (``backlash_rad`` > 0) changes flank where gravity's torque about it changes sign (the
        camera tilted past its balance angle): the play model adds that one backlash there
        (:func:`tracker.play.gravity_torque_sign`). A rig file with 0 for a preloaded axis: none.
    """

    backlash_rad: float | dict | None = None
    last_move_ticks: dict[int, int] | None = None
    offset_rad: dict[int, float] | None = None
    flank_moves: bool = True
    gravity_balance: bool = True


@dataclass
class DetectionConfig:
    """Capture and marker detection (:mod:`tracker.detection`).

    workers : detection threads.
    use_roi : detect inside the predicted region of interest (else always the full frame).
    roi_margin_px : margin around the predicted board outline.
    roi_threshold_window_px : ROI detection thresholds with this one adaptive window [px]
        instead of OpenCV's sweep of 3, 13 and 23 px (faster, and with 23 the same corners as
        the sweep on the board at 4-6 m: the sweep's merged candidates come from its largest
        window there; measured in experiments/README.md). If it finds no board marker, the full
        sweep retries the ROI before the full frame is searched. None: always the sweep.
    capture_queue : per-camera jobs waiting for the processing thread; a frame arriving while
        that many wait is dropped before its ROI and detection (``Capture.admit``). 1: a frame
        waits behind at most the group in processing (paced at 100 Hz, at load 16: p50 / p99
        8.9 / 81 and 16.7 / 125 ms against 16.7 / 141 and 28.1 / 221 ms with 2, at the same
        rate; experiments/README.md "Hot path").
    inline : detect in the camera's capture thread itself (one thread per camera: the cameras'
        detections still run in parallel, OpenCV releasing the interpreter lock) instead of
        handing each frame to the ``workers`` thread pool, which costs a thread wake-up and a
        hand-over of the lock per frame (experiments/README.md "Hot path").
    opencv_threads : ``cv2.setNumThreads`` while running (None: leave it). The default 1: the
        detection workers already run one detection per core; OpenCV's own pool on top
        oversubscribes the cores (its idle workers spin) for no gain in throughput
        (experiments/README.md). Process-wide: restored at stop.
    processes : detect in one worker process per camera fed through shared memory
        (:mod:`tracker.workers`; only corner arrays come back), so the detections' NumPy
        refinement does not take the loop's interpreter lock. Off by default: on the shared
        2-core machine the hand-over to another process cost more than the lock it frees
        (experiments/README.md "Hot path"); False: the ``workers`` threads.
    pyramid_levels : a full-frame search first looks for board markers in the image reduced
        this many times by 2 (``cv2.pyrDown``), then detects at full resolution only around
        them; if the reduced image shows no board marker, the whole full-resolution frame is
        searched. 0: always the whole full-resolution frame.
    ring_slots : frames in flight per camera in its shared-memory ring (``processes``).
    """

    workers: int = 2
    use_roi: bool = True
    roi_margin_px: float = 40.0
    roi_threshold_window_px: int | None = 23
    capture_queue: int = 1
    inline: bool = False
    opencv_threads: int | None = 1
    processes: bool = False
    pyramid_levels: int = 1
    ring_slots: int = 6


@dataclass
class MeasureConfig:
    """One synchronised pair -> measurements (:func:`tracker.measure.measure_pair`).

    method : triangulation, "midpoint" (seed 002 eq. 5-6) or "optimal" (Lindstrom).
    encoder_smoothing_s : half-width of the local fit of the encoder angles around an exposure
        (averages the tick quantisation down while the axes move); 0 = interpolate (the
        default: on the virtual rig the servo's piecewise profile motion and a loaded machine's
        irregular sampling make the quadratic fit worse than plain interpolation).
    max_interp_gap_s : a frame whose exposure falls between encoder samples further apart than
        this gets no pose (the axis may have accelerated in the gap): no measurement.
    max_measure_rate_rad_s : frames exposed while a gimbal axis turns faster than this (search,
        aiming, pull-in) give no tip measurement: at 0.35 rad/s the 4 ms exposure smears the
        image by ~4 px and 1 ms of timing error is 2 mm at 5 m. None: no limit.
    max_fit_rms_m : a board fit worse than this is not used as a measurement.
    mono_sigma_m : when only one camera sees the board, its PnP pose feeds the filter with this
        measurement noise (keeps the track alive to aim the other camera); None: off.
    motion_compensation : shift the camera poses by the filter's velocity times each frame's
        offset from the pair time, so the triangulation sees simultaneous exposures.
    time_offsets : subtract each camera's calibrated stamp offset (the rig file's
        ``camera_time_offsets``) from its frame stamps before pairing and encoder interpolation.
    encoder_model : correct the encoder readings with the rig file's periodic-error terms
        (``encoder_fourier_ticks``); False: plain ticks (ablation, :func:`tracker.measure.rig_for_models`).
    lens_model : the rig file's full distortion vector; False: OpenCV's five coefficients
        fitted to it over the image (the seed's lens model; ablation).
    """

    method: str = "midpoint"
    encoder_smoothing_s: float = 0.0
    max_interp_gap_s: float = 0.06
    max_measure_rate_rad_s: float | None = 0.35
    max_fit_rms_m: float = 0.01
    mono_sigma_m: float | None = 0.03
    motion_compensation: bool = True
    time_offsets: bool = True
    encoder_model: bool = True
    lens_model: bool = True
    #: per-frame refinement of the four axis angles from the board in both views
    #: (:mod:`tracker.angle_refine`, analytic-Jacobian Gauss-Newton, a few ms per pair; on the
    #: honest rig it lowers the tip error with the shipped calibration and with the oracle:
    #: experiments/README.md). False: the encoder (and play-model) angles as they are.
    refine_angles: bool = True
    #: near a preloaded tilt's gravity balance angle (within this) the refinement fits both gear
    #: flanks and keeps the better (:func:`tracker.angle_refine.balance_flank_alternative`; needs
    #: the tilt's backlash in the rig file; 0: off). 5 deg: the crane's 16 booms with the shipped
    #: calibration lose 0.7-1.0 mm of tip RMS at 96.7-116.2 deg and meet the radius target at all
    #: of them (experiments/README.md, "two-flank fit")
    balance_band_rad: float = math.radians(5.0)


@dataclass
class FilterConfig:
    """The tip filter (:class:`tracker.kalman.TipKalman`).

    model : "cv" or "ca".
    max_accel_m_s2 : assumed maximum tip acceleration (process noise).
    meas_sigma_m : tip measurement noise per axis [m].
    gate_probability, max_bridge_s : innovation gate and prediction-only bridging.
    """

    model: str = "cv"
    max_accel_m_s2: float = 2.0
    meas_sigma_m: float = 0.002
    gate_probability: float = 0.9999
    max_bridge_s: float = 1.5


@dataclass
class ControlConfig:
    """Gimbal control and search (:class:`tracker.acquisition.Acquisition`).

    enabled : drive the gimbals (False: servos only read, e.g. the benchmark).
    dead_band_frac : the target may sit within ± this fraction of the image half-size around
        the set point without the gimbal moving (the seed need not centre it).
    set_point_px : per camera (u, v) set point; default the image centre.
    gains : PID gains (tracker.control.ControlGains); default designed with python-control on
        the servo model of the servo profile.
    search : raster-search with a gimbal that has not seen the board for ``search_after_s``
        while there is no 3D estimate to point it with.
    """

    enabled: bool = True
    dead_band_frac: float = 0.10
    set_point_px: dict[str, tuple[float, float]] | None = None
    gains: object | None = None
    search: bool = True
    search_after_s: float = 1.0


@dataclass
class TrackerConfig:
    """Settings of the loop: one section per part (module docstring) and the loop's own.

    frame_period_s : nominal camera frame period; pairs must agree within half of it.
    keep_results : the latest results kept in :attr:`tracker.loop.Tracker.results` (a ring, ~3 kB
        each: ~6 MB at the default, 67 s at 30 Hz); what a long run reports (faults, latencies,
        the truth score of ``track``) is kept as running statistics, not from this ring.
    gil_switch_interval_s : ``sys.setswitchinterval`` while running (None: leave it).
    """

    frame_period_s: float = 1.0 / 30.0
    servo: ServoConfig = field(default_factory=ServoConfig)
    play: PlayConfig = field(default_factory=PlayConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    measure: MeasureConfig = field(default_factory=MeasureConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    keep_results: int = 2_000
    gil_switch_interval_s: float | None = 0.0005

    def overridden(self, overrides: dict[str, object] | None) -> TrackerConfig:
        """A copy with ``{"section.field": value}`` (or a top-level ``"field"``) set; an unknown
        name is an :class:`InputError` naming it."""
        cfg = copy.deepcopy(self)
        for key, value in (overrides or {}).items():
            *path, name = key.split(".")
            obj = cfg
            for p in path:
                sub = getattr(obj, p, None) if p in _field_names(obj) else None
                if not dataclasses.is_dataclass(sub):
                    raise InputError(f"tracker setting {key!r}: {p!r} is not a section ({', '.join(_sections())})")
                obj = sub
            if name not in _field_names(obj) or dataclasses.is_dataclass(getattr(obj, name)):
                raise InputError(f"tracker setting {key!r}: no such field (known: {', '.join(_field_names(obj))})")
            setattr(obj, name, value)
        return cfg


def _field_names(obj) -> list[str]:
    return [f.name for f in dataclasses.fields(obj)]


def _sections() -> list[str]:
    return [f.name for f in dataclasses.fields(TrackerConfig) if f.name not in ("frame_period_s", "keep_results",
                                                                                 "gil_switch_interval_s")]
