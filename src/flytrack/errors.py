"""The errors flytrack raises on bad input.

Every message names the argument or file, what was expected and what arrived. The
command line turns a :class:`FlytrackError` into one line on stderr and exit code 2.
"""


class FlytrackError(Exception):
    """Base class of every error flytrack raises on purpose."""


class InputError(FlytrackError, ValueError):
    """An argument or array that does not have the expected form."""


class CalibrationError(FlytrackError):
    """A calibration file or camera model that cannot be used."""


class RecordingError(FlytrackError):
    """A recording on disk (recording.toml, frames, init points) that cannot be used."""


class OutputExistsError(FlytrackError):
    """An output that already exists and was not asked to be replaced."""
