"""Exception types shared by every package.

The command line turns any :class:`StereotrackError` into one line on stderr and a non-zero
exit, so messages must name the bad input and what is wrong with it.
"""


class StereotrackError(Exception):
    """Base class of every error the command line reports without a traceback."""


class InputError(StereotrackError, ValueError):
    """Bad user input: a file, a spec string, a field of a rig file."""


class EstimationError(StereotrackError):
    """The data cannot determine what was asked (too few points, degenerate geometry)."""
