"""The one exception hierarchy of the package.

Every error caused by the user's input (a capture, a checkpoint, a config, an option, an output
folder) is a :class:`SimpleReconError` whose message names the file or option and what is wrong.
Library code raises these kinds; only the command line turns them into a one-line message and
exit code 2. The kinds also derive from ``ValueError`` (as they did before this hierarchy) so
callers that caught ``ValueError`` keep working.
"""

from __future__ import annotations

__all__ = [
    "SimpleReconError",
    "UserError",
    "ScanError",
    "CheckpointError",
    "ConfigError",
    "OutputError",
    "WeightsUnavailable",
    "FrameDroppedWarning",
    "SimpleReconWarning",
]


class SimpleReconError(Exception):
    """Root of the package's errors; the message is one line naming the file or option at fault."""


class UserError(SimpleReconError, ValueError):
    """A bad option or argument value (command-line flag, keyword argument)."""


class ScanError(SimpleReconError, ValueError):
    """A capture that cannot be used; the message names the file and the problem."""


class CheckpointError(SimpleReconError, ValueError):
    """A weights file that cannot be read or does not fit the architecture."""


class ConfigError(SimpleReconError, ValueError):
    """A configuration value of the wrong type or range, or an unknown key."""


class OutputError(SimpleReconError, OSError):
    """An output folder or file that cannot be written."""


class WeightsUnavailable(SimpleReconError, RuntimeError):
    """Weights a step needs (e.g. ImageNet initialisation) are not installed."""


class SimpleReconWarning(UserWarning):
    """Root of the package's warnings: a questionable input, with the fix in the message."""


class FrameDroppedWarning(SimpleReconWarning):
    """A single frame of a scan was unusable and has been excluded."""
