"""Errors a user can act on.

Every error tapkit raises for bad input is a :class:`TapkitError`: its message names the file
or value at fault and says what to do. The command line prints the message alone and exits
with status 2 (``TAPKIT_DEBUG=1`` or ``debug=true`` shows the traceback too).
"""

from __future__ import annotations


class TapkitError(Exception):
    """A problem with the user's input, configuration or environment.

    Args:
        message: what is wrong, naming the file or value.
        hint: what to do about it (printed on its own line).
    """

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        if self.hint:
            return f"{self.message}\n  hint: {self.hint}"
        return self.message


class ConfigError(TapkitError):
    """An unknown component, a bad option value, or a refused ``_target_``."""


class DataError(TapkitError):
    """A frame, mask, annotation or query file that cannot be used as given."""


class WeightsError(TapkitError):
    """A checkpoint that is missing, unreadable or of the wrong model."""


class DeviceError(TapkitError):
    """A device (e.g. CUDA) that was asked for but is not available."""
