"""What this machine's CPU reports (Linux /proc/cpuinfo), for build flags and provenance."""

from __future__ import annotations

import functools
import platform
from pathlib import Path


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> dict[str, str]:
    """The first processor's fields (name -> value); empty where /proc/cpuinfo is absent."""
    fields: dict[str, str] = {}
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return fields
    for line in text.splitlines():
        if not line.strip():
            break
        if ":" in line:
            name, value = line.split(":", 1)
            fields.setdefault(name.strip(), value.strip())
    return fields


def cpu_name() -> str:
    """The CPU's model name, e.g. ``"Intel(R) Xeon(R) Processor"``."""
    return _cpuinfo().get("model name") or platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    """The CPU's feature flags (``avx512f``, ...); empty if unknown."""
    return set(_cpuinfo().get("flags", "").split())


def cpu_ghz() -> float:
    """The clock the kernel reports for the first core, GHz (NaN if unknown)."""
    try:
        return float(_cpuinfo()["cpu MHz"]) / 1000
    except (KeyError, ValueError):
        return float("nan")
