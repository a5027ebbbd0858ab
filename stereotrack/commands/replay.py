"""`stereotrack replay REC.rrd`: open a recording in a rerun viewer, or re-stream it over gRPC
(and optionally a web viewer) for analysts; `--dry-run` summarises its content."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from vision.errors import InputError


def register(sub, group) -> None:
    p = sub.add_parser(
        "replay",
        help="send a recording to a rerun viewer, or re-stream it (gRPC / web) for analysts",
        description="Replay a stereotrack recording (.rrd). --viewer (default) spawns the native "
        "rerun viewer on it (needs a display); --serve re-streams it from a gRPC proxy that viewers "
        "connect to (`rerun --connect URL`, or the web viewer with --web); --dry-run only reads "
        "the recording (through rerun's catalog/dataframe API) and summarises it.",
    )
    p.add_argument("recording", help="the .rrd file")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--viewer", action="store_true", help="spawn the native rerun viewer on the recording (default)")
    mode.add_argument("--serve", action="store_true", help="re-stream the recording over gRPC")
    mode.add_argument("--dry-run", action="store_true", help="summarise the recording (entities, time range, frames) and exit")
    p.add_argument("--port", type=int, default=9876, help="gRPC port for --serve (default 9876; 0 = any free port)")
    p.add_argument("--web", action="store_true", help="with --serve: also host a web viewer connected to the stream")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port with --web (default 9090)")
    p.add_argument("--duration", type=float, default=None, help="with --serve: stop serving after S seconds (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="print one JSON object (the summary, plus the url when serving)")
    p.set_defaults(func=_replay)


def _replay(args) -> int:
    from stereotrack.cli import print_json
    from tracker.recording import summarize
    from tracker.rerun_stream import viewer_available

    path = Path(args.recording)
    summary = summarize(path)  # also validates the file (exists, is an .rrd, rerun can load it)
    if args.dry_run:
        try:
            if args.json:
                print_json(summary)
            else:
                _print_summary(summary)
        except BrokenPipeError:  # e.g. piped into `head`
            pass
        return 0
    if args.serve:
        return _serve(path, summary, args)
    ok, why = viewer_available()
    if not ok:
        raise InputError(f"cannot spawn a rerun viewer: {why}; use --serve [--web] to re-stream it, or --dry-run")
    exe = Path(sys.executable).with_name("rerun")
    cmd = [str(exe) if exe.exists() else "rerun", str(path)]
    subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True)
    summary["viewer"] = " ".join(cmd)
    if args.json:
        print_json(summary)
    else:
        print(f"opened {path} in the rerun viewer ({summary['frames']} frames, {summary['duration_s']:.1f} s)")
    return 0


def _serve(path: Path, summary: dict, args) -> int:
    import rerun as rr

    from stereotrack.cli import print_json

    if args.port < 0 or args.port > 65535:
        raise InputError(f"--port must be 0..65535, got {args.port}")
    port = args.port or _free_port()
    rec = rr.RecordingStream("stereotrack-replay")
    try:
        url = rec.serve_grpc(grpc_port=port)
    except Exception as exc:
        raise InputError(f"cannot serve on port {args.port}: {exc}") from None
    # the .rrd importer forwards every chunk (and the blueprint) of the file into the stream; the
    # proxy buffers it for viewers that connect later
    rec.log_file_from_path(path)
    rec.flush()
    summary["url"] = url
    summary["connect"] = f"rerun --connect {url}"
    if args.web:
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=url)
        summary["web_url"] = f"http://127.0.0.1:{args.web_port}/?url={url}"
    if args.json:
        print_json(summary)
    else:
        print(f"serving {path} ({summary['frames']} frames, {summary['duration_s']:.1f} s) at {url}")
        print(f"connect a viewer: rerun --connect {url}" + (f"   or open {summary['web_url']}" if args.web else ""))
        print("Ctrl-C to stop", file=sys.stderr)
    try:
        t_end = None if args.duration is None else time.monotonic() + args.duration
        while t_end is None or time.monotonic() < t_end:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        rec.disconnect()
    return 0


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _print_summary(s: dict) -> None:
    print(f"recording     {s['path']} ({s['size_bytes'] / 1e6:.2f} MB)")
    fr = s["frame_range"]
    print(f"frames        {s['frames']}" + (f" (frame {fr[0]}..{fr[1]})" if fr else ""))
    print(f"capture time  {s['duration_s']:.3f} s" + (f" (monotonic {s['capture_time_ns'][0]} .. {s['capture_time_ns'][1]} ns)" if s["capture_time_ns"] else ""))
    print(f"tip samples   {s['tip_samples']}")
    if s["images"]:
        print("images        " + ", ".join(f"{k}: {v}" for k, v in s["images"].items()))
    print(f"entities      {s['n_entities']}")
    for e in s["entities"]:
        print(f"  {e}")
