"""Exception types raised by btfkit.

Every error a user can cause (a wrong config, a corrupt file, a device that
answers garbage) is raised as a subclass of :class:`BtfkitError` with a
one-line message that names the file, field or byte offset.  The CLI prints
that line and exits non-zero without a traceback.
"""


class BtfkitError(Exception):
    """Base class of all errors btfkit raises on bad input or bad state."""

    exit_code = 2


class ConfigError(BtfkitError):
    """A configuration file is missing, unparsable or fails validation."""


class DataError(BtfkitError):
    """A data file (raw capture, cube, dataset, fit) is missing or corrupt."""


class FormatError(DataError):
    """A file is not in the format it claims to be (bad header, bad size)."""


class DeviceError(BtfkitError):
    """A device (camera, light controller) failed or answered garbage."""


class FitError(BtfkitError):
    """A fit could not be done with the given data or options."""
