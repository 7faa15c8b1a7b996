"""Which number format the model runs in: ``fp32``, or ``bf16`` where the hardware has bf16 units.

A fitted model records the precision its masks and intervals were fitted at
(:attr:`oodd_logs.detect.inference.InferenceState.precision`), because the errors, and so the
intervals, depend on it. Scans use that precision unless told otherwise; a CPU without bf16 units
(AMX or AVX-512-bf16) runs bf16 only by slow emulation, so there it falls back to fp32.
"""

from __future__ import annotations

import functools

from oodd_logs.errors import ConfigError

__all__ = ["PRECISIONS", "bf16_units", "check_precision", "resolve_precision"]

#: the precisions a model can be fitted and run at
PRECISIONS = ("fp32", "bf16")

#: /proc/cpuinfo flags of x86 bf16 matrix or vector units
_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


def check_precision(value: str, what: str = "precision") -> str:
    """``value`` if it is one of :data:`PRECISIONS`, else ConfigError."""
    if value not in PRECISIONS:
        raise ConfigError(f"{what} must be fp32 or bf16, got {value!r}")
    return value


@functools.cache
def _cpu_bf16() -> bool:
    import torch

    try:  # torch reports AMX when it dispatches to the matrix units
        if "AMX" in str(torch.backends.cpu.get_cpu_capability()).upper():
            return True
    except (AttributeError, RuntimeError):
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return any(flag in flags for flag in _CPU_FLAGS)
    except OSError:
        pass
    return False


def bf16_units(device: str) -> bool:
    """Whether ``device`` (``cpu`` or ``cuda``) computes bf16 in hardware."""
    if device == "cuda":
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return _cpu_bf16()


def resolve_precision(requested: str, fitted: str, device: str) -> tuple[str, str | None]:
    """The precision a scan runs at and a one-line warning, or None.

    ``requested`` is ``auto`` (the model's ``fitted`` precision), ``fp32`` or ``bf16``; bf16 on a
    device without bf16 units falls back to fp32, with a warning.
    """
    if requested not in ("auto", *PRECISIONS):
        raise ConfigError(f"precision must be auto, fp32 or bf16, got {requested!r}")
    wanted = fitted if requested == "auto" else requested
    if wanted == "bf16" and not bf16_units(device):
        origin = "the model's intervals were fitted on bf16 errors" if fitted == "bf16" else "bf16 was asked for"
        return "fp32", (f"this {device.upper()} has no bf16 units, so the model runs in fp32 "
                        f"({origin}; expect slightly different errors)")
    return wanted, None
