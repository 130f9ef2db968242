"""A TCP relay that delays every byte by a fixed time, both ways (the kernel has no netem).

Run as ``python tests/tether_relay.py --listen HOST:PORT --to HOST:PORT --delay-ms D``.
Each accepted connection gets its own upstream connection; per direction one thread reads
and stamps the chunks, one writes each chunk ``D`` ms after it was read (order kept).
SIGINT or SIGTERM stop it.
"""

from __future__ import annotations

import argparse
import queue
import signal
import socket
import sys
import threading
import time


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


def _pipe(src: socket.socket, dst: socket.socket, delay_s: float) -> None:
    """Copy ``src`` to ``dst``, each chunk ``delay_s`` s late; close ``dst``'s write side at EOF."""
    q: queue.Queue[tuple[float, bytes]] = queue.Queue()

    def writer() -> None:
        try:
            while True:
                due, data = q.get()
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                if not data:
                    dst.shutdown(socket.SHUT_WR)
                    return
                dst.sendall(data)
        except OSError:
            pass

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    try:
        while True:
            data = src.recv(65536)
            q.put((time.monotonic() + delay_s, data))
            if not data:
                break
    except OSError:
        q.put((time.monotonic(), b""))
    t.join()


def _serve(client: socket.socket, upstream: tuple[str, int], delay_s: float) -> None:
    try:
        up = socket.create_connection(upstream, timeout=5)
    except OSError:
        client.close()
        return
    up.settimeout(None)
    for s in (client, up):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    a = threading.Thread(target=_pipe, args=(client, up, delay_s), daemon=True)
    b = threading.Thread(target=_pipe, args=(up, client, delay_s), daemon=True)
    a.start()
    b.start()
    a.join()
    b.join()
    client.close()
    up.close()


def main() -> int:
    """Relay until SIGINT / SIGTERM; return 0."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--listen", required=True)
    parser.add_argument("--to", required=True)
    parser.add_argument("--delay-ms", type=float, default=20.0)
    args = parser.parse_args()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(_addr(args.listen))
    srv.listen(8)
    srv.settimeout(0.2)
    print(f"relay {args.listen} -> {args.to}, +{args.delay_ms} ms each way", flush=True)
    while not stop.is_set():
        try:
            client, _ = srv.accept()
        except TimeoutError:
            continue
        client.settimeout(None)
        threading.Thread(
            target=_serve, args=(client, _addr(args.to), args.delay_ms / 1000.0), daemon=True
        ).start()
    srv.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
