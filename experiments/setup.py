"""What the seed's experiments on the virtual rig share: option parsing, the virtual rig and the
rig file the tracker uses, the tracker's settings, the sink between the loop and the recording,
and the result tables.

The rig file the tracker uses: ``rig_path`` (e.g. the output of ``stereotrack calibrate all``;
the CLI passes the shipped calibrated virtual rig, ``stereotrack.defaults.CALIBRATED_VIRTUAL_RIG``,
unless ``--rig`` says otherwise), or :data:`TRUTH` for the simulator-truth rig (an upper bound,
asked for explicitly); ``rig_provenance`` in every result says which.
"""

from __future__ import annotations

import copy
import csv
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from experiments.report import markdown_table
from vision.errors import InputError

log = logging.getLogger(__name__)

#: ``rig_path`` value that asks for the simulator-truth rig
TRUTH = "simulator-truth"

#: outlier rejection of the secondary ("core") crane table [robust sigmas]
REJECT_K = 4.0
TARGETS = {"length_bar_abs_deviation_mm": 2.0, "normalized_radius_error_pct": 0.1, "flatness_mm": 3.0,
           "parallelism_mm": 5.0, "circle_position_error_mm": 5.0}


# ============================================================================ setup helpers
def parse_range(spec: str) -> list[float]:
    """``"-80:80:16"`` (start:stop:step, stop included) or ``"0,16,32"`` -> list of floats."""
    try:
        if ":" in spec:
            a, b, s = (float(v) for v in spec.split(":"))
            if s <= 0:
                raise ValueError
            n = int(np.floor((b - a) / s + 1e-9)) + 1
            return [a + k * s for k in range(max(n, 0))]
        return [float(v) for v in spec.split(",") if v.strip()]
    except ValueError:
        raise InputError(f"expected START:STOP:STEP (step > 0) or a comma list of numbers, got {spec!r}") from None


def apply_overrides(config: dict, overrides: dict[str, object] | None) -> dict:
    """A copy of the virtual-rig YAML mapping with ``{"a.b.c": value}`` set (e.g. imperfections
    switched off for an error budget: ``servo_defaults.backlash_deg: 0``)."""
    cfg = copy.deepcopy(config)
    for key, value in (overrides or {}).items():
        parts = key.split(".")
        d = cfg
        for p in parts[:-1]:
            if not isinstance(d.get(p), dict):
                raise InputError(f"--set {key}: '{p}' is not a mapping in the virtual rig YAML")
            d = d[p]
        d[parts[-1]] = value
    return cfg


def parse_overrides(items: Sequence[str]) -> dict[str, object]:
    import yaml

    out = {}
    for it in items or []:
        if "=" not in it:
            raise InputError(f"--set: expected KEY=VALUE (e.g. servo_defaults.backlash_deg=0), got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


CLOCKS = ("real", "sim")

#: the compensation models a run can switch off (``--disable MODEL``), as tracker settings;
#: ``--naive`` switches off all of them: the seed's own method (the rig file's circle-fit
#: geometry, no play model, plain encoder ticks, five lens coefficients, raw stamps)
MODELS: dict[str, dict[str, object]] = {
    # the play (backlash) operator on the encoder stream
    "backlash": {"play.backlash_rad": 0.0},
    # the play model's start state: the aiming move's flank, the previous loop's state, the
    # flank-setting start moves (without: centred, up to half a backlash off until the axis moves)
    "start_flank": {"play.last_move_ticks": None, "play.offset_rad": None, "play.flank_moves": False},
    # the preloaded tilt's flank change past its balance angle (needs its backlash in the rig file)
    "gravity_balance": {"play.gravity_balance": False},
    # the encoder's periodic error (Fourier terms of the horn angle, with the pinion's eccentricity)
    "encoder": {"measure.encoder_model": False},
    # the calibrated camera time offsets
    "time_offset": {"measure.time_offsets": False},
    # the lens model chosen by residual structure (off: OpenCV's five coefficients)
    "lens": {"measure.lens_model": False},
    # the poses shifted by the filter's velocity so both exposures are simultaneous
    "motion_compensation": {"measure.motion_compensation": False},
    # the per-frame refinement of the four axis angles from the board in both views
    "angle_refine": {"measure.refine_angles": False},
    # the refinement's fit of both gear flanks near a preloaded tilt's balance angle
    "two_flank": {"measure.balance_band_rad": 0.0},
}


def model_overrides(*, naive: bool = False, disable: Sequence[str] = ()) -> dict[str, object]:
    """Tracker settings that switch models off (``--naive`` / ``--disable MODEL``)."""
    unknown = sorted(set(disable) - set(MODELS))
    if unknown:
        raise InputError(f"--disable: unknown model(s) {unknown}; known: {sorted(MODELS)}")
    out: dict[str, object] = {}
    for name in (MODELS if naive else disable):
        out.update(MODELS[name])
    return out


def make_virtual_rig(vr_yaml: str | Path | None = None, overrides: dict | None = None, *, clock: str = "real"):
    """The virtual rig (YAML + ``--set`` overrides) on the real clock or, ``clock="sim"``, on a
    :class:`hardware.sim.sim_clock.SimClock` for lock-step runs."""
    from hardware.sim.sim_clock import SimClock
    from hardware.sim.virtual_rig import DEFAULT, VirtualRig, load_config

    if clock not in CLOCKS:
        raise InputError(f"--clock: expected one of {CLOCKS}, got {clock!r}")
    path = Path(vr_yaml) if vr_yaml else DEFAULT
    return VirtualRig(apply_overrides(load_config(path), overrides), where=str(path),
                      clock=SimClock() if clock == "sim" else None)


def open_bus(vr):
    """The DYNAMIXEL driver on the virtual rig's bus, stamping with the rig's clock. In simulated
    time a reply is never late (the simulated instant waits for it), so the packet timeout gets
    a margin that a loaded machine cannot exceed: a wall-clock timeout would make a lock-step
    run depend on the load."""
    from hardware.dynamixel import DynamixelBus
    from hardware.sim.sim_clock import SimClock

    margin = 2000.0 if isinstance(vr.clock, SimClock) else None
    return DynamixelBus(vr.port, vr.bus_baudrate, clock=vr.clock, timeout_margin_ms=margin)


def run_tracker(vr, tracker, done: threading.Event, timeout_s: float, *, on_time=None) -> None:
    """Run ``tracker`` until ``done`` is set or ``timeout_s`` passes: in lock step when the rig runs
    on simulated time (deterministic), else with its threads on the real clock. ``on_time(t_s)``
    is called about every 0.1 s of the run's time (scripting the crane, a progress bar)."""
    import time

    from hardware.sim.sim_clock import SimClock

    if isinstance(vr.clock, SimClock):
        from experiments.lockstep import run_lockstep

        run_lockstep(vr, tracker, vr.clock, timeout_s, until=done.is_set, on_time=on_time)
        return
    tracker.start()
    try:
        t0 = time.monotonic()
        while not done.wait(0.1):
            t = time.monotonic() - t0
            if on_time is not None:
                on_time(t)
            if t >= timeout_s:
                break
    finally:
        tracker.stop()


def operator_rng(vr) -> np.random.Generator:
    """The operator's rough guesses: reproducible per virtual-rig seed."""
    return np.random.default_rng([int(vr.config.get("seed", 0)), 2002])


def resolve_rig(vr, rig_path: str | Path | None):
    """(Rig, provenance, note): the rig file the tracker will use (see the module docstring)."""
    from hardware.rig import Rig

    if rig_path == TRUTH:
        return vr.truth_rig(), "simulator-truth", "the rig exported from SIMULATOR TRUTH (asked for)"
    from experiments.oracle_rig import DESCRIBED, described_rig

    if rig_path == DESCRIBED:
        rig = described_rig(vr)
        return rig, DESCRIBED, "the DESCRIBED ORACLE rig: simulator truth of every modelled imperfection (asked for)"
    if rig_path is not None:
        rig = Rig.load(rig_path)
        prov = rig.provenance or "unspecified"
        return rig, prov, f"rig file {rig_path} (provenance: {prov})"
    raise InputError("no rig file for the tracker: give the calibrated rig file, or 'simulator-truth' for the "
                     "simulator's true parameters (an upper bound, labelled as such)")


class Sink:
    """Between the loop and the publisher: renumbers frames across runs (one recording),
    labels each result with the experiment's segment, scores against truth, counts."""

    def __init__(self, publisher, truth_fn: Callable[[int], np.ndarray | None] | None = None) -> None:
        self.publisher = publisher
        self.truth_fn = truth_fn
        self.offset = 0
        self.segment_fn: Callable[[object], int] = lambda r: -1
        self.frames: list[int] = []
        self.t_ns: list[int] = []
        self.segments: list[int] = []
        self.tip_err_m: list[tuple[int, float]] = []
        self.count: dict[int, int] = {}
        self.done = threading.Event()
        self.target: tuple[int, int] | None = None  # (segment, frames wanted)
        self.max_frame = -1

    def publish(self, r) -> bool:
        r = replace(r, frame_index=r.frame_index + self.offset)
        seg = int(self.segment_fn(r))
        self.frames.append(r.frame_index)
        self.t_ns.append(r.t_ns)
        self.segments.append(seg)
        self.max_frame = max(self.max_frame, r.frame_index)
        if seg >= 0:
            self.count[seg] = self.count.get(seg, 0) + 1
            if self.target is not None and self.target[0] == seg and self.count[seg] >= self.target[1]:
                self.done.set()
        truth = self.truth_fn(r.t_ns) if self.truth_fn is not None else None
        err = None
        if truth is not None and r.tip_world_m is not None:
            err = float(np.linalg.norm(np.asarray(r.tip_world_m) - truth))
            self.tip_err_m.append((seg, err))
        return self.publisher.publish(r, tip_error_mm=None if err is None else err * 1e3, truth_tip_world_m=truth)


def loop_config(vr, overrides: dict):
    """The loop's settings with ``{"section.field": value}`` overrides; the frame period is the
    virtual cameras' (e.g. ``--set camera_defaults.frame_rate_hz=15``, the seed's ~17 Hz, halves
    the rendering load)."""
    from tracker.config import TrackerConfig

    return TrackerConfig(frame_period_s=1.0 / float(vr.camera_settings.frame_rate_hz)).overridden(overrides)


@dataclass
class ExperimentResult:
    rows: list[dict]
    summary: dict
    files: dict[str, str]

    def to_json(self) -> dict:
        return {"rows": self.rows, **self.summary, "files": self.files}


def write_table(rows: list[dict], columns: list[tuple[str, str, int]], out: Path, stem: str, md_extra: str = "") -> dict:
    out.mkdir(parents=True, exist_ok=True)
    keys = [k for k, _, _ in columns]
    p_csv = out / f"{stem}.csv"
    with p_csv.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(keys)
        for r in rows:
            w.writerow(["" if r.get(k) is None else r.get(k) for k in keys])
    p_md = out / f"{stem}.md"
    p_md.write_text(markdown_table(rows, columns) + "\n" + md_extra)
    return {"csv": str(p_csv), "markdown": str(p_md)}


