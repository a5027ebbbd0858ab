"""Gear backlash compensation: a play (dead-band) model replayed on the encoder stream.

The encoder sits on the motor side of the gear; the gear output follows it only once it leaves
a dead band of width ``backlash_rad`` around the output. Replaying that play operator on the
encoder angles estimates the output angle. Its start state is where the last move before the
loop left the output (:class:`tracker.config.PlayConfig`), else unknown (assumed centred): then
the estimate is right once the axis has moved one backlash in one direction; a start move
(:func:`flank_setting_moves`, commanded before the loop) makes the start flank known instead.

An axis whose gear a load holds on one flank (``AxisModel.gravity_flank``, the gravity-loaded
tilt) does not change flank on a reversal: its zero was calibrated on that flank, so its
encoder angle is the output angle and the play operator is not replayed on it.
"""

from __future__ import annotations

import math

import numpy as np


def play_offset_after_move(offset_rad: float | None, move_rad: float, backlash_rad: float) -> float | None:
    """Gear output minus encoder angle [rad] after the encoder moved ``move_rad`` (a monotonic
    move), from ``offset_rad`` before it (None: unknown), through a play (dead band) of width
    ``backlash_rad``: the output stays put until the band's edge catches it. Returns None if
    still unknown (a short move from an unknown state)."""
    half = 0.5 * float(backlash_rad)
    if half <= 0:
        return 0.0
    if offset_rad is None:
        return float(-np.sign(move_rad) * half) if abs(move_rad) > 2 * half else None
    return float(np.clip(offset_rad - move_rad, -half, half))


def backlash_per_servo(rig, backlash_rad: float | dict | None) -> dict[int, float]:
    """{servo id: backlash [rad]}: ``backlash_rad`` (one value, or per servo id, 0 for the others),
    None: each axis's ``backlash_rad`` of the rig file. A preloaded axis (``gravity_flank``) has
    no play to replay: 0."""
    axes = [a for g in rig.gimbals.values() for a in (g.pan, g.tilt)]
    b = backlash_rad
    return {a.servo_id: 0.0 if getattr(a, "gravity_flank", 0) else
            float(a.backlash_rad if b is None else b.get(a.servo_id, 0.0) if isinstance(b, dict) else b)
            for a in axes}


def flank_setting_moves(rig, present_ticks: dict[int, int], *, direction: int = 1, margin: float = 1.5) -> dict[int, int]:
    """Goal ticks {servo id: goal} that put every free axis on a known flank before the loop starts.

    A move of ``margin`` times the backlash (at least 2 ticks) in ``direction`` (tick direction)
    from ``present_ticks``, then back to the present position, would end on the opposite flank;
    this returns only the first move: command it, wait until still, and give the same move to
    :class:`tracker.config.PlayConfig` as ``last_move_ticks`` ({servo id: goal - present}).
    Preloaded axes and axes without backlash are not moved.
    """
    out = {}
    for g in rig.gimbals.values():
        for a in (g.pan, g.tilt):
            if a.servo_id not in present_ticks or a.backlash_rad <= 0 or getattr(a, "gravity_flank", 0):
                continue
            n = max(2, int(np.ceil(margin * a.backlash_rad / a.rad_per_tick)))
            out[a.servo_id] = int(present_ticks[a.servo_id]) + int(np.sign(direction)) * n
    return out


def run_flank_setting_moves(bus, rig, servo_ids, timebase, *, direction: int = 1, timeout_s: float = 3.0,
                            poll_s: float = 0.02) -> dict[int, int]:
    """Command :func:`flank_setting_moves` for ``servo_ids`` and wait until those servos are still
    (or ``timeout_s``); returns the moves {servo id: goal - present [ticks]} for
    :meth:`PlayModel.commanded_moves`. ``timebase``: ``monotonic()`` and ``sleep()`` of the run."""
    ids = sorted(servo_ids)
    if not ids:
        return {}
    present = bus.sync_read_state(ids).positions
    goals = flank_setting_moves(rig, {i: present[i] for i in ids if i in present}, direction=direction)
    if not goals:
        return {}
    bus.sync_write_goal_positions(goals)
    hist: dict[int, list[int]] = {i: [] for i in goals}
    deadline = timebase.monotonic() + timeout_s
    while timebase.monotonic() < deadline:
        timebase.sleep(poll_s)
        pos = bus.sync_read_state(list(goals)).positions
        for i in goals:
            if i in pos:
                hist[i].append(int(pos[i]))
        # arrived within the settling error and still over the last polls
        if all(len(h) >= 4 and abs(h[-1] - h[-4]) <= 2 and abs(h[-1] - goals[i]) <= 8 for i, h in hist.items()):
            break
    return {i: goals[i] - int(present[i]) for i in goals}


def gravity_torque_coefficients(model, up_world: np.ndarray) -> tuple[float, float]:
    """(A, B) with gravity's torque about ``model``'s tilt axis at tilt angle th proportional to
    ``A cos th + B sin th`` (pan at home; the pan axis is near vertical, so the pan angle hardly
    changes it), the camera centre as the centre of mass. Rodrigues' formula turns the lever
    ``c0`` into ``c0 cos th + (w x c0) sin th + w (w . c0)(1 - cos th)``, whose last term has no
    torque about ``w``: two numbers per gimbal, so the sign costs no matrix per encoder reading."""
    t = model.tilt
    w = np.asarray(t.omega, float) / np.linalg.norm(t.omega)
    g_base = -(model.T_world_gimbal[:3, :3].T @ np.asarray(up_world, float))
    c0 = model.M_gimbal_cam[:3, 3] - t.q_m
    return float(w @ np.cross(c0, g_base)), float(w @ np.cross(np.cross(w, c0), g_base))


def gravity_torque_sign(model, tilt_rad: float, up_world: np.ndarray, coefficients: tuple[float, float] | None = None) -> int:
    """Sign of gravity's torque about ``model``'s tilt axis at ``tilt_rad``
    (:func:`gravity_torque_coefficients`, or their precomputed ``coefficients``): the flank a
    preloaded tilt rests on flips where it changes (the balance angle, e.g. a camera tilted up
    past the vertical through its axis)."""
    a, b = coefficients if coefficients is not None else gravity_torque_coefficients(model, up_world)
    return int(np.sign(a * math.cos(tilt_rad) + b * math.sin(tilt_rad)))


class PlayModel:
    """The play operator of every axis of a rig (not thread-safe: the servo thread owns it).

    Parameters
    ----------
    rig : the rig (its axes: servo ids, sign, ticks per radian, calibrated backlash).
    config : :class:`tracker.config.PlayConfig`.
    """

    def __init__(self, rig, config) -> None:
        self.backlash_rad = backlash_per_servo(rig, config.backlash_rad)
        #: the loop commands flank-setting start moves for the axes whose flank is unknown
        self.flank_moves = bool(getattr(config, "flank_moves", False))
        moves = config.last_move_ticks or {}
        offsets = config.offset_rad or {}
        axes = [a for g in rig.gimbals.values() for a in (g.pan, g.tilt)]
        #: output minus encoder angle at the first reading (None: unknown, centred)
        self.start: dict[int, float | None] = {
            a.servo_id: play_offset_after_move(offsets.get(a.servo_id), a.sign * moves.get(a.servo_id, 0) * a.rad_per_tick,
                                               self.backlash_rad[a.servo_id])
            for a in axes}
        self._out: dict[int, float] = {}
        self._theta: dict[int, float] = {}
        self._axes = {a.servo_id: a for a in axes}
        # a preloaded tilt whose rig file has its dead band: its zero holds on the flank gravity
        # gives at home; past the balance angle the load holds the other flank, one backlash
        # away (AxisModel.gravity_flank: the tick direction that ends on the home flank)
        up = np.asarray(rig.T_world_crane, float)[:3, 2] if getattr(rig, "T_world_crane", None) is not None else \
            np.array([0.0, 0.0, 1.0])
        self._preload: dict[int, tuple] = {}
        if getattr(config, "gravity_balance", True):
            for g in rig.gimbals.values():
                t = g.tilt
                if getattr(t, "gravity_flank", 0) and t.backlash_rad > 0 and config.backlash_rad is None:
                    ab = gravity_torque_coefficients(g, up)
                    home = gravity_torque_sign(g, 0.0, up, ab)
                    if home:
                        self._preload[t.servo_id] = (g, up, ab, home, t.sign * t.gravity_flank * t.backlash_rad)

    def unknown_flanks(self) -> list[int]:
        """Servo ids of the free axes with backlash whose start flank is unknown (no reading yet)."""
        return [i for i, b in self.backlash_rad.items() if b > 0 and self.start.get(i) is None and i not in self._out]

    def commanded_moves(self, moves_ticks: dict[int, int]) -> None:
        """The loop commanded these start moves {servo id: goal - present [ticks]} before its first
        reading (:func:`run_flank_setting_moves`): the flank they leave engaged is the start state."""
        for i, m in moves_ticks.items():
            a = self._axes.get(i)
            if a is None or i in self._out:
                continue
            off = play_offset_after_move(self.start.get(i), a.sign * int(m) * a.rad_per_tick, self.backlash_rad[i])
            if off is not None:
                self.start[i] = off

    @property
    def active(self) -> bool:
        """Whether any axis has backlash to compensate."""
        return any(self.backlash_rad.values())

    def output_rad(self, servo_id: int, theta_rad: float) -> float:
        """The next encoder angle of ``servo_id`` -> the estimated gear output angle [rad]."""
        half = 0.5 * self.backlash_rad.get(servo_id, 0.0)
        out = self._out.get(servo_id)
        pre = self._preload.get(servo_id)
        if pre is not None:
            g, up, ab, home, jump = pre
            out = theta_rad if gravity_torque_sign(g, theta_rad, up, ab) in (0, home) else theta_rad + jump
        elif half <= 0:
            out = theta_rad
        elif out is None:
            out = theta_rad + (self.start.get(servo_id) or 0.0)
        elif theta_rad - out > half:
            out = theta_rad - half
        elif theta_rad - out < -half:
            out = theta_rad + half
        self._out[servo_id] = out
        self._theta[servo_id] = theta_rad
        return out

    def offsets_rad(self) -> dict[int, float]:
        """{servo id: estimated output minus encoder angle [rad]} at the last reading (within
        ±backlash/2; only axes with backlash that were read): the start state of a later loop on
        the same gimbals (``PlayConfig.offset_rad``)."""
        return {i: self._out[i] - self._theta[i] for i in self._theta if self.backlash_rad.get(i, 0.0) > 0}
