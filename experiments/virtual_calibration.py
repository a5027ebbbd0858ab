"""The calibration procedure on the virtual rig: a :class:`calibration.procedure.CalibrationSession`
on the simulator's bus and cameras, staged by the simulated technician
(:class:`hardware.sim.operator.SimStage`), scored against the simulator's truth after every
estimate is made (``stereotrack calibrate ... --sim``).
"""

from __future__ import annotations

from calibration.procedure import PROFILE, CalibrationSession, ProcedureResult, ProcedureSettings
from hardware.rig import Rig


def virtual_session(settings: ProcedureSettings | None = None, *, rig_yaml=None, initial: Rig | None = None,
                    lockstep: bool = False, **kw) -> tuple[CalibrationSession, object]:
    """(session, virtual rig): the virtual rig started for calibration and a session on it; the
    session's ``close()`` stops the virtual rig. The virtual rig is for scoring only
    (``virtual_rig.truth_rig()`` after the estimates). ``lockstep``: on simulated time
    (``--clock sim``: deterministic, independent of the machine's load)."""
    from hardware.sim.operator import open_for_calibration

    s = settings or ProcedureSettings()
    from experiments.lockstep import camera_phases_s

    cal = open_for_calibration(rig_yaml, frame_rate_hz=s.frame_rate_hz, profile=PROFILE,
                               lockstep_phases=camera_phases_s if lockstep else None)
    if lockstep:  # every wait and bus read on the simulated clock; a sync read takes ~1 ms on the wire
        kw = {"timebase": cal.clock, "poll_cost_s": 1e-3, **kw}
    try:
        sess = CalibrationSession(cal.bus, cal.cameras, cal.stage, settings=s, initial=initial,
                                  closer=cal.close, baudrate=cal.virtual_rig.bus_baudrate, rig_name="virtual-rig", **kw)
    except BaseException:
        cal.close()
        raise
    return sess, cal.virtual_rig


def calibrate_virtual_rig(settings: ProcedureSettings | None = None, *, seed: int = 0, show_progress: bool = True,
                          rig_yaml=None, log=None) -> ProcedureResult:
    """Steps 1-4 and the joint refinement on the virtual rig; the simulator's truth rig is read
    only after every estimate, into ``result.truth_rig``."""
    sess, virtual_rig = virtual_session(settings, rig_yaml=rig_yaml, show_progress=show_progress, seed=seed, log=log)
    try:
        sess.step1()
        sess.step2()
        sess.step3()
        sess.refine()
        sess.step4()
        res = sess.result("all")
        res.truth_rig = virtual_rig.truth_rig()
    finally:
        sess.close()
    return res


def resting_flank_offset_rad(servo, zero_phys_ticks: float) -> float:
    """Where a gravity-loaded gear's output rests at home relative to the middle of its dead band
    [rad, servo output direction]: half the dead band towards gravity's pull (0 without a load)."""
    import numpy as np

    gear = servo.gear
    if gear.gravity_accel_fn is None or not gear.backlash_rad:
        return 0.0
    return 0.5 * gear.backlash_rad * float(np.sign(gear.gravity_accel_fn(gear.input_rad(float(zero_phys_ticks)))))


def truth_with_error_models(virtual_rig):
    """(truth rig with the true error models on its axes, the drawn imperfections); scoring only,
    after every estimate.

    On each axis: the once-per-horn-turn error (encoder and pinion) and the gimbal gear's
    eccentricity. A gravity-loaded axis's zero is moved to the flank its output rests on at home
    (the truth's geometry has it in the middle of the dead band): at rest the angle of a reading
    is then the physical one, as the rig file's convention for a preloaded axis has it (its zero
    on the loaded flank). Without it a preloaded tilt's half dead band (0.07-0.09 deg here) shows
    as an error of the tilt zero and of the pan axis's direction in the camera frame."""
    from calibration.scoring import true_gear_error_ticks, true_periodic_error_ticks
    from hardware.sim.virtual_rig import _encoder_offset_ticks

    truth = virtual_rig.truth_rig()
    imperf = virtual_rig.imperfections_truth()
    for name, tg in virtual_rig.gimbals.items():
        for ax, servo, zero_phys in ((truth.gimbals[name].pan, tg.pan_servo, tg.model.pan.zero_ticks),
                                     (truth.gimbals[name].tilt, tg.tilt_servo, tg.model.tilt.zero_ticks)):
            ax.encoder_fourier_ticks = true_periodic_error_ticks(imperf["servos"][str(ax.servo_id)],
                                                                  _encoder_offset_ticks(servo))
            ax.gear_fourier_ticks = true_gear_error_ticks(imperf["servos"][str(ax.servo_id)],
                                                          _encoder_offset_ticks(servo))
            # theta = sign (p - E - zero) rpt; the output at rest is off the dead band's middle by o
            ax.zero_ticks -= resting_flank_offset_rad(servo, zero_phys) / ax.rad_per_tick
    return truth, imperf
