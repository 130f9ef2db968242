"""Starting, watching and stopping a set of service processes on one host.

Owns :class:`ProcessGroup`, used by the demo launcher and by tests: it starts each
process (by default ``python -m services.<name> --config F``) in its own session with
its output in a log file, waits for the services' liveliness tokens, and always stops
them (SIGINT, then SIGTERM, then SIGKILL to the whole process group), also when the
caller fails: it is a context manager. It reaps each child with ``wait4`` and so
reports its exit code and its user + sys CPU seconds. Also: free TCP / UDP port picking
(the bus mesh, the camera stream) and a small TOML writer for the config files handed to
the processes.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

from common.bus import Bus

__all__ = [
    "ZENOH_CAMERA",
    "ProcessGroup",
    "ProcessResult",
    "ServiceSpec",
    "free_tcp_ports",
    "free_udp_port",
    "peer_port_overrides",
    "stream_port_overrides",
    "toml_text",
    "write_toml",
]

_PR_SET_PDEATHSIG = 1


#: Ports are picked below the kernel's ephemeral range (``ip_local_port_range``, whose
#: low end is usually 32768), where no outgoing connection's source port lands: a port
#: picked here and released cannot be taken by a Zenoh peer's or a client's connect()
#: before the process it was picked for binds it (the kernel's bind(0) picks from that very
#: range, and did collide once in a full test run). Parallel pickers still meet at random,
#: about one chance in 20,000 per port.
_PICK_LOW = 12000


def _ephemeral_low() -> int:
    """Return the low end of the kernel's ephemeral port range (32768 if unreadable)."""
    try:
        text = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text()
        return int(text.split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def _pick_ports(n: int, kind: int, host: str) -> list[int]:
    """Return ``n`` distinct ports of socket ``kind`` on ``host``, each bound a moment ago
    (all held together while choosing), drawn at random below the ephemeral range; falls
    back to the kernel's choice where that range starts too low."""
    import random

    high = _ephemeral_low()
    rng = random.SystemRandom()
    socks: list[socket.socket] = []
    try:
        tries = 0
        while len(socks) < n:
            tries += 1
            s = socket.socket(socket.AF_INET, kind)
            port = rng.randrange(_PICK_LOW, high) if high > _PICK_LOW + 1000 and tries < 200 else 0
            try:
                s.bind((host, port))
            except OSError:
                s.close()
                continue
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def free_tcp_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """Return ``n`` distinct TCP ports on ``host`` that were free a moment ago.

    All ``n`` sockets are held open together while choosing, so the ports differ; they lie
    below the ephemeral range, so no outgoing connection takes one meanwhile; another
    picker could still choose the same one at random (rare; tests retry nothing).
    """
    return _pick_ports(n, socket.SOCK_STREAM, host)


def peer_port_overrides() -> dict[str, Any]:
    """Return config overrides that move the loopback peer mesh and router to free ports.

    Keys are dotted config keys (``"bus.ports.vision"``) for ``build_config``; use
    :func:`write_toml` with ``nested(...)`` of them for a file.
    """
    ports = free_tcp_ports(5)
    out: dict[str, Any] = {
        f"bus.ports.{name}": port
        for name, port in zip(("simplant", "vision", "planner", "actuator"), ports, strict=False)
    }
    out["bus.router.listen"] = [f"tcp/127.0.0.1:{ports[4]}"]
    return out


def free_udp_port(host: str = "127.0.0.1") -> int:
    """Return a UDP port on ``host`` that was free a moment ago (below the ephemeral
    range, as :func:`free_tcp_ports`)."""
    return _pick_ports(1, socket.SOCK_DGRAM, host)[0]


def stream_port_overrides() -> dict[str, Any]:
    """Return config overrides that move simplant's camera stream (RTP over UDP, the
    default camera path) and vision's source to a free loopback port, so that runs beside
    each other do not share port 5600."""
    port = free_udp_port()
    return {
        "vision.source": f"rtp://127.0.0.1:{port}",
        "simplant.stream_rtp": [f"127.0.0.1:{port}"],
    }


#: Config overrides for simplant's raw Zenoh frames (``vision.source = "sim"``) instead of
#: the camera stream: unit tests that put frames on the bus themselves.
ZENOH_CAMERA: dict[str, Any] = {"vision.source": "sim", "simplant.camera_output": "zenoh"}


def nested(dotted: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``{"a.b": v}`` as the nested table ``{"a": {"b": v}}``."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"TOML cannot hold {value}")
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def toml_text(table: Mapping[str, Any], comments: Mapping[str, str] | None = None) -> str:
    """Return ``table`` (nested dicts of bool/int/float/str/lists) as TOML text;
    ``comments`` maps dotted keys to a comment written after their value."""
    lines: list[str] = []
    notes = comments or {}

    def emit(node: Mapping[str, Any], path: str) -> None:
        scalars = {k: v for k, v in node.items() if not isinstance(v, Mapping)}
        tables = {k: v for k, v in node.items() if isinstance(v, Mapping)}
        if path and scalars:
            lines.append(f"[{path}]")
        for k, v in scalars.items():
            line = f"{k} = {_toml_value(v)}"
            note = notes.get(f"{path}.{k}" if path else k)
            lines.append(f"{line:<40}  # {note}" if note else line)
        for k, v in tables.items():
            emit(v, f"{path}.{k}" if path else k)

    emit(table, "")
    return "\n".join(lines) + "\n"


def write_toml(path: Path, table: Mapping[str, Any]) -> Path:
    """Write ``table`` as a TOML file at ``path``; return ``path``."""
    path.write_text(toml_text(table), encoding="utf-8")
    return path


@dataclass(frozen=True)
class ServiceSpec:
    """One process: its ``name`` (also its liveliness name) and its command line.

    ``argv`` None means ``python -m services.<name> --config <config>``.
    """

    name: str
    argv: Sequence[str] | None = None
    env: Mapping[str, str] = field(default_factory=dict)


@dataclass
class ProcessResult:
    """How a process ended: exit code (negative: killed by that signal), CPU seconds."""

    name: str
    returncode: int
    cpu_user_s: float
    cpu_sys_s: float
    stopped_by: str  # "exited", "SIGINT", "SIGTERM" or "SIGKILL"

    @property
    def cpu_s(self) -> float:
        """Return user + sys CPU seconds of the process over its life."""
        return self.cpu_user_s + self.cpu_sys_s


# Run in the child's fresh interpreter, then exec'd into the real command line: asks the
# kernel to SIGKILL the child when its parent dies, exits if the parent is already gone,
# and gives SIGINT its default action (a launcher started in the background by a shell
# inherits SIGINT ignored, and an ignored signal stays ignored across exec: the stop's
# SIGINT would not reach a child that has no handler of its own, each stop escalating to
# SIGTERM). (A preexec_fn would run Python in a fork of a multithreaded process.)
_PDEATHSIG_EXEC = (
    "import ctypes, os, signal, sys; "
    f"ctypes.CDLL(None).prctl({_PR_SET_PDEATHSIG}, {int(signal.SIGKILL)}); "
    "os.getppid() == int(sys.argv[1]) or sys.exit(70); "
    "signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.argv[2], sys.argv[2:])"
)


class ProcessGroup:
    """Start, watch and always stop a set of processes (a context manager).

    Each process runs in its own session (its own process group), so a terminal's Ctrl-C
    reaches only the launcher, which then stops the children in reverse start order.
    With ``die_with_parent`` the kernel kills a child whose launcher died (SIGKILL of
    the launcher included).
    """

    def __init__(
        self,
        specs: Iterable[ServiceSpec],
        *,
        config: Path | None = None,
        log_dir: Path | None = None,
        cwd: Path | None = None,
        python: str = sys.executable,
        die_with_parent: bool = True,
    ) -> None:
        self.specs = list(specs)
        names = [s.name for s in self.specs]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate process names in {names}")
        self.config = config
        self.log_dir = log_dir
        self.cwd = cwd
        self.python = python
        self.die_with_parent = die_with_parent
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.results: dict[str, ProcessResult] = {}
        self._logs: dict[str, Path] = {}

    # -- starting ------------------------------------------------------------------

    def argv_of(self, spec: ServiceSpec) -> list[str]:
        """Return the command line of ``spec``."""
        if spec.argv is not None:
            return list(spec.argv)
        if self.config is None:
            raise ValueError(f"{spec.name}: no argv and no config file to pass")
        return [self.python, "-m", f"services.{spec.name}", "--config", str(self.config)]

    def start(self) -> ProcessGroup:
        """Start every process not yet started, in order; return self.

        On a failure to start one, the ones already started are stopped and the error
        re-raised.
        """
        try:
            for spec in self.specs:
                if spec.name not in self.procs:
                    self._start_one(spec)
        except BaseException:
            self.stop()
            raise
        return self

    def _start_one(self, spec: ServiceSpec) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **spec.env}
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log_path = self.log_dir / f"{spec.name}.log"
            out: Any = log_path.open("ab")
            self._logs[spec.name] = log_path
        else:
            out = subprocess.DEVNULL
        argv = self.argv_of(spec)
        if self.die_with_parent:
            exe = shutil.which(argv[0]) or argv[0]
            argv = [self.python, "-c", _PDEATHSIG_EXEC, str(os.getpid()), exe, *argv[1:]]
        try:
            self.procs[spec.name] = subprocess.Popen(
                argv,
                cwd=self.cwd,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        finally:
            if out is not subprocess.DEVNULL:
                out.close()
        self.results.pop(spec.name, None)

    def start_one(self, name: str) -> None:
        """Start the process ``name`` of the specs if it is not running (again, if it ended)."""
        if name in self.procs and self.poll(name) is None:
            return
        self._start_one(next(s for s in self.specs if s.name == name))

    def restart(self, name: str) -> None:
        """Stop ``name`` if it still runs, then start it again (same command line)."""
        self.stop_one(name)
        self._start_one(next(s for s in self.specs if s.name == name))

    # -- watching ------------------------------------------------------------------

    def wait_alive(self, bus: Bus, timeout: float, names: Iterable[str] | None = None) -> None:
        """Wait until the liveliness token of each of ``names`` (default: all) is seen
        on ``bus``. Raises RuntimeError naming a process that exited meanwhile (with the
        tail of its log) or the ones still missing at ``timeout`` s."""
        wanted = set(names if names is not None else self.procs)
        deadline = time.monotonic() + timeout
        while True:
            if bus.wait_alive(wanted, timeout=0.05):
                return
            for name in wanted:
                code = self.poll(name)
                if code is not None:
                    raise RuntimeError(
                        f"{name} exited with {code} before it was alive\n{self.log_tail(name)}"
                    )
            if time.monotonic() > deadline:
                missing = sorted(wanted - bus.alive_services())
                raise RuntimeError(f"not alive after {timeout} s: {missing}")

    def poll(self, name: str) -> int | None:
        """Return ``name``'s exit code if it has ended (reaping it), else None."""
        if name in self.results:
            return self.results[name].returncode
        proc = self.procs[name]
        self._reap(name, block=False, stopped_by="exited")
        return self.results[name].returncode if name in self.results else proc.returncode

    def running(self) -> list[str]:
        """Return the names of the processes still running."""
        return [n for n in self.procs if self.poll(n) is None]

    def pid(self, name: str) -> int:
        """Return the process id of ``name``."""
        return self.procs[name].pid

    def cpu_seconds(self, name: str) -> float:
        """Return user + sys CPU seconds of ``name`` so far (final figure once ended)."""
        if name in self.results:
            return self.results[name].cpu_s
        try:
            t = psutil.Process(self.procs[name].pid).cpu_times()
            return float(t.user + t.system)
        except psutil.Error:
            return self.results[name].cpu_s if name in self.results else 0.0

    def log_tail(self, name: str, n_bytes: int = 2000) -> str:
        """Return the last ``n_bytes`` of ``name``'s log ("" without a log dir)."""
        path = self._logs.get(name)
        if path is None or not path.exists():
            return ""
        data = path.read_bytes()[-n_bytes:]
        return data.decode("utf-8", errors="replace")

    # -- stopping ------------------------------------------------------------------

    def send(self, name: str, sig: int) -> None:
        """Send ``sig`` to ``name``'s process group (e.g. SIGKILL or SIGSTOP in tests)."""
        if self.poll(name) is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.procs[name].pid, sig)

    def _reap(self, name: str, *, block: bool, stopped_by: str) -> None:
        """Reap ``name`` with wait4 (exit status and rusage) if it has ended.

        Before reaping, while the zombie still holds the process group id, what is left
        of its group (grandchildren) is killed.
        """
        proc = self.procs[name]
        if name in self.results:
            return
        try:
            flags = os.WEXITED | os.WNOWAIT | (0 if block else os.WNOHANG)
            if os.waitid(os.P_PID, proc.pid, flags) is None:
                return
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            _pid, status, usage = os.wait4(proc.pid, 0)
        except ChildProcessError:
            # Reaped elsewhere (e.g. by Popen); keep what is known.
            code = proc.returncode if proc.returncode is not None else -1
            self.results[name] = ProcessResult(name, code, 0.0, 0.0, stopped_by)
            return
        code = os.waitstatus_to_exitcode(status)
        proc.returncode = code
        self.results[name] = ProcessResult(name, code, usage.ru_utime, usage.ru_stime, stopped_by)

    def _wait(self, name: str, timeout: float, stopped_by: str) -> bool:
        deadline = time.monotonic() + timeout
        while True:
            self._reap(name, block=False, stopped_by=stopped_by)
            if name in self.results:
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)

    def stop_one(
        self, name: str, *, sigint_timeout: float = 3.0, sigterm_timeout: float = 2.0
    ) -> ProcessResult:
        """Stop ``name``: SIGINT, then SIGTERM, then SIGKILL, each to its process group;
        return its :class:`ProcessResult`. Leftover members of its group are killed."""
        pgid = self.procs[name].pid
        for sig, timeout, label in (
            (signal.SIGINT, sigint_timeout, "SIGINT"),
            (signal.SIGTERM, sigterm_timeout, "SIGTERM"),
            (signal.SIGKILL, 5.0, "SIGKILL"),
        ):
            if name in self.results:
                break
            self._reap(name, block=False, stopped_by="exited")
            if name in self.results:
                break
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, signal.SIGCONT)  # a stopped process cannot handle signals
                os.killpg(pgid, sig)
            self._wait(name, timeout, label)
        return self.results[name]

    def stop(self, **timeouts: float) -> dict[str, ProcessResult]:
        """Stop every process, in reverse start order; return the results by name."""
        for name in reversed(list(self.procs)):
            try:
                self.stop_one(name, **timeouts)
            except Exception as exc:  # keep stopping the others
                print(f"procs: stopping {name} failed: {exc!r}", file=sys.stderr)
        return dict(self.results)

    def __enter__(self) -> ProcessGroup:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
