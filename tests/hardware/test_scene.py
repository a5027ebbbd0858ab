"""The virtual crane scene: crane kinematics against seed 002 Table 2, motions, placements."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware.sim.scene import (
    TABLE2_BOOM_DEG,
    TABLE2_RADIUS_MM,
    BoomMotion,
    Crane,
    CraneGeometry,
    CraneState,
    ProtocolMotion,
    Scene,
    SlewMotion,
    length_bar_geometry,
    length_bar_pose,
    motion_from_dict,
    pattern_in_front_of,
    pose_from_spec,
)
from vision.transforms import apply_T, invert_T, make_T


class _Board:
    """Minimal board double: markers in a row on z = 0 (the geometry the placement code needs)."""

    def __init__(self, n: int = 3, side: float = 0.1, gap: float = 0.05):
        self.n, self.side, self.gap = n, side, gap
        self.marker_ids = list(range(n))
        self.tip_point_m = np.array([gap + side / 2, gap + side / 2, 0.0])

    def corners_board_m(self, i):
        x0, y0, s = self.gap + i * (self.side + self.gap), self.gap, self.side
        return np.array([[x0, y0, 0], [x0 + s, y0, 0], [x0 + s, y0 + s, 0], [x0, y0 + s, 0]], float)

    def all_corners(self):
        return np.array(self.marker_ids), np.array([self.corners_board_m(i) for i in self.marker_ids])

    def targets(self, px_per_m=4000):
        return []


class _Clock:
    def __init__(self, t=0):
        self.t = t

    def __call__(self):
        return self.t


GEOM = CraneGeometry()
T_WC = pose_from_spec({"position_m": [0.3, -2.5, 0.1], "rotvec_deg": [0.25, -0.15, 90.0]})


def test_tip_radius_reproduces_table2_reference_radii():
    r_mm = GEOM.radius_m(np.deg2rad(TABLE2_BOOM_DEG)) * 1e3
    # the fitted rigid arm: every one of the 16 reference radii within 2 mm (0.06 %)
    assert np.max(np.abs(r_mm - TABLE2_RADIUS_MM)) < 2.0
    # over the measured boom angles the tip stays 2.68-3.84 m from the slewing axis; the peak
    # radius is near 77 deg, as in the table
    b = np.deg2rad(np.linspace(47.25, 121.2, 300))
    r = GEOM.radius_m(b)
    assert 2.68 < r.min() and r.max() < 3.84
    assert np.rad2deg(b[np.argmax(r)]) == pytest.approx(77.0, abs=1.0)


@settings(max_examples=50, deadline=None)
@given(slew=st.floats(-2.9, 2.9), boom=st.floats(0.8, 2.15))
def test_tip_in_world_is_on_the_slewing_circle(slew, boom):
    crane = Crane(GEOM, T_WC, _Board(), clock=_Clock())
    s = CraneState(slew, boom)
    p_crane = apply_T(invert_T(T_WC), crane.tip_world_m(state=s))
    assert np.hypot(p_crane[0], p_crane[1]) == pytest.approx(float(GEOM.radius_m(boom)), abs=1e-9)
    assert p_crane[2] == pytest.approx(float(GEOM.height_m(boom)), abs=1e-9)
    assert np.arctan2(p_crane[1], p_crane[0]) == pytest.approx(slew, abs=1e-9)
    # the board's tip point lands exactly on the tip
    b = crane.board
    assert np.allclose(apply_T(crane.T_world_board(state=s), b.tip_point_m), crane.tip_world_m(state=s), atol=1e-12)
    # hanging board: its rows (board y) point straight down the slewing axis, its front faces the axis
    R = (invert_T(T_WC) @ crane.T_world_board(state=s))[:3, :3]
    assert np.allclose(R[:, 1], [0, 0, -1], atol=1e-12)
    radial = np.array([np.cos(slew), np.sin(slew), 0.0])
    assert np.allclose(R[:, 2], radial, atol=1e-12)


def test_boom_mounted_board_pitches_with_the_boom():
    g = CraneGeometry(board_mount="boom")
    R0 = g.R_crane_board(CraneState(0.0, g.arm_angle_offset_rad))
    R1 = g.R_crane_board(CraneState(0.0, g.arm_angle_offset_rad + 0.3))
    # board z (away from the viewer at the axis) tilts up by the boom change
    assert np.arcsin(R1[2, 2]) == pytest.approx(0.3, abs=1e-12)
    assert np.allclose(R0[:, 1], [0, 0, -1])


def test_slew_motion_sweeps_plus_minus_60_in_20_s():
    m = SlewMotion(boom_rad=np.deg2rad(77), amplitude_rad=np.deg2rad(60), sweep_s=20.0, t0_ns=1_000)
    s = lambda t_s: np.rad2deg(m.state(1_000 + int(t_s * 1e9)).slew_rad)  # noqa: E731
    assert s(0) == pytest.approx(0.0, abs=1e-9)
    assert s(10) == pytest.approx(60.0, abs=1e-9)  # first reversal
    assert s(30) == pytest.approx(-60.0, abs=1e-9)  # one full sweep (+60 -> -60) in 20 s
    t = np.linspace(0, 40, 4001)
    vals = np.array([s(x) for x in t])
    assert vals.max() <= 60 + 1e-9 and vals.min() >= -60 - 1e-9
    # between reversals the speed is near constant: ~ 120 deg / 20 s
    v = np.gradient(vals, t)
    mid = (t > 12) & (t < 28)
    assert np.median(np.abs(v[mid])) == pytest.approx(6.0, rel=0.1)
    assert m.state(1_000 + int(5e9)).boom_rad == pytest.approx(np.deg2rad(77))


def test_boom_motion_range():
    m = BoomMotion(slew_rad=0.2, low_rad=np.deg2rad(50), high_rad=np.deg2rad(120), sweep_s=10.0)
    vals = np.rad2deg([m.state(int(t * 1e9)).boom_rad for t in np.linspace(0, 20, 2001)])
    assert vals.max() == pytest.approx(120, abs=1e-6) and vals.min() == pytest.approx(50, abs=1e-6)


def test_motion_history_answers_past_times():
    clock = _Clock(0)
    crane = Crane(GEOM, T_WC, _Board(), SlewMotion(boom_rad=1.3), clock=clock)
    past = crane.state(int(4e9))
    clock.t = int(5e9)
    crane.set_state(0.5, 1.0)
    assert crane.state(int(4e9)) == past  # a frame exposed before the change still sees the old motion
    assert crane.state(int(6e9)) == CraneState(0.5, 1.0)
    crane.set_state(10.0, 10.0)  # clipped to the limits
    s = crane.state()
    assert s.slew_rad == pytest.approx(GEOM.slew_limits_rad[1]) and s.boom_rad == pytest.approx(GEOM.boom_limits_rad[1])


@pytest.mark.parametrize("orientation", ["horizontal", "vertical"])
@pytest.mark.parametrize("angle_deg", [-80, -16, 0, 48, 80])
def test_length_bar_placement(angle_deg, orientation):
    bar = _Board(3, 0.08, 0.5)
    mid = np.array([0.0, -4.0, 1.0])
    T = length_bar_pose(bar, mid, np.deg2rad(angle_deg), radius_m=4.0, height_m=0.2, orientation=orientation)
    c_b, u_b = length_bar_geometry(bar)
    c_w = apply_T(T, c_b)
    a = np.deg2rad(angle_deg)
    assert np.allclose(c_w, [4 * np.sin(a), -4 + 4 * np.cos(a), 0.2], atol=1e-12)
    u_w = T[:3, :3] @ u_b
    if orientation == "horizontal":
        assert abs(u_w[2]) < 1e-12
        assert abs(u_w @ np.array([np.sin(a), np.cos(a), 0])) < 1e-12  # across the line of sight
    else:
        assert np.allclose(np.abs(u_w), [0, 0, 1], atol=1e-12)
    # the markers face the midpoint: the viewer is on the board's -z side
    front = -T[:3, 2]
    to_mid = np.array([mid[0] - c_w[0], mid[1] - c_w[1], 0.0])
    assert front @ to_mid / np.linalg.norm(to_mid) == pytest.approx(1.0, abs=1e-12)


def test_pattern_in_front_of_gimbal():
    b = _Board(5, 0.2, 0.05)
    T_wg = pose_from_spec({"position_m": [-2, -4, 1], "rotvec_deg": [0, 0, -6]})
    T = pattern_in_front_of(b, T_wg, distance_m=2.0, height_m=0.17)
    _, corners = b.all_corners()
    centre_g = apply_T(invert_T(T_wg) @ T, corners.reshape(-1, 3).mean(0))
    assert np.allclose(centre_g, [0, 2.0, 0.17], atol=1e-12)
    assert np.allclose((invert_T(T_wg) @ T)[:3, 2], [0, 1, 0])  # board z points away from the gimbal
    # off to the left and up: still facing the point it is placed around
    T = pattern_in_front_of(b, T_wg, distance_m=2.0, height_m=0.17, azimuth_rad=0.5, elevation_rad=0.3)
    T_g = invert_T(T_wg) @ T
    centre_g = apply_T(T_g, corners.reshape(-1, 3).mean(0))
    d = np.array([-np.sin(0.5) * np.cos(0.3), np.cos(0.5) * np.cos(0.3), np.sin(0.3)])
    assert np.allclose(centre_g, [0, 0, 0.17] + 2.0 * d, atol=1e-12)
    assert np.allclose(T_g[:3, 2], d, atol=1e-12)
    assert abs(T_g[2, 0]) < 1e-12  # rows stay in the vertical plane: board x horizontal


def test_scene_presence_and_occlusion():
    clock = _Clock(0)
    scene = Scene(clock=clock)

    class B(_Board):
        def targets(self, px_per_m=4000):
            return [type("T", (), {"T_board_target": np.eye(4), "size_m": (1.0, 1.0)})()] * 2

    scene.add("a", B(), make_T(t=[1, 2, 3]))
    scene.add("b", B(), lambda t: make_T(t=[0, 0, t * 1e-9]), present=False)
    assert len(scene.items_world(0)) == 2
    scene.set_present("b", True)
    items = scene.items_world(int(2e9))
    assert len(items) == 4 and items[-1][1][2, 3] == pytest.approx(2.0)
    scene.occlude("a", 1.0)
    assert len(scene.items_world(int(0.5e9))) == 2
    assert len(scene.items_world(int(1.0e9))) == 4
    over = scene.items_world_over(int(2e9), [int(1e9), int(3e9)])
    assert [T[2, 3] for T in over[-1][1]] == pytest.approx([1.0, 3.0])
    with pytest.raises(KeyError, match="no scene object 'c'"):
        scene.set_present("c", True)


def test_protocol_motion_reproduces_the_seed_experiment():
    m = motion_from_dict({"kind": "protocol", "sweep_s": 20.0, "lift_s": 3.0}, t0_ns=0)
    assert isinstance(m, ProtocolMotion) and len(m.boom_angles_rad) == 16
    ns = lambda t_s: int(t_s * 1e9)  # noqa: E731
    for i, boom in enumerate(np.deg2rad(TABLE2_BOOM_DEG)):
        t_start = i * 23.0
        a, b = m.state(ns(t_start)), m.state(ns(t_start + 20.0))
        assert a.boom_rad == pytest.approx(boom) and b.boom_rad == pytest.approx(boom)
        sgn = 1 if i % 2 == 0 else -1
        assert np.rad2deg(a.slew_rad) == pytest.approx(-60 * sgn) and np.rad2deg(b.slew_rad) == pytest.approx(60 * sgn)
        assert m.segment(ns(t_start + 10.0)) == (i, "sweep")
        # constant slewing speed in the middle of the sweep: 120 deg / (20 - 0.5) s
        v = (m.state(ns(t_start + 11.0)).slew_rad - m.state(ns(t_start + 9.0)).slew_rad) / 2.0
        assert np.rad2deg(abs(v)) == pytest.approx(120 / 19.5, rel=1e-9)
        if i < 15:
            assert m.segment(ns(t_start + 21.5)) == (i, "lift")
    assert m.segment(ns(m.duration_s + 1)) == (15, "done")
    # continuous everywhere (no jumps at the segment boundaries)
    t = np.arange(0, m.duration_s + 2, 0.01)
    st_ = np.array([[m.state(ns(x)).slew_rad, m.state(ns(x)).boom_rad] for x in t])
    assert np.abs(np.diff(st_, axis=0)).max() < np.deg2rad(0.2)
