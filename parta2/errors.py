"""Exceptions that carry a message meant for the user.

The CLI prints these without a traceback and exits non-zero. Anything else
escaping is a bug in parta2.
"""


class Parta2Error(Exception):
    """Base class of every user-facing parta2 error."""


class DataFormatError(Parta2Error, ValueError):
    """A data file (point cloud, label, calibration, split) is malformed.

    The message names the file and, for text files, the 1-based line number.
    """


class ConfigError(Parta2Error, ValueError):
    """A configuration file or ``--set`` override is invalid (unknown key, bad type)."""


class CheckpointError(Parta2Error):
    """A checkpoint is missing, truncated or does not match the model."""
