"""MAVLink 2 plumbing shared by the actuator's link and simplant's vehicle.

Owns: the pymavlink MAVLink 2 dialect (``ardupilotmega``, imported directly, so no
environment variable is needed), the signing key file format, the byte transports named
by a connection string (``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``,
``tcpin:HOST:PORT``) and :class:`MavlinkEndpoint`, which packs, signs, sends, receives,
verifies and parses messages and drops (with a log line and a counter) whatever is
malformed or wrongly signed. Nothing here opens a socket at import time.

Signing key file: either 64 hexadecimal characters (the 32-byte key), or any other text,
whose SHA-256 is the key (the MAVProxy ``signing setup <passphrase>`` convention).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import select
import socket
import struct
import time
import types
from collections.abc import Callable, Iterable
from pathlib import Path
from types import ModuleType
from typing import Any

from common.sockets import grow_receive_buffer

__all__ = [
    "MavlinkEndpoint",
    "SigningKeyError",
    "Transport",
    "dialect",
    "load_signing_key",
    "open_transport",
    "signing_timestamp",
]

log = logging.getLogger(__name__)

#: Kernel receive buffer asked for on a UDP link, bytes (1 MiB: ~0.5 s of a 10,000-datagram
#: flood, seconds of any vehicle's telemetry; capped by net.core.rmem_max without
#: CAP_NET_ADMIN)
UDP_RCVBUF = 1 << 20

_SIGNING_EPOCH = 1420070400.0  # 2015-01-01 00:00:00 UTC, the MAVLink signing epoch


def dialect() -> ModuleType:
    """Return pymavlink's MAVLink 2 ``ardupilotmega`` dialect module (message classes,
    enums and the ``MAVLink`` protocol class)."""
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


class SigningKeyError(ValueError):
    """The signing key file is missing, unreadable or empty."""


def load_signing_key(path: str | Path) -> bytes:
    """Return the 32-byte MAVLink 2 signing key stored in the file at ``path``.

    64 hex characters are the key itself; any other non-empty text is a passphrase whose
    SHA-256 digest is the key. Raises SigningKeyError naming the file.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningKeyError(f"cannot read signing key file {p}: {exc}") from exc
    if not text:
        raise SigningKeyError(f"signing key file {p} is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def signing_timestamp(wall_time: float | None = None) -> int:
    """Return the MAVLink signing timestamp (units of 10 us since 2015-01-01 UTC) for
    ``wall_time`` (s since the Unix epoch; now if None)."""
    t = time.time() if wall_time is None else wall_time
    return int((t - _SIGNING_EPOCH) * 100_000)


def _split_url(url: str) -> tuple[str, str, int]:
    """Return (scheme, host, port) of ``scheme:host:port``; raise ValueError if malformed."""
    parts = url.split(":")
    if len(parts) != 3 or not parts[1] or not parts[2].isdigit():
        raise ValueError(f"connection string must be 'scheme:host:port', got {url!r}")
    scheme = parts[0].lower()
    if scheme not in ("udpin", "udpout", "tcp", "tcpin"):
        raise ValueError(f"unknown connection scheme {scheme!r} in {url!r}")
    port = int(parts[2])
    if not 0 <= port <= 65535:
        raise ValueError(f"port out of range in {url!r}")
    return scheme, parts[1], port


class Transport:
    """A datagram or byte-stream transport named by a connection string.

    ``udpin``: bind HOST:PORT and answer every peer heard in the last ``peer_timeout_s``
    (how a GCS listens on 14550, and how mavproxy's ``--out`` reaches it).
    ``udpout``: send to HOST:PORT from an ephemeral port and accept replies from anyone.
    ``tcp``: connect to HOST:PORT (reconnects after a drop). ``tcpin``: listen on HOST:PORT
    and serve the latest client. ``stream`` tells whether recv returns a byte stream (TCP)
    or whole datagrams (UDP).
    """

    def __init__(self, url: str, peer_timeout_s: float = 10.0) -> None:
        self.url = url
        self.scheme, self.host, self.port = _split_url(url)
        self.stream = self.scheme in ("tcp", "tcpin")
        self._peer_timeout_s = peer_timeout_s
        self._peers: dict[tuple[str, int], float] = {}
        self._sock: socket.socket | None = None
        self._listener: socket.socket | None = None
        self._next_connect = 0.0
        self.send_errors = 0
        if self.scheme == "udpin":
            self._sock = self._udp()
            self._sock.bind((self.host, self.port))
        elif self.scheme == "udpout":
            self._sock = self._udp()
            self._target = (socket.gethostbyname(self.host), self.port)
        elif self.scheme == "tcpin":
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((self.host, self.port))
            self._listener.listen(1)
            self._listener.setblocking(False)
        else:
            self._connect()

    @staticmethod
    def _udp() -> socket.socket:
        """A non-blocking UDP socket whose kernel buffer holds :data:`UDP_RCVBUF` bytes: a
        reader that looks every 0.5 s (the actuator) loses nothing of a burst."""
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setblocking(False)
        grow_receive_buffer(s, UDP_RCVBUF)
        return s

    def _connect(self) -> None:
        """Try to (re)connect the TCP client; failures are retried after 1 s."""
        now = time.monotonic()
        if now < self._next_connect:
            return
        self._next_connect = now + 1.0
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.settimeout(1.0)
        try:
            s.connect((self.host, self.port))
        except OSError as exc:
            log.warning("mavlink %s: connect failed: %s", self.url, exc)
            s.close()
            return
        s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = s

    def _drop_stream(self, why: str) -> None:
        log.warning("mavlink %s: connection lost (%s)", self.url, why)
        if self._sock is not None:
            self._sock.close()
        self._sock = None

    @property
    def local_address(self) -> tuple[str, int]:
        """Return the (host, port) this transport listens or sends from."""
        s = self._listener if self._listener is not None else self._sock
        if s is None:
            return ("", 0)
        host, port = s.getsockname()[:2]
        return (str(host), int(port))

    @property
    def peers(self) -> list[tuple[str, int]]:
        """Return the UDP peers a ``udpin`` transport currently answers."""
        return list(self._peers)

    def send(self, data: bytes) -> None:
        """Send ``data`` to the peer(s); errors are counted and logged, never raised."""
        try:
            if self.scheme == "udpout":
                assert self._sock is not None
                self._sock.sendto(data, self._target)
            elif self.scheme == "udpin":
                assert self._sock is not None
                for peer in self._peers:
                    self._sock.sendto(data, peer)
            else:
                if self._sock is None:
                    if self.scheme == "tcp":
                        self._connect()
                    if self._sock is None:
                        return
                self._sock.sendall(data)
        except BlockingIOError:
            self.send_errors += 1
        except OSError as exc:
            self.send_errors += 1
            if self.stream:
                self._drop_stream(str(exc))
            elif self.send_errors % 100 == 1:
                log.warning("mavlink %s: send failed: %s", self.url, exc)

    def _wait_socks(self) -> list[socket.socket]:
        return [s for s in (self._sock, self._listener) if s is not None]

    def recv(self, timeout_s: float = 0.0) -> list[bytes]:
        """Return what arrived: whole datagrams (UDP) or stream chunks (TCP), waiting up
        to ``timeout_s`` (s) for the first; an empty list when nothing came."""
        socks = self._wait_socks()
        if not socks:
            if self.scheme == "tcp":
                self._connect()
            if timeout_s > 0:
                time.sleep(timeout_s)
            return []
        if timeout_s > 0:
            ready, _, _ = select.select(socks, [], [], timeout_s)
            if not ready:
                return []
        if self._listener is not None:
            self._accept()
        out: list[bytes] = []
        sock = self._sock
        if sock is None:
            return out
        now = time.monotonic()
        for _ in range(1000):
            try:
                if self.stream:
                    chunk = sock.recv(65536)
                    if not chunk:
                        self._drop_stream("closed by peer")
                        break
                    out.append(chunk)
                else:
                    chunk, addr = sock.recvfrom(65536)
                    out.append(chunk)
                    if self.scheme == "udpin":
                        self._peers[(str(addr[0]), int(addr[1]))] = now
            except (BlockingIOError, InterruptedError):
                break
            except ConnectionRefusedError:
                # ICMP port unreachable from an earlier sendto: the peer is not up yet.
                continue
            except OSError as exc:
                if self.stream:
                    self._drop_stream(str(exc))
                break
        if self.scheme == "udpin" and self._peers:
            stale = [p for p, t in self._peers.items() if now - t > self._peer_timeout_s]
            for p in stale:
                if len(self._peers) > 1:
                    del self._peers[p]
        return out

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            conn, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.warning("mavlink %s: accept failed: %s", self.url, exc)
            return
        if self._sock is not None:
            self._sock.close()
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock = conn

    def close(self) -> None:
        """Close every socket of this transport (idempotent)."""
        for s in (self._sock, self._listener):
            if s is not None:
                s.close()
        self._sock = None
        self._listener = None


def open_transport(url: str) -> Transport:
    """Return an open :class:`Transport` for the connection string ``url``."""
    return Transport(url)


def _check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """Return True when ``msgbuf`` carries a valid signature with a fresh timestamp.

    Replaces pymavlink's check, which records the stream timestamp before it verifies the
    signature: a wrongly signed packet with a high timestamp would then block the genuine
    stream. Like the C library (``mavlink_signature_check``), the signature is verified
    first and the timestamp of a stream only advances on a valid packet.
    """
    key = mav.signing.secret_key
    if key is None or len(msgbuf) < 13:
        return False
    digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = mav.signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False  # replayed or reordered
    elif timestamp + 6000 * 1000 < mav.signing.timestamp:
        return False  # a new stream more than a minute in the past
    mav.signing.stream_timestamps[stream] = timestamp
    mav.signing.timestamp = max(mav.signing.timestamp, timestamp)
    return True


class _Writer:
    """The file-like object pymavlink writes packed messages to."""

    def __init__(self, transport: Transport) -> None:
        self.transport = transport

    def write(self, data: bytes) -> None:
        self.transport.send(bytes(data))


class MavlinkEndpoint:
    """One MAVLink 2 identity (system id, component id) on one transport.

    With a signing ``key``, every outgoing message is signed, and incoming messages that
    are unsigned or wrongly signed are dropped (counted in ``rejected_signature``) except
    those whose ids are in ``unsigned_ok`` (RADIO_STATUS and RADIO, as ArduPilot allows).
    ``accept_unsigned`` accepts every incoming message however it is signed, as ArduPilot
    does on its channel 0 (``accept_unsigned_callback`` in GCS_Signing.cpp: "always accept
    channel 0, assumed to be secure channel"); outgoing messages are still signed.
    """

    def __init__(
        self,
        url: str,
        sysid: int,
        compid: int,
        key: bytes | None = None,
        link_id: int = 0,
        unsigned_ok: Iterable[int] | None = None,
        transport: Transport | None = None,
        accept_unsigned: bool = False,
    ) -> None:
        self.mavlink = dialect()
        self.transport = transport if transport is not None else open_transport(url)
        self.mav: Any = self.mavlink.MAVLink(_Writer(self.transport), sysid, compid)
        self.mav.robust_parsing = True
        self.sysid = sysid
        self.compid = compid
        self.signed = key is not None
        self.rejected_signature = 0
        self.bad_data = 0
        self._last_bad_log = -math.inf
        if key is not None:
            if len(key) != 32:
                raise SigningKeyError(f"a MAVLink signing key has 32 bytes, got {len(key)}")
            allowed = frozenset(
                unsigned_ok
                if unsigned_ok is not None
                else (self.mavlink.MAVLINK_MSG_ID_RADIO_STATUS, self.mavlink.MAVLINK_MSG_ID_RADIO)
            )
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = signing_timestamp()
            accept: Callable[[Any, int], bool] = (
                (lambda _mav, _msgid: True)
                if accept_unsigned
                else (lambda _mav, msgid: msgid in allowed)
            )
            self.mav.signing.allow_unsigned_callback = accept
            self.mav.check_signature = types.MethodType(_check_signature, self.mav)

    @property
    def local_address(self) -> tuple[str, int]:
        """Return the (host, port) of the underlying socket."""
        return self.transport.local_address

    def send(self, msg: Any) -> None:
        """Pack (and sign) the pymavlink message ``msg`` and send it; never raises on I/O."""
        self.mav.send(msg)

    def _note_bad(self, reason: str) -> None:
        if "signature" in reason.lower():
            self.rejected_signature += 1
        else:
            self.bad_data += 1
        now = time.monotonic()
        if now - self._last_bad_log > 1.0:
            self._last_bad_log = now
            log.warning(
                "mavlink %s: dropped %s (bad data %d, bad signature %d so far)",
                self.transport.url,
                reason,
                self.bad_data,
                self.rejected_signature,
            )

    def recv(self, timeout_s: float = 0.0) -> list[Any]:
        """Return the valid messages that arrived, waiting up to ``timeout_s`` (s) for the
        first bytes. Malformed and rejected packets are logged, counted and dropped."""
        out: list[Any] = []
        for chunk in self.transport.recv(timeout_s):
            try:
                msgs = self.mav.parse_buffer(chunk)
            except Exception as exc:  # a parser bug must not take the service down
                self._note_bad(f"unparsable packet ({exc})")
                self._reset_parser()
                continue
            if not self.transport.stream:
                self._reset_parser()  # a datagram holds whole packets: never carry a rest
            for m in msgs or ():
                if m.get_type() == "BAD_DATA":
                    self._note_bad(str(getattr(m, "reason", "bad data")))
                    continue
                out.append(m)
        return out

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = self.mavlink.HEADER_LEN_V1 + 2

    def close(self) -> None:
        """Close the transport (idempotent)."""
        self.transport.close()
