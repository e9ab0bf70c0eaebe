"""The one error type raised by the numpy core."""


class OrientrackError(ValueError):
    """Bad input to an orientrack_ros function: the message names the argument."""
