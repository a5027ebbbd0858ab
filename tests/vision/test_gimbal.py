import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vision.gimbal import TICKS_PER_MOTOR_TURN, AxisModel, GimbalModel
from vision.transforms import apply_T, exp_so3, invert_T, look_at, make_T

ticks = st.integers(-(2**31), 2**31 - 1)  # signed 32-bit extended-position values


@settings(max_examples=200, deadline=None)
@given(t=ticks, zero=st.floats(-1e6, 1e6), sign=st.sampled_from([1, -1]), gear=st.sampled_from([1.0, 3.0, 4.5]))
def test_ticks_rad_round_trip_including_negative_multi_turn(t, zero, sign, gear):
    ax = AxisModel(servo_id=1, omega=[0, 0, 1], q_m=[0, 0, 0], zero_ticks=zero, sign=sign, gear_ratio=gear)
    th = ax.ticks_to_rad(t)
    assert th == pytest.approx(sign * (t - zero) * 2 * np.pi / (TICKS_PER_MOTOR_TURN * gear), rel=1e-12, abs=1e-12)
    assert int(ax.rad_to_ticks(th)) == t


def test_ticks_to_rad_examples_and_arrays():
    ax = AxisModel(servo_id=3, omega=[0, 0, 1], q_m=[0, 0, 0], zero_ticks=2048, sign=-1, gear_ratio=3.0)
    # One gimbal revolution = gear_ratio motor turns.
    assert ax.ticks_to_rad(2048 + 3 * 4096) == pytest.approx(-2 * np.pi)
    assert ax.ticks_to_rad(2048 - 3 * 4096 * 5) == pytest.approx(10 * np.pi)  # negative multi-turn ticks
    assert ax.ticks_to_rad(2048) == 0.0
    arr = np.array([-100000, -1, 0, 2048, 99999])
    assert np.array_equal(ax.rad_to_ticks(ax.ticks_to_rad(arr)), arr)
    assert ax.rad_to_ticks(ax.ticks_to_rad(arr)).dtype == np.int64
    assert ax.rad_per_tick == pytest.approx(2 * np.pi / 12288)
    assert ax.clip(10.0) == np.pi and ax.clip(-10.0) == -np.pi


def test_axis_model_validation():
    with pytest.raises(ValueError, match="sign must be"):
        AxisModel(servo_id=1, omega=[0, 0, 1], q_m=[0, 0, 0], sign=0)
    with pytest.raises(ValueError, match="gear_ratio must be positive"):
        AxisModel(servo_id=1, omega=[0, 0, 1], q_m=[0, 0, 0], gear_ratio=0)
    with pytest.raises(ValueError, match="omega must be non-zero"):
        AxisModel(servo_id=1, omega=[0, 0, 0], q_m=[0, 0, 0])
    with pytest.raises(ValueError, match="limits_rad"):
        AxisModel(servo_id=1, omega=[0, 0, 1], q_m=[0, 0, 0], limits_rad=(1.0, -1.0))
    ax = AxisModel(servo_id=1, omega=[0, 0, 2], q_m=[1, 2, 3])
    assert np.allclose(ax.omega, [0, 0, 1])  # normalised
    assert AxisModel(**ax.to_dict()).to_dict() == ax.to_dict()


def make_gimbal():
    # Axes not perpendicular, not intersecting, and not through the base origin; camera off both.
    pan = AxisModel(servo_id=1, omega=[0.01, -0.02, 1.0], q_m=[0.03, -0.01, 0.0], zero_ticks=100, gear_ratio=3.0)
    tilt = AxisModel(servo_id=2, omega=[1.0, 0.03, 0.01], q_m=[0.0, 0.02, 0.12], zero_ticks=-50, sign=-1, gear_ratio=3.0)
    M = make_T(exp_so3([0.02, -0.01, 0.03]) @ look_at([0, 0, 0], [0, 1, 0])[:3, :3], [0.01, 0.05, 0.15])
    T_wg = make_T(exp_so3([0, 0, 0.4]), [4.0, 0.0, 1.2])
    return GimbalModel(camera="cam0", pan=pan, tilt=tilt, M_gimbal_cam=M, T_world_gimbal=T_wg)


def test_pose_at_zero_angles_is_home_pose():
    g = make_gimbal()
    assert np.allclose(g.T_gimbal_cam(0.0, 0.0), g.M_gimbal_cam, atol=1e-15)
    assert np.allclose(g.T_world_cam(0.0, 0.0), g.T_world_gimbal @ g.M_gimbal_cam)
    pan, tilt = g.angles_from_ticks(100, -50)  # encoder zeros
    assert pan == 0 and tilt == 0


def rotate_about(omega, q, th, p):
    """Rotate points p about the line through q with direction omega by th (independent of POE)."""
    R = exp_so3(np.asarray(omega) / np.linalg.norm(omega) * th)
    return (np.asarray(p) - q) @ R.T + q


def test_pan_rotates_the_camera_about_the_pan_axis_through_q():
    g = make_gimbal()
    c0 = g.M_gimbal_cam[:3, 3]
    for th in (-2.0, 0.3, 1.5):
        T = g.T_gimbal_cam(th, 0.0)
        assert np.allclose(T[:3, 3], rotate_about(g.pan.omega, g.pan.q_m, th, c0), atol=1e-12)
        # The distance of the camera centre from the axis line is preserved (a circle about q).
        def dist(c):
            r = c - g.pan.q_m
            return np.linalg.norm(r - (r @ g.pan.omega) * g.pan.omega)
        assert dist(T[:3, 3]) == pytest.approx(dist(c0), abs=1e-12)
        # Points on the pan axis are fixed by the pan motion.
        x = g.pan.q_m + 0.7 * g.pan.omega
        assert np.allclose(apply_T(T @ invert_T(g.M_gimbal_cam), x), x, atol=1e-12)


def test_tilt_then_pan_equals_independent_construction():
    # Space-frame POE: the tilt axis is given at home and is carried along by the pan.
    g = make_gimbal()
    pan, tilt = 0.8, -0.4
    T = g.T_gimbal_cam(pan, tilt)
    frame = np.r_[[g.M_gimbal_cam[:3, 3]], (g.M_gimbal_cam[:3, 3] + g.M_gimbal_cam[:3, :3].T).reshape(3, 3)]
    moved = rotate_about(g.pan.omega, g.pan.q_m, pan, rotate_about(g.tilt.omega, g.tilt.q_m, tilt, frame))
    assert np.allclose(T[:3, 3], moved[0], atol=1e-12)
    assert np.allclose(T[:3, :3], (moved[1:] - moved[0]).T, atol=1e-12)


def test_batched_angles_and_world_pose():
    g = make_gimbal()
    pan = np.linspace(-1, 1, 5)
    tilt = np.linspace(0.5, -0.5, 5)
    T = g.T_world_cam(pan, tilt)
    assert T.shape == (5, 4, 4)
    for k in range(5):
        assert np.allclose(T[k], g.T_world_gimbal @ g.T_gimbal_cam(pan[k], tilt[k]))


def test_scalar_pose_in_closed_form_equals_the_batched_product_of_exponentials():
    """The scalar pose (closed-form Rodrigues per axis, the tracker's hot path) and the general
    batched exp_se3 path of the same model give the same matrix, also with tilted, offset axes."""
    rng = np.random.default_rng(5)
    m = make_gimbal()
    m.pan.omega = np.array([0.01, -0.02, 1.0]) / np.linalg.norm([0.01, -0.02, 1.0])
    m.pan.q_m = np.array([0.003, -0.002, 0.01])
    angles = rng.uniform(-3, 3, (20, 2))
    batched = m.T_world_cam(angles[:, 0], angles[:, 1])
    assert batched.shape == (20, 4, 4)
    for k, (pan, tilt) in enumerate(angles):
        T = m.T_world_cam(float(pan), float(tilt))
        assert np.abs(T - batched[k]).max() < 1e-12
        assert np.abs(T[:3, :3] @ T[:3, :3].T - np.eye(3)).max() < 1e-12
    # a quarter turn of the pan axis turns the camera by a quarter turn
    R0, R1 = m.T_gimbal_cam(0.0, 0.0)[:3, :3], m.T_gimbal_cam(np.pi / 2, 0.0)[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R1 @ R0.T) - 1) / 2, -1, 1))) == pytest.approx(90.0, abs=1e-9)


def test_cached_pose_basis_follows_changes_of_the_model():
    """The scalar pose is a cached bilinear form of the model's numbers: changing an axis in
    place or replacing an array must change the pose (compared with the batched path)."""
    m = make_gimbal()
    before = m.T_world_cam(0.3, -0.2)
    m.tilt.q_m[1] += 0.02  # in place
    m.T_world_gimbal = make_T(exp_so3([0.0, 0.0, 0.4]), [1.0, 2.0, 0.5])  # replaced
    after = m.T_world_cam(0.3, -0.2)
    assert np.abs(after - before).max() > 0.01
    assert np.abs(after - m.T_world_cam(np.array([0.3]), np.array([-0.2]))[0]).max() < 1e-12


def test_pose_and_axes_are_the_screw_axes_in_the_world():
    """pose_and_axes: the pose of T_world_cam, and axes (ω, q) such that turning an axis by dθ
    moves the camera centre by ω × (c - q) dθ (central differences) and turns it about ω."""
    m = make_gimbal()
    m.pan.omega = np.array([0.01, -0.02, 1.0]) / np.linalg.norm([0.01, -0.02, 1.0])
    m.pan.q_m = np.array([0.003, -0.002, 0.01])
    m.T_world_gimbal = make_T(exp_so3([0.1, -0.2, 0.7]), [1.0, -2.0, 0.5])
    pan, tilt, h = 0.7, -0.4, 1e-6
    T, om, q = m.pose_and_axes(pan, tilt)
    assert np.abs(T - m.T_world_cam(pan, tilt)).max() < 1e-14
    assert np.allclose(np.linalg.norm(om, axis=1), 1.0, atol=1e-12)
    for j, (dp, dt) in enumerate(((h, 0.0), (0.0, h))):
        Tp, Tm = m.T_world_cam(pan + dp, tilt + dt), m.T_world_cam(pan - dp, tilt - dt)
        dc = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        assert np.abs(dc - np.cross(om[j], T[:3, 3] - q[j])).max() < 1e-8
        dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T[:3, :3].T  # [ω]x
        assert np.abs(np.array([dR[2, 1], dR[0, 2], dR[1, 0]]) - om[j]).max() < 1e-8


@pytest.mark.parametrize("harmonics", [0, 2, 5])
def test_scalar_tick_conversions_equal_the_array_path(harmonics):
    """One reading at a time (the servo thread: plain floats) gives the array path's numbers,
    with the horn's harmonics and the gear's once-per-turn term, both ways."""
    rng = np.random.default_rng(harmonics)
    a = AxisModel(1, [0, 0, 1], [0, 0, 0], zero_ticks=123.4, sign=-1, gear_ratio=3.0,
                  encoder_fourier_ticks=rng.normal(0, 2, (harmonics, 2)).tolist(),
                  gear_fourier_ticks=rng.normal(0, 1, 2).tolist() if harmonics else [])
    ticks = rng.integers(-40000, 40000, 500)
    np.testing.assert_allclose([a.ticks_to_rad(int(t)) for t in ticks], a.ticks_to_rad(ticks.astype(float)),
                               rtol=1e-15, atol=1e-15)
    ang = rng.uniform(-3, 3, 500)
    assert np.array_equal([a.rad_to_ticks(float(x)) for x in ang], a.rad_to_ticks(ang))
