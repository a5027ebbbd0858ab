"""Tip Kalman filter: smoothing, innovation gate, prediction-only bridging, re-initialisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from tracker.kalman import TipKalman

DT_NS = 10_000_000  # 100 Hz


def _truth(t_s: float) -> np.ndarray:
    # a tip slewing on a 3.5 m circle at 0.3 rad/s, 5 m in front of the cameras
    a = 0.3 * t_s
    return np.array([3.5 * np.cos(a), 5.0 + 3.5 * np.sin(a), 1.5])


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_filter_reduces_noise_on_smooth_motion(model):
    rng = np.random.default_rng(3)
    kf = TipKalman(model, max_accel_m_s2=0.5, meas_sigma_m=0.002)
    raw, filt = [], []
    for k in range(400):
        t_ns = 10**9 + k * DT_NS
        p = _truth(t_ns * 1e-9)
        z = p + rng.normal(0, 0.002, 3)
        out = kf.step(t_ns, z)
        assert out.accepted and not out.gated
        if k >= 100:  # after convergence
            raw.append(np.linalg.norm(z - p))
            filt.append(np.linalg.norm(out.position_m - p))
    raw_rms, filt_rms = np.sqrt(np.mean(np.square(raw))), np.sqrt(np.mean(np.square(filt)))
    assert filt_rms < 0.7 * raw_rms
    # the velocity estimate follows the true velocity (|v| = 1.05 m/s)
    v_true = (_truth(out.t_ns * 1e-9 + 1e-4) - _truth(out.t_ns * 1e-9 - 1e-4)) / 2e-4
    assert np.linalg.norm(out.velocity_m_s - v_true) < 0.05


def test_gate_rejects_outlier_and_keeps_state():
    rng = np.random.default_rng(4)
    kf = TipKalman("cv", max_accel_m_s2=0.5, meas_sigma_m=0.002)
    for k in range(100):
        t = 10**9 + k * DT_NS
        kf.step(t, _truth(t * 1e-9) + rng.normal(0, 0.002, 3))
    t = 10**9 + 100 * DT_NS
    before = kf.predict(t)[0]
    out = kf.step(t, _truth(t * 1e-9) + [0.0, 0.10, 0.0])  # a 10 cm jump: wrong marker
    assert out.gated and not out.accepted
    assert out.mahalanobis2 > chi2.ppf(0.9999, 3)
    np.testing.assert_allclose(out.position_m, before, atol=1e-12)
    assert kf.n_gated == 1
    # a good measurement right after passes the gate
    t += DT_NS
    out = kf.step(t, _truth(t * 1e-9) + rng.normal(0, 0.002, 3))
    assert out.accepted and out.mahalanobis2 < kf.gate_chi2


def test_predict_does_not_change_the_filter():
    kf = TipKalman("cv")
    kf.step(10**9, np.zeros(3))
    kf.step(10**9 + DT_NS, np.array([0.01, 0, 0]))
    x = kf.kf.x.copy()
    P = kf.kf.P.copy()
    p, v, cov = kf.predict(10**9 + 5 * DT_NS)
    assert np.array_equal(kf.kf.x, x) and np.array_equal(kf.kf.P, P)
    assert cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_bridging_predicts_linearly_then_drops_the_track():
    kf = TipKalman("cv", max_accel_m_s2=0.5, meas_sigma_m=0.001, max_bridge_s=1.0)
    v = np.array([0.5, -0.2, 0.1])
    for k in range(200):
        t = 10**9 + k * DT_NS
        kf.step(t, v * t * 1e-9)
    t_last = 10**9 + 199 * DT_NS
    sig_before = np.sqrt(np.trace(kf.predict(t_last)[2]))
    for k in range(1, 90):  # 0.9 s of occlusion: predict only
        t = t_last + k * DT_NS
        out = kf.step(t)
        assert not out.accepted and not out.gated
        np.testing.assert_allclose(out.position_m, v * t * 1e-9, atol=2e-3)
    assert np.sqrt(np.trace(out.cov_position_m2)) > 5 * sig_before  # uncertainty grew
    # the first measurement after 0.9 s of bridging is accepted (the prediction held)
    t = t_last + 90 * DT_NS
    out = kf.step(t, v * t * 1e-9)
    assert out.accepted
    # now 1.2 s without measurement: the track is dropped, the next measurement starts a new one
    out = kf.step(t + 1_200_000_000)
    assert out.position_m is None and kf.predict(t + 1_200_000_000) is None
    out = kf.step(t + 1_210_000_000, np.array([1.0, 2.0, 3.0]))
    assert out.initialised and np.allclose(out.position_m, [1, 2, 3])
    assert kf.n_tracks == 2


def test_reinitialises_after_consecutive_gated_measurements():
    kf = TipKalman("cv", max_accel_m_s2=0.5, meas_sigma_m=0.001, reinit_after_gated=3)
    for k in range(50):
        kf.step(10**9 + k * DT_NS, np.zeros(3))
    jumped = np.array([0.5, 0.0, 0.0])
    outs = [kf.step(10**9 + (50 + k) * DT_NS, jumped) for k in range(3)]
    assert [o.gated for o in outs] == [True, True, False]
    assert outs[-1].initialised and np.allclose(outs[-1].position_m, jumped)


def test_rejects_bad_parameters():
    with pytest.raises(ValueError, match="model must be one of"):
        TipKalman("jerk")
    with pytest.raises(ValueError, match="gate_probability"):
        TipKalman(gate_probability=1.0)


def _manoeuvre(seed=0, rate_hz=30.0, noise_m=0.0015):
    """A crane tip on a 4 m circle: slew accelerating at 0.6 rad/s^2 to 0.3 rad/s, cruising,
    stopping hard (2.4 m/s^2 at the tip: more than the filter's bound assumes), then still."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 6.0, 1 / rate_hz)
    w = np.clip(0.6 * t, 0, 0.3) - np.clip(0.6 * (t - 3.0), 0, 0.3)
    phi = np.cumsum(w) / rate_hz
    p = np.stack([4 * np.cos(phi), 4 * np.sin(phi), np.full_like(t, 3.0)], 1)
    return t, p, p + rng.normal(0, noise_m, p.shape)


@pytest.mark.parametrize("seed", [0, 1])
def test_adaptive_filter_is_no_worse_than_the_raw_measurement(seed):
    t, truth, z = _manoeuvre(seed)

    def rms(acc, adaptive):
        kf = TipKalman("cv", max_accel_m_s2=acc, meas_sigma_m=0.0015, adaptive=adaptive)
        est = np.array([kf.step(int(ti * 1e9), zi).position_m for ti, zi in zip(t, z, strict=True)])
        return float(np.sqrt(np.mean(np.sum((est - truth) ** 2, 1))))

    raw = float(np.sqrt(np.mean(np.sum((z - truth) ** 2, 1))))
    assert rms(2.0, True) <= raw  # the loop's bound (FilterConfig): the filter smooths
    assert rms(0.5, True) < 0.8 * rms(0.5, False)  # a bound too low: the innovations widen it


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_transition_and_process_noise_equal_filterpys(model):
    """The filter's F and Q, built per axis without np.kron and filterpy's block assembly, are
    filterpy's Q_discrete_white_noise (order_by_dim=False) and kron(block, I3), entry for entry."""
    from filterpy.common import Q_discrete_white_noise

    k = TipKalman(model, max_accel_m_s2=3.0, meas_sigma_m=0.001)
    for dt in (0.0, 0.01, 0.0333, 0.2, -0.005, 1.5):
        blk = [[1.0, dt], [0.0, 1.0]] if k.order == 2 else [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]
        assert np.array_equal(k._F(dt), np.kron(np.array(blk), np.eye(3)))
        Q = Q_discrete_white_noise(dim=k.order, dt=dt, var=k.max_accel_m_s2**2 * k.q_scale, block_size=3,
                                   order_by_dim=False)
        assert np.array_equal(k._Q(dt), Q)
