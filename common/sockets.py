"""Socket helpers shared by the vehicle's MAVLink link and the camera stream's receiver.

Nothing here keeps state; each function works on the socket it is given.
"""

from __future__ import annotations

import contextlib
import socket
from typing import Final

__all__ = ["grow_receive_buffer"]

#: SO_RCVBUFFORCE (asm-generic/socket.h; Python's socket module does not name it)
SO_RCVBUFFORCE: Final = 33


def grow_receive_buffer(sock: socket.socket, size: int) -> None:
    """Ask for a kernel receive buffer of ``size`` bytes on ``sock``: beyond
    ``net.core.rmem_max`` where the process may (CAP_NET_ADMIN, SO_RCVBUFFORCE), else up
    to it (what it got: ``getsockopt(SOL_SOCKET, SO_RCVBUF)``, twice the data it keeps).
    Never raises."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except OSError:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
