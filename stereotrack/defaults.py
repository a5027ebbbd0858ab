"""Defaults the command line resolves before calling the packages."""

from __future__ import annotations

from pathlib import Path

import calibration

#: The virtual rig calibrated by ``stereotrack calibrate all --sim`` and shipped with the code
#: (its first line names the command that regenerates it). ``track`` and the experiments use it
#: on the virtual rig unless ``--rig`` says otherwise.
CALIBRATED_VIRTUAL_RIG = Path(calibration.__file__).with_name("virtual_rig_calibrated.yaml")


def virtual_rig_file(rig_arg: str | None) -> str | None:
    """``--rig`` on the virtual rig: a path, 'truth'/'simulator-truth' (None: the truth rig), or
    unset (the shipped calibrated rig when present)."""
    if rig_arg in ("truth", "simulator-truth"):
        return None
    if rig_arg:
        return rig_arg
    return str(CALIBRATED_VIRTUAL_RIG) if CALIBRATED_VIRTUAL_RIG.is_file() else None
