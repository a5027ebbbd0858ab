"""The DYNAMIXEL driver: one suite against the simulated bus and (given a port) real servos.

Real hardware: ``STEREOTRACK_PORT=/dev/ttyUSB0 [STEREOTRACK_IDS=1,2] [STEREOTRACK_BAUD=1000000]
pytest -m hardware tests/hardware/test_dynamixel.py``. The servos must be free to turn a few
hundred ticks either way (``STEREOTRACK_TRAVEL_TICKS``, default 1024 on hardware).
Fault-injection tests run on the simulator only.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import dataclass

import pytest

import hardware.dynamixel as dxl
from hardware import control_tables as ct
from hardware.dynamixel import BusSample, DynamixelBus, ServoError, ServoNotFoundError
from hardware.sim.dxl_bus import SimulatedBus
from hardware.sim.servo_model import TICKS_S_PER_VEL_UNIT, SimServo


@dataclass
class Env:
    bus: DynamixelBus
    ids: list[int]
    sim: SimulatedBus | None
    travel: int  # ticks a servo may move in a test


def _sim_env(read_method: str = "fast") -> tuple[Env, SimulatedBus]:
    # a motor faster than a real MX-64 (63 rev/min) keeps the motion tests short
    sim = SimulatedBus([SimServo(i, "mx-64", gear_ratio=3.0, max_speed_rpm=300) for i in (1, 2)])
    port = sim.start()
    bus = DynamixelBus(port, retries=3, read_method=read_method)
    bus.open()
    for i in (1, 2):  # fastest the table allows (1023 * 0.229 rev/min), to keep tests short
        bus.write(i, ct.ADDR_VELOCITY_LIMIT, 4, 1023)
    return Env(bus, [1, 2], sim, 3 * 4096), sim


def _real_env() -> Env:
    port = os.environ.get("STEREOTRACK_PORT")
    if not port:
        pytest.skip("real DYNAMIXEL bus: set STEREOTRACK_PORT (and STEREOTRACK_IDS)")
    ids = [int(t) for t in os.environ.get("STEREOTRACK_IDS", "1,2").split(",")]
    bus = DynamixelBus(port, int(os.environ.get("STEREOTRACK_BAUD", "1000000")))
    bus.open()
    return Env(bus, ids, None, int(os.environ.get("STEREOTRACK_TRAVEL_TICKS", "1024")))


@pytest.fixture(params=["sim", pytest.param("real", marks=pytest.mark.hardware)])
def env(request):
    if request.param == "sim":
        e, sim = _sim_env()
    else:
        e, sim = _real_env(), None
    try:
        yield e
    finally:
        e.bus.close()
        if sim is not None:
            sim.stop()


@pytest.fixture(params=["fast", "sync"])
def sim_env(request):
    e, sim = _sim_env(request.param)
    e.bus.configure_extended_position(e.ids, profile_velocity=0, profile_acceleration=0)
    try:
        yield e
    finally:
        e.bus.close()
        sim.stop()


def wait_reached(bus: DynamixelBus, goals: dict[int, int], timeout_s: float, tol: int = 1) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        s = bus.sync_read_state(list(goals))
        if all(abs(s.positions.get(i, 1 << 40) - g) <= tol for i, g in goals.items()):
            return time.monotonic() - t0
        time.sleep(0.002)
    raise AssertionError(f"goals {goals} not reached in {timeout_s} s: {s.positions}")


# ---------------------------------------------------------------------- shared suite
def test_identify_and_scan(env):
    for sid in env.ids:
        info = env.bus.identify(sid)
        assert info.model_number in ct.MODELS_BY_NUMBER, info
        assert info.model_name == ct.model_name(info.model_number) and info.firmware_version > 0
        if env.sim is not None:
            assert (info.model_number, info.model_name) == (311, "MX-64(2.0)")
    found = env.bus.scan(env.ids + [200])
    assert sorted(found) == sorted(env.ids)
    with pytest.raises(ServoNotFoundError, match=rf"200 silent on {env.bus.port} at 1000000 baud"):
        env.bus.ping(200)


def test_configure_and_sync_read(env):
    env.bus.configure_extended_position(env.ids, profile_velocity=0, profile_acceleration=0)
    for sid in env.ids:
        assert env.bus.read(sid, ct.ADDR_OPERATING_MODE, 1) == ct.OP_MODE_EXTENDED_POSITION
        assert env.bus.read(sid, ct.ADDR_RETURN_DELAY_TIME, 1) == 0
        assert env.bus.torque_enabled(sid)
    before = time.monotonic_ns()
    s = env.bus.sync_read_state(env.ids)
    assert isinstance(s, BusSample) and s.ok
    assert sorted(s.positions) == sorted(s.velocities) == sorted(s.currents) == sorted(env.ids)
    assert before <= s.t_request_ns <= min(s.t_reply_ns.values()) <= s.t_ns <= time.monotonic_ns()
    for sid in env.ids:
        assert s.positions[sid] == env.bus.read_present_position(sid) or env.sim is None


def test_multiturn_goal_reached_and_negative(env):
    bus = env.bus
    bus.configure_extended_position(env.ids, profile_velocity=0, profile_acceleration=0)
    p0 = bus.sync_read_state(env.ids).positions
    goals = {i: p0[i] + env.travel for i in env.ids}
    bus.sync_write_goal_positions(goals)
    wait_reached(bus, goals, 5.0)
    if env.sim is not None:
        for i in env.ids:  # the gimbal axis turned travel / 4096 / gear turns
            s = env.sim.servo(i)
            assert s.output_angle_rad(time.monotonic_ns()) == pytest.approx(
                2 * 3.141592653589793 * goals[i] / 4096 / 3.0, abs=1e-9)
    neg = {i: p0[i] - env.travel // 3 for i in env.ids}
    if env.sim is not None:
        assert all(g < 0 for g in neg.values())
    bus.sync_write_goal_positions(neg)
    wait_reached(bus, neg, 5.0)
    if env.sim is None:
        bus.sync_write_goal_positions(p0)
        wait_reached(bus, p0, 5.0)


def test_profile_velocity_limits_speed(env):
    bus = env.bus
    vel = 200  # 0.229 rev/min units: 45.8 rev/min = 3126 ticks/s
    bus.configure_extended_position(env.ids[:1], profile_velocity=vel, profile_acceleration=0)
    sid = env.ids[0]
    p0 = bus.read_present_position(sid)
    d = min(env.travel, 1600)
    expected_s = d / (vel * TICKS_S_PER_VEL_UNIT)
    t0 = time.monotonic()
    bus.write_goal_position(sid, p0 + d)
    elapsed = wait_reached(bus, {sid: p0 + d}, 5.0) + (time.monotonic() - t0) * 0
    assert elapsed >= 0.9 * expected_s  # cannot be faster than the profile allows
    assert elapsed <= 1.3 * expected_s + 0.1
    bus.set_profile([sid], velocity=0, acceleration=0)
    bus.write_goal_position(sid, p0)
    wait_reached(bus, {sid: p0}, 5.0)


def test_out_of_range_writes_name_servo_item_value(env):
    bus, sid = env.bus, env.ids[0]
    bus.configure_extended_position([sid], profile_velocity=0, profile_acceleration=0)
    with pytest.raises(ServoError, match=rf"servo {sid} .*Goal Position \(address 116\) = 2000000 out of range"):
        bus.sync_write_goal_positions({sid: 2_000_000})
    # the servo itself refuses it (data range error) when written directly
    with pytest.raises(ServoError, match=rf"servo {sid} .*Goal Position \(address 116\) = 2000000 refused: data range error"):
        bus.write(sid, ct.ADDR_GOAL_POSITION, 4, 2_000_000)
    with pytest.raises(ServoError, match=r"Operating Mode \(address 11\) = 3 refused: access error \(EEPROM"):
        bus.write(sid, ct.ADDR_OPERATING_MODE, 1, 3)  # torque is on
    if env.sim is not None:  # a read past the table: error status without data
        with pytest.raises(ServoError, match=rf"servo {sid} .*read address 700 refused: data range error"):
            bus.read(sid, 700, 4)
    try:
        bus.configure_position([sid], profile_velocity=0, profile_acceleration=0, min_ticks=0, max_ticks=3000)
        with pytest.raises(ServoError, match=r"= 3500 refused: data limit error \(position limits 0..3000\)"):
            bus.write(sid, ct.ADDR_GOAL_POSITION, 4, 3500)
        with pytest.raises(ServoError, match="out of range 0..3000"):
            bus.sync_write_goal_positions({sid: 3500})
        assert any(f.kind == "range" and f.servo_id == sid for f in bus.faults)
    finally:
        bus.set_position_limits([sid], 0, 4095)
        bus.configure_extended_position([sid], profile_velocity=0, profile_acceleration=0)


def test_threads_share_the_bus(env):
    bus = env.bus
    bus.configure_extended_position(env.ids, profile_velocity=0, profile_acceleration=0)
    p0 = bus.sync_read_state(env.ids).positions
    errors, samples = [], []

    def reader():
        try:
            for _ in range(40):
                samples.append(bus.sync_read_state(env.ids))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    def writer():
        try:
            for k in range(40):
                bus.sync_write_goal_positions({i: p0[i] + (k % 5) for i in env.ids})
                bus.read(env.ids[-1], ct.ADDR_PRESENT_TEMPERATURE, 1)
        except Exception as exc:  # pragma: no cover
            errors.append(exc)

    threads = [threading.Thread(target=reader) for _ in range(3)] + [threading.Thread(target=writer)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors
    assert len(samples) == 120 and all(s.ok and len(s.positions) == len(env.ids) for s in samples)
    bus.sync_write_goal_positions(p0)


def test_close_turns_torque_off(env):
    env.bus.configure_extended_position(env.ids, profile_velocity=0, profile_acceleration=0)
    env.bus.close()
    with DynamixelBus(env.bus.port, env.bus.baudrate) as other:
        assert [other.torque_enabled(i) for i in env.ids] == [False] * len(env.ids)


# ---------------------------------------------------------------------- faults (simulator)
def test_status_return_level_restored(sim_env, caplog):
    bus, sim = sim_env.bus, sim_env.sim
    for level in (0, 1):
        sim.servo(2).write(ct.ADDR_STATUS_RETURN_LEVEL, bytes([level]))
        with caplog.at_level("WARNING", logger="hardware.dynamixel"):
            assert bus.identify(2).model_number == 311
        assert f"Status Return Level was {level}" in caplog.text
        assert sim.servo(2).status_return_level == 2
        bus.write(2, ct.ADDR_LED, 1, 1)  # acknowledged again


def test_silenced_servo_reported_after_bounded_retries(sim_env):
    bus, sim = sim_env.bus, sim_env.sim
    sim.faults.silence(2, 0.5)
    t0 = time.monotonic()
    s = bus.sync_read_state([1, 2])
    elapsed = time.monotonic() - t0
    assert 1 in s.positions and 2 not in s.positions and 2 not in s.velocities
    (f,) = s.faults
    assert (f.servo_id, f.kind) == (2, "timeout") and "4 attempts" in f.detail
    assert f in bus.faults
    assert elapsed < 4 * 0.025 + 0.1  # four attempts of ~20 ms (pty margin), then it gives up
    time.sleep(0.5)
    assert bus.sync_read_state([1, 2]).ok


def test_corrupt_replies_retried_and_recovered(sim_env):
    bus, sim = sim_env.bus, sim_env.sim
    retries = bus.stats["retries"]
    sim.faults.corrupt(count=2)
    s = bus.sync_read_state([1, 2])
    assert s.ok and sorted(s.positions) == [1, 2]
    assert bus.stats["retries"] > retries and sim.faults.corrupted == 2
    # single reads recover too
    sim.faults.corrupt(count=1)
    assert bus.read(1, ct.ADDR_PRESENT_TEMPERATURE, 1) == 35
    # a servo whose every reply is damaged: corrupt fault, the other still read
    sim.faults.corrupt(1.0, servo_id=2)
    s = bus.sync_read_state([1, 2])
    assert 1 in s.positions and [(f.servo_id, f.kind) for f in s.faults] == [(2, "corrupt")]
    sim.faults.clear()


def test_lost_and_late_replies(sim_env):
    bus, sim = sim_env.bus, sim_env.sim
    sim.faults.drop(0.3)
    samples = [bus.sync_read_state([1, 2]) for _ in range(30)]
    sim.faults.clear()
    complete = sum(s.ok for s in samples)
    assert complete >= 25  # a fault needs 4 losses in a row (p = 0.3^4 per servo)
    assert all(set(s.positions) | {f.servo_id for f in s.faults} == {1, 2} for s in samples)
    sim.faults.delay(300, servo_id=2)  # later than all 4 attempts: reported as a timeout
    s = bus.sync_read_state([1, 2])
    assert (2, "timeout") in [(f.servo_id, f.kind) for f in s.faults] and 2 not in s.positions
    if bus.read_method == "sync":  # one packet per servo: the other servo is still read
        assert [(f.servo_id, f.kind) for f in s.faults] == [(2, "timeout")] and 1 in s.positions
    else:  # one packet for all: a late servo makes the whole reply late, reported per servo
        assert all(i in s.positions or (i, "timeout") in [(f.servo_id, f.kind) for f in s.faults] for i in (1, 2))
    sim.faults.clear()
    time.sleep(0.6 + 0.3 * (1 + bus.retries))  # the simulator works off the queued requests
    assert bus.sync_read_state([1, 2]).ok


def test_fast_read_falls_back_to_sync_read(caplog):
    """Servo firmware without FAST SYNC READ ignores it: every sample is still complete (the
    SYNC READ retry reads it) and after three such cycles the bus uses SYNC READ only."""
    e, sim = _sim_env("fast")
    try:
        sim._fast_read = lambda inst, prm: None  # the servos do not know the instruction
        with caplog.at_level("WARNING", logger="hardware.dynamixel"):
            samples = [e.bus.sync_read_state([1, 2]) for _ in range(5)]
        assert all(s.ok and sorted(s.positions) == [1, 2] for s in samples)
        assert e.bus.read_method == "sync" and e.bus.stats["fast_reads_failed"] == 3
        assert "no reply to FAST SYNC READ in 3 cycles" in caplog.text
    finally:
        e.bus.close()
        sim.stop()


def test_fast_read_one_reply_time_for_all(sim_env):
    bus = sim_env.bus
    s = bus.sync_read_state([1, 2])
    assert s.ok and s.t_request_ns < min(s.t_reply_ns.values()) and s.t_ns == max(s.t_reply_ns.values())
    if bus.read_method == "fast":  # one status packet: one arrival time
        assert s.t_reply_ns[1] == s.t_reply_ns[2]
    else:  # one packet per servo, in id order
        assert s.t_reply_ns[1] <= s.t_reply_ns[2]
    assert bus.stats["fast_reads_failed"] == 0


def test_servo_vanishes_mid_run(sim_env):
    bus, sim = sim_env.bus, sim_env.sim
    samples: list[BusSample] = []
    stop = threading.Event()

    def loop():
        while not stop.is_set():
            samples.append(bus.sync_read_state([1, 2]))
            bus.sync_write_goal_positions({1: 100, 2: 100})

    t = threading.Thread(target=loop)
    t.start()
    time.sleep(0.2)
    t_vanish = time.monotonic_ns()
    sim.faults.vanish(2)
    time.sleep(0.3)
    stop.set()
    t.join(5)
    before = [s for s in samples if s.t_request_ns < t_vanish - 5_000_000]
    after = [s for s in samples if s.t_request_ns > t_vanish + 5_000_000]
    assert before and after
    assert all(s.ok for s in before)
    # servo 2 is never read again and always reported; servo 1 goes on being read (if a
    # loaded machine ever makes it miss a cycle, that is reported too, never silent)
    assert all(2 not in s.positions and (2, "timeout") in [(f.servo_id, f.kind) for f in s.faults]
               for s in after)
    assert all(1 in s.positions or 1 in [f.servo_id for f in s.faults] for s in after)
    assert sum(1 in s.positions for s in after) >= 0.9 * len(after)
    with pytest.raises(ServoNotFoundError, match=rf"servo 2 silent on {bus.port}"):
        bus.ping(2)
    sim.faults.restore(2)
    assert bus.sync_read_state([1, 2]).ok


def test_overload_decoded_and_reboot(sim_env):
    bus, sim = sim_env.bus, sim_env.sim
    sim.faults.overload(1)
    s = bus.sync_read_state([1, 2])
    assert sorted(s.positions) == [1, 2]  # data still arrives
    assert [(f.servo_id, f.kind, f.detail) for f in s.faults] == [(1, "hardware", "overload error")]
    assert bus.read_hardware_error(1) == ["overload error"]
    assert not bus.torque_enabled(1)  # shutdown
    with pytest.raises(ServoError, match="servo 1 .*torque cannot be enabled: hardware error \\(overload error\\); reboot"):
        bus.set_torque([1], True)
    bus.reboot(1)
    assert bus.read_hardware_error(1) == []
    bus.set_torque([1], True)
    assert bus.sync_read_state([1, 2]).ok


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_torque_off_after_signal_when_the_process_owner_unwinds(sig):
    """The driver installs no signal or atexit handler (it would replace the owner's); the
    process owner makes SIGTERM unwind like Ctrl-C, and ``with DynamixelBus`` turns torque off."""
    sim = SimulatedBus([SimServo(i, "mx-64") for i in (1, 2)])
    port = sim.start()
    script = textwrap.dedent(f"""
        import atexit, signal, sys, time
        # Ctrl-C as in a terminal: a child of a background job starts with SIGINT ignored (POSIX)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        from hardware.dynamixel import DynamixelBus
        registered = []
        atexit.register = lambda fn, *a, **k: registered.append(fn)
        before = signal.getsignal(signal.SIGTERM)
        bus = DynamixelBus({port!r})
        bus.open()
        assert signal.getsignal(signal.SIGTERM) is before and not registered, "driver touched the process"
        bus.close()

        def on_sigterm(signum, frame):  # what a command that owns the process does
            raise SystemExit(128 + signum)

        signal.signal(signal.SIGTERM, on_sigterm)
        try:
            # a generous reply timeout: the simulator is a thread of the (loaded) test process
            with DynamixelBus({port!r}, timeout_margin_ms=200) as bus:
                bus.configure_extended_position([1, 2], profile_velocity=0, profile_acceleration=0)
                print("ready", flush=True)
                while True:
                    bus.sync_read_state([1, 2])
                    time.sleep(0.001)
        except KeyboardInterrupt:
            sys.exit(130)
    """)
    proc = None
    try:
        proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=os.getcwd())
        assert proc.stdout.readline().strip() == "ready", proc.stderr.read()
        assert sim.servo(1).torque_enabled and sim.servo(2).torque_enabled
        time.sleep(0.05)
        proc.send_signal(getattr(__import__("signal"), sig))
        assert proc.wait(10) in (130, 128 + 15), proc.stderr.read()
        assert not sim.servo(1).torque_enabled and not sim.servo(2).torque_enabled
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        sim.stop()


# ---------------------------------------------------------------------- latency timers, CLI
def test_latency_timer_warnings(tmp_path, monkeypatch, caplog):
    (tmp_path / "ttyUSB7").mkdir()
    (tmp_path / "ttyUSB7" / "latency_timer").write_text("16\n")
    monkeypatch.setattr(dxl, "SYSFS_USB_SERIAL", str(tmp_path))
    assert dxl.adapter_latency_ms("/dev/ttyUSB7") == 16.0
    assert dxl.adapter_latency_ms("/dev/pts/3") == 0.0
    assert dxl.adapter_latency_ms("/dev/ttyS9") is None
    sim = SimulatedBus([SimServo(1)])
    port = sim.start()
    try:
        # pretend the pty is an FTDI adapter with the factory 16 ms latency timer
        monkeypatch.setattr(dxl, "adapter_latency_ms_for", lambda p: 16.0)
        monkeypatch.setattr(dxl, "_sdk_latency_warned", False)
        with caplog.at_level("INFO", logger="hardware.dynamixel"):  # the SDK note is information
            bus = DynamixelBus(port)
            bus.open()
        text = caplog.text
        assert "latency timer is 16 ms (> 1 ms)" in text and "latency_timer" in text
        assert "dynamixel_sdk LATENCY_TIMER is 16 ms" in text
        assert bus._port.latency_ms == 16.0  # our timeouts follow the adapter
        bus.close()
        caplog.clear()
        monkeypatch.setattr(dxl, "adapter_latency_ms_for", dxl.adapter_latency_ms)
        with caplog.at_level("WARNING", logger="hardware.dynamixel"):
            with DynamixelBus(port) as bus:
                assert bus.ping(1) == 311 and bus._port.latency_ms == 0.0
        assert "latency timer" not in caplog.text  # a pty has none; the SDK warning is once
    finally:
        sim.stop()


def test_bad_port_and_cli_errors(capsys):
    from stereotrack.cli import main

    with pytest.raises(ServoError, match="cannot open DYNAMIXEL port /dev/does-not-exist at 1000000 baud"):
        DynamixelBus("/dev/does-not-exist").open()
    assert main(["sim-servo", "--ids", "1,x"]) == 2
    assert "stereotrack: error: --ids: expected comma-separated integers" in capsys.readouterr().err
    assert main(["sim-servo", "--ids", "1,1"]) == 2


def test_bench_servo_command_runs(capsys):
    import json

    from stereotrack.cli import main

    assert main(["bench", "servo", "--cycles", "20", "--in-process", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["servos"] == 4 and out["cycles"] == 20 and out["simulator"] == "in-process thread"
    assert out["faults"] == 0 and out["read_method"] == "fast"
    for key in ("cycle", "sync_read", "sync_write", "sdk_group_sync_read"):
        assert 0 < out[key]["median_ms"] <= out[key]["p99_ms"]
    assert set(out["read_methods"]) == {"driver_fast", "driver_sync", "sdk_fast_sync_read", "sdk_group_sync_read"}
    assert all(0 < st["median_ms"] <= st["p99_ms"] for st in out["read_methods"].values())
