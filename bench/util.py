"""Helpers shared by the benchmark modules: machine description, robust statistics, and the
results file of record (:data:`RESULTS`, :func:`merge_results`).

Not a benchmark itself (the runner only runs ``bench_*`` modules).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import platform
import tempfile
from collections.abc import Iterator, Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BENCH_DIR",
    "RESULTS",
    "cpu_model",
    "load1",
    "machine_info",
    "merge_results",
    "stats",
    "versions",
]

BENCH_DIR = Path(__file__).resolve().parent
#: The results of record (``python -m bench`` merges into it; docs/performance.md's tables
#: are generated from it).
RESULTS = BENCH_DIR / "results.json"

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


def pairs_text(pairs: Sequence[dict[str, Any]]) -> str:
    """Return the alternated pairs of ``bench_missions.distributed`` as text: each pair's
    vehicle side, self-triggered / periodic (s) = their ratio, comma-separated."""
    return ", ".join(
        f"{q['selftriggered_s']:.2f} / {q['periodic_s']:.2f} = {q['ratio']:.3f}" for q in pairs
    )


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock tied to ``path`` (other bench runs wait for it).

    The lock file lives in the system temp directory, not next to the results.
    """
    digest = hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:16]
    lock = Path(tempfile.gettempdir()) / f"seaservo-bench-{digest}.lock"
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def merge_results(path: Path, new: dict[str, Any]) -> dict[str, Any]:
    """Merge ``new`` (module name -> result) into the JSON file ``path`` and return all.

    The file is rewritten atomically under a lock, so concurrent runs of different
    modules keep each other's entries.
    """
    with _locked(path):
        merged: dict[str, Any] = {}
        if path.exists():
            try:
                merged = json.loads(path.read_text())
            except (OSError, ValueError):
                merged = {}
        merged.update(new)
        tmp = path.with_suffix(path.suffix + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(merged, indent=1, sort_keys=True) + "\n")
        tmp.replace(path)
    return merged


def finish(result: dict[str, Any], key: str, command: str, text: str, *, save: bool = True) -> int:
    """End a benchmark's command line: note ``command`` in ``result``, print the report
    ``text``, then merge ``result`` under ``key`` into :data:`RESULTS` (``save``) or print
    its machine figures; return the exit status 0."""
    result["command"] = command
    print(text)
    if save:
        merge_results(RESULTS, {key: result})
        print(f"saved under {key} in {RESULTS.name}")
    else:
        print(json.dumps(result["machine"]))
    return 0
