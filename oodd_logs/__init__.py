"""oodd-logs: find out-of-distribution dynamics in recorded episodes.

Data flow, one subpackage per stage: ``io`` (MCAP episodes) -> ``model`` (snippets, dynamics) ->
``train`` -> ``detect`` (masks, detectors, ``fit``) -> ``scan`` -> ``view`` (sidecar MCAP, Rerun)
-> ``evaluation``. :class:`Detector` (``oodd_logs.detector``) runs them from Python; it and the
other names below load on first use, so ``import oodd_logs`` stays free of torch.
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

try:
    __version__ = version("oodd-logs")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

from oodd_logs.errors import ArtifactError, ConfigError, LogFormatError, OoddError

#: name -> module it is imported from on first use
_LAZY = {
    "Detector": "oodd_logs.detector",
    "ScanResult": "oodd_logs.detector",
    "InferenceState": "oodd_logs.detect.inference",
    "Judgement": "oodd_logs.detect.inference",
    "episode_from_arrays": "oodd_logs.io.arrays",
}

__all__ = ["__version__", "OoddError", "LogFormatError", "ArtifactError", "ConfigError", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'oodd_logs' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
