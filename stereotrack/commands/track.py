"""`stereotrack track`: the live tracker (its benchmark: `stereotrack bench track`,
:mod:`stereotrack.commands.bench_track`).

Argument parsing and reporting only; the loop is :class:`tracker.loop.Tracker`. On the virtual
rig the command scores the run against the simulator's truth in a sink after the loop's own
(:class:`experiments.truth_score.TruthScore`, running statistics: bounded memory on runs of
hours); the loop itself never sees truth.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from vision.errors import InputError
from vision.text_format import format_number

log = logging.getLogger(__name__)

TRACK_HELP = """Track the crane tip with both gimbals and report it.

Without options: the virtual rig with the crane's scripted motion (slewing +-60 deg at a boom
angle), run for --duration seconds (default 20 on the virtual rig, until Ctrl-C on hardware),
with the calibrated rig file shipped in calibration/ (made by `stereotrack calibrate all --sim`);
--rig truth runs with the simulator's true parameters instead ("rig: simulator-truth").
Gear backlash is compensated with each axis's backlash_rad of the rig file (calibration measures it;
the simulator-truth rig carries the true value).

Ctrl-C (SIGINT) or SIGTERM ends the run cleanly: the servos' torque is turned off, the recording is flushed
and readable, the summary is printed, and the exit code is 0.

--json prints one object: frames, stereo_rate_hz, latency_ms {p50, p99} (exposure -> published
tip), dropped_frames, per-stage latency, fault counts, and on the virtual rig tip_error_mm
{rms, max} against the truth at each pair's exposure time (raw triangulated tips the filter's
innovation gate accepted; tip_error_all_mm includes the gated ones), the Kalman-filtered tip's
error on the same pairs (tip_filtered_error_mm), on the pairs it bridges without a stereo tip
(tip_filtered_bridging_error_mm) and on all (tip_filtered_error_all_mm), and the
fraction of frames in which the true tip was inside each camera's image after acquisition.
"""


def register(sub, group) -> None:
    p = sub.add_parser("track", help="track the crane tip (virtual rig by default)", description=TRACK_HELP,
                       formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--rig", default=None,
                   help="rig file (YAML); on the virtual rig the default is the shipped calibrated rig "
                   "(calibration/virtual_rig_calibrated.yaml, from `stereotrack calibrate all --sim`); "
                   "'truth' = the simulator's true parameters")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="run on the virtual rig (the default without --port)")
    src.add_argument("--port", default=None, help="DYNAMIXEL bus device of real hardware, e.g. /dev/ttyUSB0")
    p.add_argument("--camera", action="append", default=None, metavar="SRC",
                   help="camera source for real hardware, twice (cam0 then cam1): device index, URL, video or glob")
    p.add_argument("--record", default=None, metavar="PATH.rrd", help="write a rerun recording")
    p.add_argument("--record-image-every", type=int, default=None, metavar="N",
                   help="record one camera image in N frames per camera (default 30: 1 Hz at 30 Hz); scalars "
                   "and 3D are always recorded at the full rate; the live view keeps its own (every 10th)")
    p.add_argument("--record-jpeg-quality", type=int, default=None, metavar="Q",
                   help="JPEG quality of the recorded images, 1..100 (default 70)")
    v = p.add_mutually_exclusive_group()
    v.add_argument("--viewer", dest="viewer", action="store_true", default=False, help="spawn a rerun viewer")
    v.add_argument("--no-viewer", dest="viewer", action="store_false", help="no viewer (default)")
    p.add_argument("--serve", type=int, default=None, metavar="PORT",
                   help="serve the rerun stream over gRPC on PORT (0: any free port) for `rerun --connect`")
    p.add_argument("--web", action="store_true",
                   help="serve the live stream and rerun's web viewer: open the printed URL in any browser")
    p.add_argument("--web-port", type=int, default=0, metavar="PORT", help="web viewer port with --web (default: any free)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="address --serve/--web listen on (default 127.0.0.1: this machine only; 0.0.0.0 exposes the "
                   "stream to the network, with a warning)")
    p.add_argument("--duration", type=float, default=None, help="seconds to run (default: 20 on the virtual rig, until Ctrl-C on hardware)")
    p.add_argument("--method", choices=("midpoint", "optimal"), default="midpoint", help="triangulation (default: midpoint, seed eq. 5-6)")
    p.add_argument("--filter", choices=("cv", "ca"), default="cv", help="Kalman model: constant velocity or acceleration")
    p.add_argument("--frame-rate", type=float, default=None, help="camera frame rate [Hz] (virtual rig default: its YAML, 30)")
    p.add_argument("--motion", choices=("slew", "boom", "still", "protocol"), default=None,
                   help="virtual rig crane motion (default: the YAML's, slewing +-60 deg)")
    p.add_argument("--boom-deg", type=float, default=None, help="virtual rig: boom angle of the slewing motion [deg]")
    p.add_argument("--no-roi", action="store_true", help="always detect on the full frame")
    p.add_argument("--no-refine-angles", action="store_true",
                   help="do not refine the four gimbal angles per frame from the board in both views "
                   "(tracker.angle_refine, on by default: a few ms per pair)")
    p.add_argument("--backlash-deg", type=float, default=None,
                   help="gear backlash at the gimbal axes to compensate [deg] (default: each axis's backlash_rad "
                   "of the rig file)")
    p.add_argument("--rig-yaml", default=None, help="virtual rig description (default: the shipped virtual_rig.yaml)")
    p.add_argument("--clock", choices=("real", "sim"), default="real",
                   help="virtual rig: real = the loop's threads on the machine's clock (default); sim = servos, cameras, "
                   "crane and loop in lock step on simulated time (deterministic figures, the same on a loaded machine)")
    p.add_argument("--save-truth", default=None, metavar="DIR", help="virtual rig: save the run's truth (npz + json)")
    p.add_argument("--json", action="store_true", help="print one JSON object (and no status line)")
    p.set_defaults(func=_track)


# ============================================================================ track
class _Status:
    """The live status line on stderr (tip position, rate, latency, drops, lost cameras, alarms)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled and sys.stderr is not None
        self.t0 = time.monotonic()
        self.n0 = 0
        self.t_last = self.t0

    def __call__(self, tr) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        n = tr.frames
        rate = (n - self.n0) / max(1e-6, now - self.t_last)
        self.n0, self.t_last = n, now
        r = tr.latest
        alarms = tr.alarms()  # evaluated now: also when no pair comes any more
        if r is None:
            text = f"t={now - self.t0:5.1f}s  waiting for the first stereo pair..."
        else:
            p = r.tip_filtered_world_m if r.tip_filtered_world_m is not None else r.tip_world_m
            tip = "tip=  (no estimate)      " if p is None else f"tip=({p[0]:+.3f},{p[1]:+.3f},{p[2]:+.3f}) m"
            lost = [c for c, v in r.lost.items() if v]
            drops = sum(v for k, v in r.dropped.items() if k != "stale_encoder")
            text = (f"t={now - self.t0:5.1f}s  {tip}  {rate:5.1f} Hz  lat {r.latency_ms.get('total', float('nan')):5.1f} ms"
                    f"  drops {drops}" + (f"  LOST {','.join(lost)}" if lost else ""))
        if alarms:
            from tracker.rerun_entities import alarm_text

            text += f"  ALARM {alarm_text(alarms)}"
        sys.stderr.write("\r" + text.ljust(100)[:200])
        sys.stderr.flush()

    def end(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _record_policy(args):
    """The recording's image policy: :data:`tracker.rerun_stream.RECORD_IMAGES` unless overridden."""
    from tracker.rerun_stream import RECORD_IMAGES, ImagePolicy

    n = RECORD_IMAGES.every_n if args.record_image_every is None else args.record_image_every
    q = RECORD_IMAGES.jpeg_quality if args.record_jpeg_quality is None else args.record_jpeg_quality
    if n < 1:
        raise InputError(f"--record-image-every must be >= 1, got {n}")
    if not 1 <= q <= 100:
        raise InputError(f"--record-jpeg-quality must be within 1..100, got {q}")
    return ImagePolicy(n, q)


def _summary(tr, stats, *, extra: dict) -> dict:
    lat = stats.latency_ms
    total = lat.get("total", {})
    out = {
        "frames": stats.frames,
        "duration_s": round(stats.duration_s, 3),
        "stereo_rate_hz": round(stats.stereo_rate_hz, 2),
        "latency_ms": {"p50": total.get("p50"), "p99": total.get("p99"), "max": total.get("max")},
        "latency_since_available_ms": {k: lat.get("since_available", {}).get(k) for k in ("p50", "p99", "max")},
        "latency_stages_ms": {k: {"p50": v["p50"], "p99": v["p99"]} for k, v in lat.items()},
        "dropped_frames": int(sum(v for k, v in stats.dropped.items() if k.endswith("_source") or k in tr.camera_names)),
        "dropped": stats.dropped,
        "encoder_rate_hz": round(stats.encoder_rate_hz, 1),
        "faults": stats.faults,
        "tip_measured_fraction": (1.0 - stats.faults.get("lost_frames", 0) / stats.frames) if stats.frames else 0.0,
    }
    out.update(extra)
    return out


def _in_view(vr, t_first_ns) -> dict[str, float]:
    """After the run: the fraction of frames, once the target was first measured, in which the
    true tip projected inside each camera's image through the camera's TRUE pose (over the
    frames the simulator's truth ring still holds, :data:`hardware.sim.truth.TRUTH_FRAMES`)."""
    from vision.transforms import invert_T

    in_view = {}
    for cam, model in vr.true_cameras.items():
        frames = [ft for ft in vr.truth.frames(cam) if t_first_ns is not None and ft.t_true_ns >= t_first_ns]
        if not frames:
            continue
        ok = 0
        for ft in frames:
            uv = model.project_world(invert_T(ft.T_world_cam), np.asarray(ft.tip_world_m)[None])
            ok += bool(model.in_image(uv)[0])
        in_view[cam] = ok / len(frames)
    return in_view


def _track(args) -> int:
    from stereotrack.cli import print_json
    from tracker.config import TrackerConfig
    from tracker.loop import Tracker

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    real = args.port is not None
    if real and not args.rig:
        raise InputError("--port needs --rig FILE (the calibrated rig file of the hardware)")
    if real and (not args.camera or len(args.camera) != 2):
        raise InputError("--port needs two --camera SRC options (cam0, then cam1)")
    if not real and args.camera:
        raise InputError("--camera is for real hardware (with --port); the virtual rig renders its own cameras")
    from hardware.rig import Rig

    if real:
        rig_path = Path(args.rig)
    else:
        from experiments.oracle_rig import DESCRIBED
        from stereotrack.defaults import SIMULATOR_TRUTH, virtual_rig_file

        p = virtual_rig_file(args.rig)
        rig_path = None if p in (SIMULATOR_TRUTH, DESCRIBED) else Path(p)
        oracle = p if rig_path is None else None
    if real and args.clock == "sim":
        raise InputError("--clock sim is for the virtual rig (hardware runs on the real clock)")
    rig_file = Rig.load(rig_path) if rig_path is not None else None
    # Ctrl-C: a flag and a stop request, not a KeyboardInterrupt thrown into whatever code runs
    # (set-up, a thread join, the servo driver); a second Ctrl-C interrupts hard
    import signal

    sig = {"n": 0, "tracker": None}

    def on_sigint(signum, frame):
        sig["n"] += 1
        if sig["n"] > 1:
            raise KeyboardInterrupt
        if sig["tracker"] is not None:
            sig["tracker"].request_stop()

    try:
        # SIGTERM (a service manager stopping the run) ends it like Ctrl-C
        old_handler = signal.signal(signal.SIGINT, on_sigint)
        old_term = signal.signal(signal.SIGTERM, on_sigint)
    except ValueError:  # not the main thread (tests calling main() from a thread)
        old_handler = old_term = None
    duration = args.duration if args.duration is not None else (None if real else 20.0)
    status = _Status(not args.json)
    vr = bus = pub = tr = stats = server = score = None
    armed = False  # the rig's servos answered: they get torque off at the end
    interrupted = False
    extra: dict = {}
    try:
        if real:
            from hardware.cameras import open_source
            from hardware.dynamixel import DynamixelBus

            rig = rig_file
            names = [rig.gimbals[g].camera for g in sorted(rig.gimbals)]
            cameras = {n: open_source(s, name=n) for n, s in zip(names, args.camera, strict=True)}
            bus = DynamixelBus(args.port, int(rig.bus.get("baudrate", 1_000_000)))
            bus.open()
            # every servo of the rig file must answer before anything moves
            bus.require([a.servo_id for g in rig.gimbals.values() for a in (g.pan, g.tilt)])
            armed = True
            frame_rate = args.frame_rate or 30.0
            extra["rig"] = rig.provenance or "rig file"
        else:
            from hardware.dynamixel import DynamixelBus
            from hardware.sim.scene import motion_from_dict
            from hardware.sim.virtual_rig import DEFAULT, VirtualRig

            if args.clock == "sim":
                from hardware.sim.sim_clock import SimClock

                vr = VirtualRig.from_yaml(args.rig_yaml or DEFAULT, frame_rate_hz=args.frame_rate, clock=SimClock())
            else:
                vr = VirtualRig.from_yaml(args.rig_yaml or DEFAULT, frame_rate_hz=args.frame_rate)
            extra["clock"] = args.clock
            if rig_file is not None:
                rig = rig_file
                extra["rig"] = rig.provenance or str(rig_path)
                extra["rig_file"] = str(rig_path)
            else:
                from experiments.setup import resolve_rig

                rig, extra["rig"], note = resolve_rig(vr, oracle)
            if not args.json:
                print(f"rig: {extra['rig']}" + (f" ({note})" if rig_file is None else f" ({rig_path})"), file=sys.stderr)
            vr.start(cameras=False, motion=False)
            if args.clock == "sim":
                from experiments.setup import open_bus

                bus = open_bus(vr)
            else:
                bus = DynamixelBus(vr.port, vr.bus_baudrate)
            bus.open()
            armed = True
            cameras = dict(vr.cameras)
            frame_rate = vr.camera_settings.frame_rate_hz
            motion_cfg = dict((vr.config.get("crane") or {}).get("motion") or {"kind": "slew"})
            if args.motion:
                motion_cfg["kind"] = args.motion
            if args.boom_deg is not None:
                motion_cfg["boom_deg"] = args.boom_deg
            extra["motion"] = motion_cfg
        if args.web or args.serve is not None:
            from tracker.web_viewer import WebViewerServer, exposure_warning

            if warn := exposure_warning(args.bind):
                print(warn, file=sys.stderr)
            server = WebViewerServer(bind=args.bind, grpc_port=args.serve or 0, web_port=args.web_port, web=args.web)
            extra["grpc_url"] = server.grpc_url
            if args.web:
                extra["web_url"] = server.web_url
            print(f"live stream: {server.grpc_url}" + (f"   web viewer: {server.web_url}" if args.web else ""),
                  file=sys.stderr, flush=True)
        if args.record or args.viewer or server is not None:
            from tracker.rerun_images import ImageTap
            from tracker.rerun_stream import RerunPublisher

            pub = RerunPublisher(spawn=args.viewer, record_path=args.record,
                                 connect_url=server.grpc_url if server is not None else None,
                                 record_images=_record_policy(args))
            pub.start(rig, recording_name=f"stereotrack track ({extra['rig']})")
            cameras = {k: ImageTap(s, pub) for k, s in cameras.items()}
        if args.backlash_deg is not None:
            backlash = math.radians(args.backlash_deg)
            extra["backlash_compensation"] = f"{args.backlash_deg} deg (--backlash-deg)"
        else:
            backlash = None  # each axis's backlash_rad of the rig file
            extra["backlash_compensation"] = {a.servo_id: round(math.degrees(a.backlash_rad), 5)
                                              for g in rig.gimbals.values() for a in (g.pan, g.tilt)}
        profile = vr.servo_profile if vr else {}
        cfg = TrackerConfig(frame_period_s=1.0 / frame_rate).overridden({
            "measure.method": args.method, "filter.model": args.filter, "play.backlash_rad": backlash,
            "detection.use_roi": not args.no_roi, "measure.refine_angles": not args.no_refine_angles,
            "servo.profile_velocity": int(profile.get("profile_velocity", 300)),
            "servo.profile_acceleration": int(profile.get("profile_acceleration", 80))})
        # the boom angle comes from the rig file's crane_arm (calibration step 4 or a data sheet)
        sinks = []
        if pub is not None:
            from tracker.operator_readout import OperatorReadout

            sinks = [pub, OperatorReadout(pub)]
        if vr is not None:
            from experiments.truth_score import TruthScore

            score = TruthScore(vr, pub)  # scoring, after the loop's own sinks
            sinks.append(score)
        tr = Tracker(rig, cameras, bus, config=cfg, sinks=sinks, **({"clock": vr.clock} if args.clock == "sim" else {}))
        sig["tracker"] = tr
        if sig["n"]:
            tr.request_stop()  # interrupted during the set-up: start and stop at once, cleanly
        if args.clock == "sim":
            from experiments.lockstep import run_lockstep

            def on_time(t_s: float) -> None:  # the crane starts once the loop has homed and set its flanks
                if t_s == 0.0:
                    vr.crane.set_motion(motion_from_dict(motion_cfg))
                status(tr)

            try:
                run_lockstep(vr, tr, vr.clock, duration, on_time=on_time, until=lambda: sig["n"] > 0)
            except KeyboardInterrupt:
                pass
        else:
            tr.start()
            if vr is not None:
                vr.crane.set_motion(motion_from_dict(motion_cfg))
            try:
                tr.run(duration, status=status)
            except KeyboardInterrupt:
                pass
        interrupted = sig["n"] > 0
        stats = tr.stats()
    except KeyboardInterrupt:
        interrupted = True
        stats = None
    finally:
        status.end()
        torque_off = None
        if bus is not None and bus.is_open and armed:
            torque_off = True
            for i in [a.servo_id for g in rig.gimbals.values() for a in (g.pan, g.tilt)]:
                try:  # servo by servo: one that does not answer must not leave the others powered
                    bus.set_torque([i], False)
                except Exception as exc:  # report, keep shutting down
                    log.error("torque off failed for servo %s: %s", i, exc)
                    torque_off = False
            try:
                bus.close()
            except Exception as exc:
                log.error("closing the bus: %s", exc)
        if pub is not None:
            try:
                if score is not None and stats is not None:
                    score.flush()
                pub.close()
            except Exception as exc:
                log.error("closing the recording: %s", exc)
        if vr is not None:
            vr.stop()
        if server is not None:
            server.close()
        if old_handler is not None:
            signal.signal(signal.SIGINT, old_handler)
            signal.signal(signal.SIGTERM, old_term)
    if stats is None:
        print("stereotrack: interrupted before the tracker started", file=sys.stderr)
        if args.json:
            print_json({"frames": 0, "interrupted": True, "torque_off": torque_off, **extra})
        return 0
    extra.update(method=args.method, interrupted=interrupted, torque_off=torque_off,
                 recording=str(Path(args.record)) if args.record else None)
    if pub is not None:
        ps = pub.stats
        extra["publisher"] = {"published": ps.published, "dropped": ps.dropped, "images_sent": ps.images_sent,
                              "images_dropped": ps.images_dropped, "flushes": ps.flushes, "errors": ps.errors,
                              "disk_full": ps.disk_full,
                              "record_images": {"every_n": pub.record_images.every_n,
                                                "jpeg_quality": pub.record_images.jpeg_quality}}
        # the recorder's troubles are faults of the run too
        stats.faults.update({k: v for k, v in (("recording_disk_full", ps.disk_full), ("recording_errors", ps.errors),
                                               ("recording_dropped", ps.dropped)) if v})
    stats.faults["alarms_up_at_end"] = sorted(tr.alarms()) if tr is not None else []
    if vr is not None:
        extra.update(score.summary(), target_in_view_fraction=_in_view(vr, score.t_first_ns))
        if args.save_truth:
            vr.save_truth(args.save_truth)
    out = _summary(tr, stats, extra=extra)
    if args.json:
        print_json(out)
    else:
        _print_report(out)
    return 0


def _fmt(v, nd=2):
    return format_number(v, nd, missing="n/a")


def _print_report(out: dict) -> None:
    lat = out["latency_ms"]
    print(f"rig: {out.get('rig')}   method: {out.get('method')}   {'(interrupted)' if out.get('interrupted') else ''}")
    print(f"frames {out['frames']} in {out['duration_s']:.1f} s: {out['stereo_rate_hz']:.1f} stereo frames/s, "
          f"encoders {out['encoder_rate_hz']:.0f} Hz")
    print(f"latency exposure->tip: p50 {_fmt(lat['p50'], 1)} ms, p99 {_fmt(lat['p99'], 1)} ms; dropped frames {out['dropped_frames']}")
    if "tip_error_mm" in out:
        e, f = out["tip_error_mm"], out["tip_filtered_error_mm"]
        b = out["tip_filtered_bridging_error_mm"]
        print(f"tip error vs truth: raw (triangulated) rms {_fmt(e['rms'])} mm, max {_fmt(e['max'])} mm (n={e['n']}); "
              f"Kalman-filtered, same pairs, rms {_fmt(f['rms'])} mm; bridging {b['n']} pairs without a stereo tip, "
              f"rms {_fmt(b['rms'])} mm")
        print(f"target in view (truth): {', '.join(f'{k} {v * 100:.1f} %' for k, v in out['target_in_view_fraction'].items())}")
    faults = {k: v for k, v in out["faults"].items() if v}
    if faults:
        print(f"faults: {faults}")
    if out.get("recording"):
        print(f"recording: {out['recording']}")
