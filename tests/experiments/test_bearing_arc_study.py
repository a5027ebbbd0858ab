"""The Table IV arc study: which circle-fit errors reach d = X1 - X2, and when the arc's width matters."""

import numpy as np

from experiments.bearing_arc_study import displacement_errors_mm


def test_common_errors_cancel_and_width_matters_only_off_centre():
    for half in (56.0, 80.0):
        # Noise and an end bias both plates share: d stays within a few hundredths of a mm.
        assert abs(displacement_errors_mm(half, 0.0, 0.3, 0.3, trials=5).mean()) < 0.02
        # A bias that differs between the plates cancels on an arc centred on the front...
        assert abs(displacement_errors_mm(half, 0.0, 0.3, 0.43, trials=5).mean()) < 0.02
    # ...but not on an arc seen off-centre, and there the narrower arc does worse.
    wide = displacement_errors_mm(80.0, 20.0, 0.3, 0.43, trials=5).mean()
    narrow = displacement_errors_mm(56.0, 20.0, 0.3, 0.43, trials=5).mean()
    assert narrow < wide < -0.04
    assert np.isfinite([wide, narrow]).all()
