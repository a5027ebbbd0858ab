"""`stereotrack bench servo`: time one control cycle on the simulated bus's pseudo-terminal.

One cycle = one SYNC READ of present current/velocity/position of 4 servos + one SYNC WRITE
of 4 goal positions, through this project's driver (dynamixel-sdk underneath). The simulated
servos run in a subprocess by default (``stereotrack sim-servo``), so the simulator does not
compete with the driver for the GIL, as a real bus would not; ``--in-process`` runs them in
a thread of this process instead, for comparison. The SDK's own GroupSyncRead is timed too,
side by side (on the driver's port handler: same timeouts and wait strategy). The machine's
load average is printed with the numbers: on a shared 2-core machine the p99 is dominated by
scheduling of the simulator process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from vision.errors import StereotrackError


def register(sub, group) -> None:
    bench = group("bench", "benchmarks (median, p99)")
    p = bench.add_parser(
        "servo",
        help="control cycle on the simulated DYNAMIXEL bus: sync read of 4 servos + sync write of 4 goals",
        description="Time sync read + sync write of 4 simulated servos over a pseudo-terminal. "
        "The simulator runs in a subprocess unless --in-process.",
    )
    p.add_argument("--cycles", type=int, default=1000, help="timed cycles (default 1000)")
    p.add_argument("--servos", type=int, default=4, help="number of servos (default 4)")
    p.add_argument("--in-process", action="store_true", help="simulate the servos in a thread of this process")
    p.add_argument("--port", help="use this bus instead of starting a simulator (e.g. a real /dev/ttyUSB0)")
    p.add_argument("--busy-poll", action="store_true",
                   help="spin on the port while waiting for replies, as the SDK does (default: sleep in select())")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)


def _stats_ms(samples_s: list[float]) -> dict:
    a = np.asarray(samples_s) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "mean_ms": float(a.mean()), "max_ms": float(a.max())}


def _start_subprocess_sim(ids: list[int]) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "stereotrack", "sim-servo", "--ids", ",".join(map(str, ids)), "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    if not line:
        err = proc.stderr.read()
        raise StereotrackError(f"stereotrack sim-servo did not start: {err.strip()[-500:]}")
    return proc, json.loads(line)["port"]


def run(args) -> int:
    from tqdm import tqdm

    from hardware.dynamixel import DynamixelBus
    from hardware.sim.dxl_bus import make_bus

    if args.cycles < 10:
        raise StereotrackError("--cycles must be at least 10")
    ids = list(range(1, args.servos + 1))
    proc = sim = None
    if args.port:
        port, where = args.port, "given port"
    elif args.in_process:
        sim = make_bus(ids)
        port, where = sim.start(), "in-process thread"
    else:
        proc, port = _start_subprocess_sim(ids)
        where = "subprocess (stereotrack sim-servo)"
    try:
        with DynamixelBus(port, busy_poll=args.busy_poll) as bus:
            bus.require(ids)
            # fast profile: goals are reached, positions change every cycle
            bus.configure_extended_position(ids, profile_velocity=0, profile_acceleration=0)
            start = bus.sync_read_state(ids)
            base = {i: start.positions.get(i, 0) for i in ids}
            t_read, t_write, t_cycle = [], [], []
            faults = 0
            for k in tqdm(range(args.cycles + 50), disable=args.json, desc="cycles", file=sys.stderr):
                goals = {i: base[i] + int(200 * np.sin(k * 0.05)) for i in ids}
                t0 = time.perf_counter()
                s = bus.sync_read_state(ids)
                t1 = time.perf_counter()
                bus.sync_write_goal_positions(goals)
                t2 = time.perf_counter()
                if k >= 50:  # warm-up
                    t_read.append(t1 - t0)
                    t_write.append(t2 - t1)
                    t_cycle.append(t2 - t0)
                    faults += len(s.faults)
            # the SDK's own GroupSyncRead on the same port, side by side
            import dynamixel_sdk as sdk

            with bus._lock:
                g = sdk.GroupSyncRead(bus._port, bus._ph, 126, 10)
                for i in ids:
                    g.addParam(i)
                t_sdk = []
                for _ in range(min(args.cycles, 500)):
                    t0 = time.perf_counter()
                    r = g.txRxPacket()
                    t_sdk.append(time.perf_counter() - t0)
                    if r != sdk.COMM_SUCCESS:
                        faults += 1
            bus.set_torque(ids, False)
    finally:
        if sim is not None:
            sim.stop()
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=5)
    out = {
        "servos": len(ids),
        "cycles": len(t_cycle),
        "simulator": where,
        "port": port,
        "cycle": _stats_ms(t_cycle),
        "sync_read": _stats_ms(t_read),
        "sync_write": _stats_ms(t_write),
        "sdk_group_sync_read": _stats_ms(t_sdk),
        "faults": faults,
        "wait": "busy-poll" if args.busy_poll else "select",
        "load_avg_1min": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    if args.json:
        from stereotrack.cli import print_json

        print_json(out)
    else:
        print(f"control cycle, {len(ids)} servos, {len(t_cycle)} cycles, simulator: {where}, "
              f"wait: {out['wait']}, load average {out['load_avg_1min']:.1f} on {out['cpus']} CPUs")
        print(f"{'':28s}{'median ms':>10s}{'p99 ms':>10s}{'max ms':>10s}")
        for key, label in (("cycle", "cycle (read + write)"), ("sync_read", "sync read (driver)"),
                           ("sync_write", "sync write (driver)"), ("sdk_group_sync_read", "GroupSyncRead (SDK)")):
            st = out[key]
            print(f"{label:28s}{st['median_ms']:10.3f}{st['p99_ms']:10.3f}{st['max_ms']:10.3f}")
        print(f"faults: {faults}")
    return 0
