"""oodd-logs: find out-of-distribution dynamics in recorded episodes.

Data flow, one module per stage: ``logformat`` / ``reader`` (MCAP episodes) -> ``snippets`` ->
``model`` / ``dynamics`` / ``train`` -> ``masks`` / ``detectors`` (``fit``) -> ``scan`` ->
``annotations`` (sidecar MCAP) and ``viewer`` (Rerun) -> ``metrics`` / ``evaluate``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("oodd-logs")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

from oodd_logs.errors import ArtifactError, ConfigError, LogFormatError, OoddError

__all__ = ["__version__", "OoddError", "LogFormatError", "ArtifactError", "ConfigError"]
