"""Helpers shared by the benchmark modules: machine description and robust statistics.

Not a benchmark itself (the runner only runs ``bench_*`` modules).
"""

from __future__ import annotations

import os
import platform
from collections.abc import Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["cpu_model", "load1", "machine_info", "stats", "versions"]

#: distributions whose versions go into every result (those the figures depend on)
_DISTRIBUTIONS = (
    "casadi",
    "numpy",
    "opencv-python-headless",
    "eclipse-zenoh",
    "msgspec",
    "pymavlink",
)


def cpu_model() -> str:
    """Return the CPU model as /proc/cpuinfo names it ("unknown" elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load1() -> float:
    """Return the 1-minute load average."""
    return round(os.getloadavg()[0], 2)


def versions() -> dict[str, str]:
    """Return the Python version and those of the packages the figures depend on."""
    out = {"python": platform.python_version()}
    for dist in _DISTRIBUTIONS:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


def machine_info() -> dict[str, Any]:
    """Return the machine and software the figures come from (no paths: a results file
    may be committed): CPU, cores, memory, load averages, OS, versions, UTC date."""
    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_gb = round(int(line.split()[1]) / 1024**2, 1)
                break
    except OSError:
        pass
    return {
        "cpu": cpu_model(),
        "nproc": os.cpu_count(),
        "mem_gb": mem_gb,
        "loadavg": [round(v, 2) for v in os.getloadavg()],
        "system": f"{platform.system()} {platform.release()}",
        "versions": versions(),
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def stats(values: Sequence[float], digits: int = 3) -> dict[str, float]:
    """Return median / p95 / max / mean / n of ``values`` (NaN figures when empty)."""
    if len(values) == 0:
        nan = float("nan")
        return {"median": nan, "p95": nan, "max": nan, "mean": nan, "n": 0}
    a = np.asarray(values, dtype=float)
    return {
        "median": round(float(np.median(a)), digits),
        "p95": round(float(np.percentile(a, 95)), digits),
        "max": round(float(np.max(a)), digits),
        "mean": round(float(np.mean(a)), digits),
        "n": len(values),
    }
