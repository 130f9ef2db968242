"""The Rerun viewer from the ``seaservo`` commands: live (``--viewer``) and afterwards (``view``).

Owns: resolving ``--viewer`` into a gRPC URL to log to (an address given, or a native
viewer spawned on loopback: ``rerun --bind 127.0.0.1``; the viewer's own default binds
every interface), and opening finished recordings. Nothing here binds anything beyond
127.0.0.1 unless the user passes such an address.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import time
from pathlib import Path

__all__ = [
    "SPAWN",
    "add_recording_arguments",
    "has_display",
    "spawn_viewer",
    "viewer_url",
]

#: the value of ``--viewer`` without an address: spawn a native viewer
SPAWN = "spawn"
DEFAULT_PORT = 9876


def add_recording_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--no-recording`` and ``--viewer [ADDRESS]`` to a mission command."""
    parser.add_argument(
        "--no-recording", action="store_true", help="do not write OUT/recording.rrd"
    )
    parser.add_argument(
        "--viewer",
        nargs="?",
        const=SPAWN,
        metavar="ADDRESS",
        help="stream live to a Rerun viewer: spawn one on 127.0.0.1 (no value), or connect to "
        "HOST:PORT or a rerun+http:// URL",
    )


def has_display() -> bool:
    """Return True when a native window can open (X11 or Wayland display set)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def grpc_url(host: str, port: int) -> str:
    """Return the gRPC proxy URL of a viewer at ``host:port``."""
    return f"rerun+http://{host}:{port}/proxy"


def spawn_viewer(port: int = DEFAULT_PORT, *rrd: Path) -> subprocess.Popen[bytes]:
    """Start a native viewer listening on 127.0.0.1:``port``, opening the ``rrd`` files.

    Raises RuntimeError without a display (a native viewer cannot start headless here).
    """
    if not has_display():
        raise RuntimeError(
            "no display (DISPLAY / WAYLAND_DISPLAY unset): cannot open the Rerun viewer here"
        )
    from services.recorder.telemetry import rerun_executable

    argv = [rerun_executable(), "--bind", "127.0.0.1", "--port", str(port)]
    argv += [str(p) for p in rrd]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, start_new_session=True)
    time.sleep(1.0)  # let it listen before the first log call
    return proc


def viewer_url(value: str | None) -> str | None:
    """Return the gRPC URL to stream to for ``--viewer VALUE`` (None: no live viewer).

    ``spawn`` starts a native viewer on loopback; ``HOST:PORT`` or a ``rerun+http://``
    URL connects to a running viewer (``rerun --bind 127.0.0.1 --port P``, or
    ``rerun --serve-web --bind 127.0.0.1``).
    """
    if value is None:
        return None
    if value == SPAWN:
        try:
            spawn_viewer()
        except RuntimeError as exc:
            raise SystemExit(
                f"seaservo: --viewer: {exc}; give --viewer HOST:PORT of a viewer"
            ) from exc
        return grpc_url("127.0.0.1", DEFAULT_PORT)
    if value.startswith("rerun"):
        return value
    host, _, port = value.rpartition(":")
    return grpc_url(host or "127.0.0.1", int(port))
