"""The one exception family of oodd-logs.

The CLI turns any :class:`OoddError` into a one-line message and exit code 1, so every
error a user can act on is raised as one of these, with the file and the problem in its text.
"""

from __future__ import annotations

__all__ = ["OoddError", "LogFormatError", "ArtifactError", "ConfigError"]


class OoddError(Exception):
    """Base class for errors a user can act on."""


class LogFormatError(OoddError):
    """A log file cannot be read as an episode log (not MCAP, no episode topic, ...)."""


class ArtifactError(OoddError):
    """A model artifact is missing, not an artifact, or from an incompatible version."""


class ConfigError(OoddError):
    """An option or combination of options is invalid."""
