"""Encoder history interpolation and stereo frame pairing."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tracker.sync import EncoderHistory, FramePairer, group_tolerance_ns
from tracker.types import EncoderSample


def _sample(t_ns: int, pan: float, tilt: float) -> EncoderSample:
    return EncoderSample(t_ns=t_ns, angles_rad={"g0": (pan, tilt), "g1": (-pan, 2 * tilt)}, ticks={})


def _fill(h: EncoderHistory, times_ns, f):
    for t in times_ns:
        h.append(_sample(int(t), *f(t)))


def test_interpolation_is_exact_for_linear_motion():
    h = EncoderHistory(["g0", "g1"], capacity=64)
    rng = np.random.default_rng(1)
    times = np.cumsum(rng.integers(3_000_000, 6_000_000, 40)) + 10**12  # irregular 3-6 ms

    def f(t):
        return 0.3 + 1e-10 * (t - 10**12), -0.2 - 2e-10 * (t - 10**12)

    _fill(h, times, f)
    for t in rng.uniform(times[-30], times[-1], 50).astype(np.int64):
        a = h.angles_at(int(t))
        pan, tilt = f(t)
        assert a["g0"] == pytest.approx((pan, tilt), abs=1e-12)
        assert a["g1"] == pytest.approx((-pan, 2 * tilt), abs=1e-12)


def test_interpolation_error_of_a_sine_is_second_order():
    # 250 Hz samples of a 1 Hz, 0.5 rad sine: linear interpolation error <= w^2 A dt^2 / 8.
    h = EncoderHistory(["g0", "g1"], capacity=512)
    dt_ns = 4_000_000
    times = np.arange(300) * dt_ns + 5 * 10**9
    w = 2 * np.pi

    def f(t):
        return 0.5 * np.sin(w * t * 1e-9), 0.0

    _fill(h, times, f)
    bound = w**2 * 0.5 * (dt_ns * 1e-9) ** 2 / 8
    ts = np.linspace(times[10], times[-1], 997).astype(np.int64)
    err = max(abs(h.angles_at(int(t))["g0"][0] - f(t)[0]) for t in ts)
    assert err <= bound * 1.0001
    assert err > bound * 0.3  # the bound is attained roughly: the test measures something


def test_smoothing_beats_quantisation_while_moving():
    # 250 Hz reads of an axis slewing at 0.1 rad/s and accelerating, quantised to 0.51 mrad
    # (4096 ticks per motor turn behind a 1:3 gear): the local fit is well below a tick.
    q = 2 * np.pi / (4096 * 3)
    rng = np.random.default_rng(5)
    times = (np.arange(500) * 4e6 + rng.normal(0, 2e5, 500)).astype(np.int64) + 10**9

    def f(t):
        s = (t - 10**9) * 1e-9
        return 0.1 * s + 0.3 * s * s, 0.02 * np.sin(3 * s)

    def fq(t):
        p, t2 = f(t)
        return q * np.round(p / q), q * np.round(t2 / q)

    plain = EncoderHistory(["g0", "g1"], capacity=1024)
    smooth = EncoderHistory(["g0", "g1"], capacity=1024, smoothing_window_ns=32_000_000)
    _fill(plain, times, fq)
    _fill(smooth, times, fq)
    ts = rng.uniform(times[10], times[-10], 400).astype(np.int64)
    e_plain = np.array([plain.angles_at(int(t))["g0"][0] - f(t)[0] for t in ts])
    e_smooth = np.array([smooth.angles_at(int(t))["g0"][0] - f(t)[0] for t in ts])
    rms_plain = np.sqrt(np.mean(e_plain**2))
    rms_smooth = np.sqrt(np.mean(e_smooth**2))
    assert rms_plain > 0.2 * q  # quantisation dominates the plain interpolation
    assert rms_smooth < 0.7 * rms_plain
    # exact for a quadratic without quantisation (the fit model)
    exact = EncoderHistory(["g0", "g1"], capacity=1024, smoothing_window_ns=16_000_000)
    _fill(exact, times, f)
    for t in ts[:50]:
        assert exact.angles_at(int(t))["g0"][0] == pytest.approx(f(t)[0], abs=1e-12)
    # near the newest sample (one side only) it falls back to interpolation
    assert smooth.angles_at(int(times[-1]) - 1) is not None


def test_out_of_range_and_extrapolation():
    h = EncoderHistory(["g0", "g1"], capacity=8, max_extrapolation_ns=10_000_000)
    assert h.angles_at(0) is None
    _fill(h, np.arange(20) * 4_000_000 + 10**9, lambda t: (1e-9 * t, 0.0))
    t_old, t_new = h.span_ns()
    assert t_new - t_old == 7 * 4_000_000  # capacity 8: only the newest 8 kept
    assert h.angles_at(t_old - 1) is None
    assert h.angles_at(t_old)["g0"][0] == pytest.approx(1e-9 * t_old)
    # Extrapolation within the limit continues the last rate, beyond it refuses.
    assert h.angles_at(t_new + 5_000_000)["g0"][0] == pytest.approx(1e-9 * (t_new + 5_000_000))
    assert h.angles_at(t_new + 10_000_001) is None
    assert h.rate_hz() == pytest.approx(250.0)
    assert h.largest_gap_ns() == 4_000_000


def test_no_interpolation_across_a_gap():
    h = EncoderHistory(["g0", "g1"], capacity=64, max_gap_ns=50_000_000)
    _fill(h, [10**9, 10**9 + 4_000_000], lambda t: (0.0, 0.0))
    _fill(h, [3 * 10**9, 3 * 10**9 + 4_000_000], lambda t: (1.0, 0.0))  # servo silent for 2 s
    assert h.angles_at(2 * 10**9) is None
    assert h.angles_at(10**9 + 2_000_000)["g0"][0] == 0.0
    assert h.angles_at(3 * 10**9 + 2_000_000)["g0"][0] == 1.0
    assert h.largest_gap_ns() == 2 * 10**9 - 4_000_000


def test_out_of_order_samples_are_ignored():
    h = EncoderHistory(["g0", "g1"], capacity=8)
    h.append(_sample(100, 1.0, 0.0))
    h.append(_sample(200, 2.0, 0.0))
    h.append(_sample(150, 9.0, 0.0))
    assert h.out_of_order == 1
    assert h.angles_at(150)["g0"][0] == pytest.approx(1.5)


def test_concurrent_append_and_read():
    h = EncoderHistory(["g0", "g1"], capacity=128)
    stop = threading.Event()

    def writer():
        t = 10**9
        while not stop.is_set():
            t += 1_000_000
            h.append(_sample(t, 1e-9 * t, 0.0))

    th = threading.Thread(target=writer)
    th.start()
    try:
        checked = 0
        while checked < 2000:
            span = h.span_ns()
            if span is None or span[1] - span[0] < 10_000_000:
                continue
            t = (span[0] + span[1]) // 2
            a = h.angles_at(t)
            if a is not None:  # the window may have moved past t meanwhile
                assert a["g0"][0] == pytest.approx(1e-9 * t, abs=1e-12)
            checked += 1
    finally:
        stop.set()
        th.join()


@dataclass(frozen=True)
class _F:
    camera: str
    t_exposure_ns: int
    seq: int = 0


def test_pairing_with_jitter_and_drops():
    rng = np.random.default_rng(7)
    period = 10_000_000
    base = np.arange(200) * period + 10**9
    t0 = base + rng.integers(-1_000_000, 1_000_000, 200)
    t1 = base + rng.integers(-1_000_000, 1_000_000, 200)
    keep0 = rng.random(200) > 0.1  # camera 0 drops 10 %
    keep1 = rng.random(200) > 0.05
    frames = [_F("cam0", int(t), i) for i, t in enumerate(t0) if keep0[i]]
    frames += [_F("cam1", int(t), i) for i, t in enumerate(t1) if keep1[i]]
    # Arrival order: by exposure time plus a random delivery delay, in order per camera.
    arrival = {f: f.t_exposure_ns + (3_000_000 if f.camera == "cam0" else 5_000_000) for f in frames}
    frames.sort(key=arrival.get)
    p = FramePairer(["cam0", "cam1"], tolerance_ns=period // 2)
    pairs = [pr for f in frames for pr in p.push(f)]
    expected = int(np.sum(keep0 & keep1))
    assert len(pairs) == expected
    assert all(a.seq == b.seq and a.camera == "cam0" and b.camera == "cam1" for a, b in pairs)
    # every frame is either paired or counted as unpaired (except those still pending)
    pending = sum(len(q) for q in p._pending.values())
    assert 2 * p.paired + p.unpaired + pending == len(frames)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 10_000)), min_size=1, max_size=60))
def test_pairs_never_exceed_tolerance(events):
    p = FramePairer(["a", "b"], tolerance_ns=2_000)
    t = {"a": 0, "b": 0}
    for is_a, dt in events:
        cam = "a" if is_a else "b"
        t[cam] += dt + 1
        for fa, fb in p.push(_F(cam, t[cam])):
            assert abs(fa.t_exposure_ns - fb.t_exposure_ns) <= 2_000
            assert (fa.camera, fb.camera) == ("a", "b")


def test_pairer_rejects_unknown_camera():
    p = FramePairer(["a", "b"], tolerance_ns=10)
    with pytest.raises(ValueError, match="unknown camera 'c'"):
        p.push(_F("c", 1))


@pytest.mark.parametrize("n_cameras", [2, 3, 4])
def test_free_running_cameras_at_any_phases_are_grouped(n_cameras):
    # the four-gimbal virtual rig's phases: 0, 5, 10 and 26 ms at 30 Hz (no group spans half a
    # period); random phases for every count of cameras
    period = 33_366_667
    phase_sets = [np.array([0, 5_000_000, 10_000_000, 26_000_000][:n_cameras])]
    rng = np.random.default_rng(n_cameras)
    phase_sets += [rng.uniform(0, period, n_cameras).astype(int) for _ in range(20)]
    tol = group_tolerance_ns(period * 1e-9, n_cameras)
    assert tol < period  # one frame per camera in a group
    for phases in phase_sets:
        cams = [f"cam{k}" for k in range(n_cameras)]
        p = FramePairer(cams, tolerance_ns=tol)
        groups = []
        for i in range(30):
            for k in np.argsort(phases):
                groups += p.push(_F(cams[k], int(i * period + phases[k]), i))
        assert len(groups) >= 28, (phases, len(groups))
        for g in groups:
            t = [f.t_exposure_ns for f in g]
            assert max(t) - min(t) <= tol
