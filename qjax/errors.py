"""The errors qjax raises for its users: one hierarchy, told apart by type, never by message.

Every one carries a single line that names the file, the key or the folder and what would be
accepted; the CLI prints it as ``qjax: error: ...`` and exits with the type's ``exit_code``,
without a traceback. This module imports nothing, so every layer may use it.
"""

from __future__ import annotations


class QjaxError(Exception):
    """Base of qjax's user-facing errors."""

    exit_code = 2


class ConfigError(QjaxError, ValueError):
    """A bad config, sweep or tune file, option or value: the message names the key and the
    allowed values (also a ``ValueError``, for callers that catch that)."""


class HorizonTooShort(ConfigError):
    """A horizon, given over a file's own, too short for what the file sets (an event after its
    last control period, a trace interval or a window longer than the flight): ``least``, the
    shortest horizon the file takes; ``reason``, what refused the one given."""

    def __init__(self, message: str, least: float, reason: str):
        super().__init__(message)
        self.least, self.reason = least, reason


class PrecisionError(ConfigError):
    """A float64 config while JAX's 64-bit mode is off: a process-wide switch that qjax never
    flips as a side effect; call :func:`qjax.enable_x64` first (the CLI does, when asked)."""


class FolderError(QjaxError):
    """A sweep folder that cannot be used as asked (another sweep's, corrupt, incomplete)."""


class FolderBusy(FolderError):
    """Another qjax process holds the folder's lock."""


class ChunksMissing(FolderError):
    """A merge was asked for while some chunks of the sweep are not computed yet."""


class DiskFull(QjaxError):
    """No space left for a file: the message names the folder, the size and the free space."""


class LawError(QjaxError):
    """A control law that breaks the :class:`~qjax.LawSpec` contract: one of its functions
    raised while the rollout was traced, or returned what the rollout cannot use (see
    :mod:`qjax.controllers.contract`). The message names the law, the function, what was
    expected and the line of the law's code where it failed."""
