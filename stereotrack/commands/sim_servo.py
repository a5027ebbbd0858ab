"""`stereotrack sim-servo`: simulated DYNAMIXEL servos on a pseudo-terminal, for any client."""

from __future__ import annotations

import math
import os
import signal
import sys
import threading

from vision.errors import InputError


def register(sub, group) -> None:
    p = sub.add_parser(
        "sim-servo",
        help="serve simulated DYNAMIXEL servos (Protocol 2.0) on a pseudo-terminal until interrupted",
        description="Start simulated DYNAMIXEL servos on a pseudo-terminal and print its device "
        "path; any DYNAMIXEL client (dynamixel_sdk examples, this project's driver) can open it "
        "at 1 Mbaud. Serves until SIGINT/SIGTERM.",
    )
    p.add_argument("--ids", default="1", metavar="1,2,...", help="servo ids (default 1)")
    p.add_argument("--model", default="mx-64", choices=("mx-28", "mx-64", "xm430-w350", "xm430-w210"),
                   help="servo model (default mx-64, model number 311)")
    p.add_argument("--gear-ratio", type=float, default=3.0, help="extra reduction gear, motor turns per axis turn (default 3)")
    p.add_argument("--backlash-deg", type=float, default=0.0, help="backlash at the gear output in degrees (default 0)")
    p.add_argument("--link", metavar="PATH", help="also create a symlink PATH to the pty (e.g. /tmp/ttyDXL)")
    p.add_argument("--json", action="store_true", help='print {"port": ...} as one JSON line')
    p.set_defaults(func=run)


def _parse_ids(text: str) -> list[int]:
    try:
        ids = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InputError(f"--ids: expected comma-separated integers, got {text!r}") from None
    bad = [i for i in ids if not 0 <= i <= 252]
    if not ids or bad:
        raise InputError(f"--ids: ids must be in 0..252, got {text!r}")
    if len(set(ids)) != len(ids):
        raise InputError(f"--ids: duplicate ids in {text!r}")
    return ids


def run(args) -> int:
    from hardware.sim.dxl_bus import SimulatedBus
    from hardware.sim.servo_model import SimServo
    from stereotrack.cli import print_json

    ids = _parse_ids(args.ids)
    if args.gear_ratio == 0:
        raise InputError("--gear-ratio must be non-zero")
    servos = [SimServo(i, args.model, gear_ratio=args.gear_ratio,
                       backlash_rad=math.radians(args.backlash_deg)) for i in ids]
    bus = SimulatedBus(servos)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    port = bus.start()
    link = None
    try:
        if args.link:
            link = args.link
            if os.path.islink(link):
                os.unlink(link)
            os.symlink(port, link)
        if args.json:
            print_json({"port": port, "ids": ids, "model": args.model, "model_number": servos[0].spec.model_number,
                        "gear_ratio": args.gear_ratio, "link": link})
        else:
            print(port, flush=True)
            print(f"serving {servos[0].spec.name} ids {ids} on {port}"
                  + (f" (link {link})" if link else "") + "; Ctrl-C to stop", file=sys.stderr)
        while not stop.wait(0.5):
            pass
    finally:
        bus.stop()
        if link and os.path.islink(link):
            os.unlink(link)
        for s, h in old.items():
            signal.signal(s, h)
    return 0
