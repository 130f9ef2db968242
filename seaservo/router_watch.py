"""What this host's router refused, from Zenoh's own log and the router's links.

Owns:

- :class:`ZenohLogCapture`: Zenoh (Rust) writes its log to the process's standard output
  (fd 1), with the filter given to ``zenoh.init_log_from_env_or`` (the ``RUST_LOG``
  variable wins). The capture puts a pipe in fd 1's place before the router opens; a
  thread copies every line back to the real standard output, except the access control's
  trace lines of allowed messages (one per message routed: they would flood it) and of a
  declared key's judgement, and its per-session "Access control is enabled / disabled"
  (the launcher says it once), and hands each line to a callback.
  :meth:`ZenohLogCapture.close` puts fd 1 back.
- :class:`RouterWatch`: the lines that say the router refused someone, and the router's
  links, turned into report lines and counters (the launcher's Health ``router-<role>``):

  ====================  ======================================  =============================
  counter               Zenoh's line (target, level)            who / why in the report
  ====================  ======================================  =============================
  ``tls_refused.<why>`` ``zenoh_link_tls::unicast`` WARN        why: no client certificate,
                        (a TLS handshake refused while          unknown CA, not TLS, ...;
                        accepting)                              Zenoh does not name the peer
  ``acl_unlisted``      ``...interceptor::access_control``      the certificate's name and
                        INFO "<zid> did not match any           address (from the router's
                        configured ACL subject"                 link of that zid)
  ``acl_denied.<act>``  ``...access_control`` TRACE "<zid> on   the certificate name (from
                        <subject> is unauthorized to <action>   the subject, or the link of
                        on <key>", or "Using cached result:     that zid) and the key
                        <zid> is unauthorized to ..." (a
                        message denied)
  ====================  ======================================  =============================

  Each distinct refusal (kind, who, what) is reported once; repeats are only counted. A
  TLS link being added or removed (the tether, and any certificate connecting) is
  reported too, with its certificate's name. Not counted: when a peer declares a key
  expression (a publisher's or a subscriber's), the access control judges every action
  on it once ("caching permissions for `<key>`", then one line per action, denied ones
  included, whether the peer ever tries them or not): those lines are its policy, not
  messages; each message on that key then gets its own "Using cached result" line.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import contextlib
import os
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

__all__ = ["RouterWatch", "ZenohLogCapture", "tls_reason"]

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_LINE = re.compile(r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?P<rest>.*)$")
_TARGET = re.compile(r"(?P<target>zenoh(?:_\w+)?(?:::\w+)+): (?P<msg>.*)$")
_ACL = "zenoh::net::routing::interceptor::access_control"
_UNLISTED = re.compile(r"^(?P<zid>[0-9a-f]+) did not match any configured ACL subject")
_JUDGED = re.compile(
    r"^(?P<zid>[0-9a-f]+) on (?P<subject>\S+) is (?P<verdict>un)?authorized to (?P<action>.+?)"
    r" on (?P<key>\S+)$"
)
_CACHED = re.compile(
    r"^Using cached result: (?P<zid>[0-9a-f]+) is (?P<verdict>un)?authorized to"
    r" (?P<action>.+?) on (?P<key>\S+)$"
)
_CACHING = re.compile(r"^ACL \((?P<flow>\w+)\): caching permissions for `(?P<key>[^`]*)`")
_THREAD = re.compile(r"ThreadId\((?P<id>\d+)\)")
_HINT = ". Hint: increase the system open file limit."
#: How long a refusal stays among the alarms of the Health message, s.
ALARM_S = 60.0

#: (substring of a rustls error, the reason's short name, its words in a report)
_TLS_REASONS: tuple[tuple[str, str, str], ...] = (
    ("peer sent no certificates", "no_certificate", "no client certificate"),
    ("UnknownCA", "unknown_ca", "a certificate of another CA"),
    ("UnknownIssuer", "unknown_ca", "a certificate of another CA"),
    ("corrupt message", "not_tls", "not TLS (clear text on the TLS port?)"),
    ("InvalidContentType", "not_tls", "not TLS (clear text on the TLS port?)"),
    ("NotValidForName", "wrong_name", "a certificate not valid for the address dialled"),
    ("Expired", "expired", "an expired certificate"),
    ("NotValidYet", "expired", "a certificate not valid yet (clock?)"),
    ("BadSignature", "bad_signature", "a certificate with a bad signature"),
)


def tls_reason(message: str) -> tuple[str, str]:
    """Return (short name, words) of the TLS refusal in Zenoh's ``message``."""
    for needle, name, words in _TLS_REASONS:
        if needle in message:
            return name, words
    return "other", message.removesuffix(_HINT).strip()


class RouterWatch:
    """Counts and reports what the router refused (see the module docstring).

    ``report`` receives one line per new refusal or TLS link (thread-safe callers: the
    log thread and Zenoh's link callback).
    """

    def __init__(self, report: Callable[[str], None]) -> None:
        self.report = report
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._reported: set[tuple[str, ...]] = set()
        self._links: dict[str, tuple[str, str]] = {}  # zid -> (remote locator, cert name)
        self._pending: dict[str, float] = {}  # unlisted zids not yet named, since (monotonic s)
        self._recent: list[tuple[float, str]] = []  # (monotonic s, alarm text)
        self._caching: dict[str, _Judging] = {}  # thread -> the key whose permissions it caches

    # -- input ------------------------------------------------------------------------

    def on_line(self, line: str) -> bool:
        """Take one line of Zenoh's log; return whether it should be shown (everything but
        the access control's "is authorized" and "caching permissions" trace lines)."""
        m = _LINE.match(_ANSI.sub("", line.rstrip("\n")))
        if m is None:
            return True
        t = _TARGET.search(m["rest"])
        if t is None:
            return True
        level, target, msg = m["level"], t["target"], t["msg"]
        if target == _ACL:
            thread = _THREAD.search(m["rest"])
            where = thread["id"] if thread else ""
            if (c := _CACHING.match(msg)) is not None:
                with self._lock:
                    self._caching[where] = _Judging(c["key"])
                return False
            if msg.startswith("Access control is "):  # per session: the launcher says it once
                return False
            if (j := _CACHED.match(msg)) is not None:  # a message on a declared key
                if j["verdict"] is None:
                    return False  # allowed
                self._denied(j["zid"], "", j["action"], j["key"])
                return True
            if (j := _JUDGED.match(msg)) is not None:
                if self._judging_a_key(where, j["key"], j["subject"], j["action"]):
                    return False  # a key expression declared: its permissions, not a message
                if j["verdict"] is None:
                    return False  # an allowed message
                self._denied(j["zid"], j["subject"], j["action"], j["key"])
                return True
            if (u := _UNLISTED.match(msg)) is not None:
                self._unlisted(u["zid"])
            return True
        if target.startswith("zenoh_link_tls") and level == "WARN":
            name, words = tls_reason(msg)
            self._count(f"tls_refused.{name}", "tls_refused")
            zenoh_says = msg.removesuffix(_HINT)
            self._once(("tls", name), f"refused a TLS connection: {words} (Zenoh: {zenoh_says})")
        return True

    def on_link_event(self, event: Any) -> None:
        """Take a router link event (``zenoh.LinkEvent``): remember the remote locator and
        certificate name of each zid; report TLS links coming and going."""
        link = event.link
        zid, dst, who = str(link.zid), str(link.dst), link.auth_identifier or ""
        added = event.kind == zenoh.SampleKind.PUT
        with self._lock:
            if added:
                self._links[zid] = (dst, who)
            pending = self._pending.pop(zid, None) if added else None
        if dst.startswith("tls/"):
            state = "up" if added else "down"
            self.report(f"router: TLS link {state}: {dst}, certificate {who or '(none)'!r}")
        if pending is not None:
            self._report_unlisted(zid, dst, who)

    # -- output -----------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        """Return the refusals counted so far: ``tls_refused``, ``tls_refused.<why>``,
        ``acl_unlisted``, ``acl_denied``, ``acl_denied.<action>``."""
        self.flush()
        with self._lock:
            out = {"tls_refused": 0, "acl_unlisted": 0, "acl_denied": 0}
            out.update(self._counts)
            return out

    def alarms(self) -> list[str]:
        """Return the refusals of the last ALARM_S s (at most 8, newest last)."""
        t = time.monotonic()
        with self._lock:
            self._recent = [(s, a) for s, a in self._recent if t - s <= ALARM_S]
            return list(dict.fromkeys(a for _, a in self._recent))[-8:]

    def flush(self, after_s: float = 2.0) -> None:
        """Report the unlisted certificates whose link never showed within ``after_s`` s."""
        t = time.monotonic()
        with self._lock:
            late = [z for z, since in self._pending.items() if t - since >= after_s]
            for z in late:
                del self._pending[z]
        for z in late:
            self._report_unlisted(z, "an unknown address", "")

    # -- internals --------------------------------------------------------------------

    def _judging_a_key(self, thread: str, key: str, subject: str, action: str) -> bool:
        """Return whether this verdict belongs to the judgement of a declared key that
        ``thread`` began with its "caching permissions" line: the lines that follow it at
        once, on that key, for one subject, each action once. Anything else ends it."""
        with self._lock:
            judging = self._caching.get(thread)
            if (
                judging is not None
                and judging.key == key
                and judging.subject in ("", subject)
                and action not in judging.actions
            ):
                judging.subject = subject
                judging.actions.add(action)
                return True
            self._caching.pop(thread, None)
            return False

    def _count(self, *names: str) -> None:
        with self._lock:
            for name in names:
                self._counts[name] += 1

    def _once(self, key: tuple[str, ...], text: str) -> None:
        """Report ``text`` the first time ``key`` is seen; always keep it as a recent alarm."""
        with self._lock:
            first = key not in self._reported
            self._reported.add(key)
            self._recent.append((time.monotonic(), text))
        if first:
            self.report(f"router: {text} (repeats are counted, not reported)")

    def _unlisted(self, zid: str) -> None:
        self._count("acl_unlisted")
        with self._lock:
            known = self._links.get(zid)
            if known is None:
                self._pending[zid] = time.monotonic()
        if known is not None:
            self._report_unlisted(zid, *known)

    def _report_unlisted(self, zid: str, dst: str, who: str) -> None:
        name = f"certificate {who!r}" if who else "a peer without a certificate name"
        self._once(
            ("unlisted", who or zid),
            f"{name} from {dst} (zid {zid[:8]}) is in no ACL subject: everything it sends is"
            " dropped (access control)",
        )

    def _denied(self, zid: str, subject: str, action: str, key: str) -> None:
        """Count a denied message; report it once per (who, action, key). ``subject``: the
        ACL's words for the peer ("" when Zenoh gave only its zid: named from its link)."""
        act = action.split(" ", 1)[0].lower()
        self._count("acl_denied", f"acl_denied.{act}")
        cn = re.search(r"CertCommonName\(([^)]*)\)", subject)
        face = re.search(r"Interface\(([^)]*)\)", subject)
        with self._lock:
            link = self._links.get(zid) or next(
                (v for z, v in self._links.items() if z.startswith(zid) or zid.startswith(z)),
                None,
            )
        name = cn[1] if cn else (link[1] if link else "")
        who = f"certificate {name!r}" if name else f"zid {zid[:8]}"
        where = f" on {face[1]}" if face else (f" from {link[0]}" if link else "")
        self._once(("denied", who, action, key), f"denied {action} on {key} from {who}{where}")


@dataclass
class _Judging:
    """The access control judging every action on ``key`` once (a key just declared)."""

    key: str
    subject: str = ""
    actions: set[str] = field(default_factory=set)


_INIT_LOCK = threading.Lock()
_LOG_STARTED = False


class ZenohLogCapture:
    """Zenoh's log, from fd 1 through a pipe to ``on_line`` and back to fd 1 (see the module
    docstring). Start it before the first Zenoh session; :meth:`close` restores fd 1."""

    def __init__(self, log_filter: str, on_line: Callable[[str], bool]) -> None:
        self.on_line = on_line
        self._saved = os.dup(1)
        read_fd, write_fd = os.pipe()
        os.dup2(write_fd, 1)
        os.close(write_fd)
        self._read = read_fd
        self._thread = threading.Thread(target=self._pump, name="zenoh-log", daemon=True)
        self._thread.start()
        global _LOG_STARTED
        with _INIT_LOCK:
            if not _LOG_STARTED:
                os.environ["NO_COLOR"] = "1"  # plain lines (tracing-subscriber honours it)
                zenoh.init_log_from_env_or(log_filter)
                _LOG_STARTED = True

    def _pump(self) -> None:
        """Copy lines from the pipe to the saved fd 1, handing each to ``on_line``."""
        buf = b""
        while True:
            try:
                chunk = os.read(self._read, 65536)
            except OSError:
                break
            if not chunk:
                break
            buf += chunk
            *lines, buf = buf.split(b"\n")
            out = []
            for raw in lines:
                text = raw.decode("utf-8", errors="replace")
                try:
                    show = self.on_line(text)
                except Exception:  # the log must keep flowing whatever a line holds
                    show = True
                if show:
                    out.append(raw + b"\n")
            if out:
                with contextlib.suppress(OSError):
                    os.write(self._saved, b"".join(out))
        if buf:
            with contextlib.suppress(OSError):
                os.write(self._saved, buf)
        with contextlib.suppress(OSError):
            os.close(self._read)

    def close(self) -> None:
        """Put the real standard output back in fd 1 and let the thread end; idempotent."""
        if self._saved < 0:
            return
        try:
            import sys

            sys.stdout.flush()
        except Exception:
            pass
        os.dup2(self._saved, 1)  # the pipe's last writer is gone: the thread sees EOF
        self._thread.join(timeout=2.0)
        os.close(self._saved)
        self._saved = -1
