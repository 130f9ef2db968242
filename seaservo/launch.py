"""One host of a deployment: its Zenoh router and its services under one supervisor.

Owns what ``seaservo launch --role {vehicle,topside,sim}`` does on a host:

- the run config handed to the services: the role's TOML with the paths of ``[deploy]``
  resolved against the config file's directory and the mission clock (``scenario.t0``)
  fixed, written to ``<run-dir>/config.toml``;
- the safety checks before anything listens: a router endpoint on a non-loopback address
  must be ``tls/`` with this host's identity and certificates (nothing listens in the
  clear beyond 127.0.0.1), and every certificate file must exist;
- the router: opened from Python in router mode (:func:`common.bus.open_router`) with the
  role's json5 (access control) and mutual TLS from ``deploy.certs_dir``; the services are
  clients of it (``bus.mode = "client"``) and the routers meet over the tether;
- :class:`Supervisor`: starts the role's services in order (each must show its liveliness
  token within ``deploy.start_timeout_s`` before the next starts), restarts them by
  ``[deploy.restart]`` policy with at most ``deploy.max_restarts`` restarts per
  ``deploy.restart_window_s``, and stops everything in reverse order on SIGINT / SIGTERM.
  A required service that keeps failing stops the launch with exit code 1 and a message
  naming it, with the tail of its log.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
import tomllib
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common.bus import Bus, BusError, Router, open_router, open_session
from common.clock import now
from common.config import Config, ConfigError, build_config
from common.procs import ProcessGroup, ServiceSpec, write_toml

__all__ = [
    "ROLES",
    "LaunchError",
    "Supervisor",
    "check_endpoints",
    "launch",
    "monotonic_of_wall",
    "prepare_run_config",
    "role_services",
    "router_tls",
]

log = logging.getLogger("seaservo.launch")

ROLES = ("vehicle", "topside", "sim")

#: exit codes of ``seaservo launch``
EXIT_OK, EXIT_FAILED, EXIT_CONFIG = 0, 1, 2


class LaunchError(RuntimeError):
    """The launch cannot go on (bad deployment config, router refused, service gave up)."""


def role_services(cfg: Config, role: str) -> list[str]:
    """Return the services of ``role`` in start order (``[deploy.roles]``)."""
    if role not in ROLES:
        raise ConfigError(f"unknown role {role!r}; expected one of {', '.join(ROLES)}")
    return list(getattr(cfg.deploy.roles, role))


def monotonic_of_wall(t_wall: float) -> float:
    """Return the monotonic time (s) of the wall-clock (CLOCK_REALTIME, Unix s) ``t_wall``.

    Two hosts whose wall clocks are synchronised (NTP, PTP) agree on a mission start given
    as wall time; each converts it to its own monotonic clock once, at launch.
    """
    return now() + (t_wall - time.time())


def _deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _resolve(path: str, base_dir: Path) -> str:
    """Return ``path`` made absolute against ``base_dir`` ("" stays "")."""
    if not path:
        return path
    p = Path(path)
    return str(p if p.is_absolute() else (base_dir / p).resolve())


def prepare_run_config(
    config_file: Path | None,
    run_dir: Path,
    *,
    t0: float | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[Config, Path]:
    """Write the services' config of this launch to ``run_dir/config.toml``; return it loaded
    and its path.

    The user's TOML (or the defaults) gets ``overrides`` (a nested table) merged in, the
    paths ``deploy.certs_dir``, ``deploy.router_zenoh_config`` and ``bus.zenoh_config``
    resolved against the config file's directory, and ``scenario.t0 = t0`` (monotonic s)
    when given. Raises ConfigError for a missing, malformed or refused file.
    """
    table: dict[str, Any] = {}
    base_dir = Path.cwd()
    if config_file is not None:
        try:
            table = tomllib.loads(config_file.read_text(encoding="utf-8"))
        except FileNotFoundError as exc:
            raise ConfigError(f"config file not found: {config_file}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{config_file}: malformed TOML: {exc}") from exc
        base_dir = config_file.resolve().parent
    table = _deep_merge(table, overrides or {})
    deploy = dict(table.get("deploy", {}))
    for key in ("certs_dir", "router_zenoh_config"):
        if key in deploy:
            deploy[key] = _resolve(str(deploy[key]), base_dir)
    if deploy:
        table["deploy"] = deploy
    bus = dict(table.get("bus", {}))
    if bus.get("zenoh_config"):
        bus["zenoh_config"] = _resolve(str(bus["zenoh_config"]), base_dir)
        table["bus"] = bus
    if t0 is not None:
        table["scenario"] = {**table.get("scenario", {}), "t0": float(t0)}
    where = f"{config_file}: " if config_file is not None else ""
    try:
        cfg = build_config(table)
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from exc
    run_dir.mkdir(parents=True, exist_ok=True)
    return cfg, write_toml(run_dir / "config.toml", table)


def _host_of(endpoint: str) -> str:
    """Return the host part of a Zenoh endpoint ``proto/host:port[#...]``."""
    rest = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    host = rest.rsplit(":", 1)[0]
    return host.strip("[]")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def router_tls(cfg: Config) -> dict[str, Any]:
    """Return the Zenoh ``transport/link/tls`` settings of this host's router (mutual TLS
    with the certificates of ``deploy.identity`` in ``deploy.certs_dir``), or {} without an
    identity. Raises ConfigError naming a missing certificate file."""
    dep = cfg.deploy
    if not dep.identity:
        return {}
    d = Path(dep.certs_dir)
    files = {
        "root_ca_certificate": d / "ca.pem",
        "listen_certificate": d / f"{dep.identity}.pem",
        "listen_private_key": d / f"{dep.identity}.key",
        "connect_certificate": d / f"{dep.identity}.pem",
        "connect_private_key": d / f"{dep.identity}.key",
    }
    for key, path in files.items():
        if not path.is_file():
            raise ConfigError(
                f"deploy: {key} {path} not found (make it with: seaservo certs --out {d})"
            )
    tls: dict[str, Any] = {k: str(v) for k, v in files.items()}
    tls["enable_mtls"] = True
    return {"transport/link/tls": tls}


def check_endpoints(cfg: Config) -> None:
    """Refuse (ConfigError) a router or service endpoint that would listen beyond loopback
    in the clear: a non-loopback ``bus.router.listen`` / ``bus.listen`` entry must be
    ``tls/`` with ``deploy.identity`` set; a ``tls/`` endpoint needs the identity too."""
    entries = [("bus.router.listen", e) for e in cfg.bus.router.listen]
    entries += [("bus.listen", e) for e in cfg.bus.listen]
    entries += [("bus.router.connect", e) for e in cfg.bus.router.connect]
    for key, endpoint in entries:
        proto = endpoint.split("/", 1)[0]
        listening = key != "bus.router.connect"
        if listening and not _is_loopback(_host_of(endpoint)) and proto != "tls":
            raise ConfigError(
                f"'{key}' entry {endpoint!r} would listen beyond loopback without TLS;"
                " use tls/ with deploy.identity"
            )
        if proto == "tls" and not cfg.deploy.identity:
            raise ConfigError(f"'{key}' entry {endpoint!r} is TLS but deploy.identity is empty")


@dataclass
class _Track:
    """Supervision state of one service."""

    restarts: deque[float] = field(default_factory=deque)
    next_start: float | None = None  # a restart is due at this monotonic time
    done: bool = False  # ended and not to be restarted


class Supervisor:
    """Start, watch, restart and stop the services of one role (see the module docstring).

    ``specs`` in start order; ``bus`` is the session whose liveliness view tells which
    services are up. :meth:`run` returns the exit code of the launch.
    """

    def __init__(
        self,
        cfg: Config,
        specs: Sequence[ServiceSpec],
        bus: Bus,
        *,
        config_path: Path,
        log_dir: Path,
        stop: threading.Event,
        report: Callable[[str], None] = print,
    ) -> None:
        self.cfg = cfg
        self.specs = list(specs)
        self.bus = bus
        self.stop = stop
        self.report = report
        self.group = ProcessGroup(self.specs, config=config_path, log_dir=log_dir)
        self.tracks = {s.name: _Track() for s in self.specs}
        self.failure: str | None = None

    # -- policy --------------------------------------------------------------------

    def _policy(self, name: str) -> str:
        return str(getattr(self.cfg.deploy.restart, name, "on-failure"))

    def _should_restart(self, name: str, failed: bool) -> bool:
        policy = self._policy(name)
        return policy == "always" or (policy == "on-failure" and failed)

    def _failed(self, name: str, why: str, *, failed: bool = True) -> None:
        """Handle ``name`` having ended (``failed``: with an error) or failed to start:
        schedule a restart, or give up (a required service sets :attr:`failure`, which
        ends :meth:`run`; one that ended cleanly and is not restarted ends it with 0)."""
        track = self.tracks[name]
        t = now()
        window = self.cfg.deploy.restart_window_s
        while track.restarts and track.restarts[0] < t - window:
            track.restarts.popleft()
        if (
            self._should_restart(name, failed)
            and len(track.restarts) < self.cfg.deploy.max_restarts
        ):
            track.restarts.append(t)
            track.next_start = t + self.cfg.deploy.restart_delay_s
            self.report(
                f"seaservo launch: {name} {why}; restart {len(track.restarts)} of at most"
                f" {self.cfg.deploy.max_restarts} in {window:g} s"
            )
            return
        track.done = True
        if not failed:
            self.report(f"seaservo launch: {name} ended (exit 0), policy {self._policy(name)}")
            if name not in self.cfg.deploy.optional:
                self.failure = self.failure or ""
            return
        tail = self.group.log_tail(name, 1500).strip()
        message = (
            f"{name} {why} and keeps failing ({len(track.restarts)} restarts in"
            f" {window:g} s, policy {self._policy(name)})"
            + (f"\n--- last lines of {name}'s log ---\n{tail}" if tail else "")
        )
        if name in self.cfg.deploy.optional:
            self.report(f"seaservo launch: optional service {message}; going on without it")
        else:
            self.failure = message

    # -- running -------------------------------------------------------------------

    def _start(self, name: str) -> bool:
        """Start ``name`` and wait for its liveliness token; return whether it came up."""
        if name in self.group.procs:
            self.group.restart(name)
        else:
            self.group.start_one(name)
        deadline = now() + self.cfg.deploy.start_timeout_s
        while not self.stop.is_set():
            if self.bus.wait_alive([name], timeout=0.1):
                self.tracks[name].next_start = None
                log.info("launch: %s alive (pid %d)", name, self.group.pid(name))
                return True
            code = self.group.poll(name)
            if code is not None:
                self._failed(name, f"exited with {code} before it was alive", failed=True)
                return False
            if now() > deadline:
                self.group.stop_one(name)
                self._failed(name, f"was not alive within {self.cfg.deploy.start_timeout_s:g} s")
                return False
        return False

    def _bring_up(self, name: str) -> None:
        """Start ``name`` until it is alive, it is given up, or the launch stops."""
        while not self.stop.is_set() and self.failure is None:
            if self._start(name):
                return
            track = self.tracks[name]
            if track.done:
                return
            while track.next_start is not None and now() < track.next_start:
                if self.stop.wait(0.05):
                    return

    def run(self) -> int:
        """Start the services in order, supervise them until :attr:`stop` is set or a
        required service gives up, stop them all; return the exit code (0 stopped by a
        signal or all ended cleanly, 1 a required service failed)."""
        try:
            for spec in self.specs:
                self._bring_up(spec.name)
                if self.stop.is_set() or self.failure is not None:
                    break
            else:
                self.report("seaservo launch: up: " + ", ".join(s.name for s in self.specs))
            while not self.stop.is_set() and self.failure is None:
                for name, track in self.tracks.items():
                    if track.done:
                        continue
                    if track.next_start is not None:
                        if now() >= track.next_start:
                            self._bring_up(name)
                        continue
                    code = self.group.poll(name)
                    if code is not None:
                        self._failed(name, f"exited with {code}", failed=code != 0)
                if all(t.done for t in self.tracks.values()):
                    break
                self.stop.wait(0.1)
        finally:
            results = self.group.stop()
        for name, res in results.items():
            log.info("launch: %s stopped (%s, exit %d)", name, res.stopped_by, res.returncode)
        if self.failure:
            self.report(f"seaservo launch: giving up: {self.failure}")
            return EXIT_FAILED
        return EXIT_OK


def launch(
    role: str,
    config_file: Path | None,
    run_dir: Path,
    *,
    t0: float | None = None,
    stop: threading.Event | None = None,
    report: Callable[[str], None] = print,
) -> int:
    """Run ``role`` on this host until ``stop`` (or a required service gives up): write the
    run config, open the router, supervise the services; return the exit code.

    Raises ConfigError for a refused config and LaunchError when the router cannot open.
    """
    stop = stop or threading.Event()
    cfg, cfg_path = prepare_run_config(config_file, run_dir, t0=t0)
    names = role_services(cfg, role)
    if not names:
        raise ConfigError(f"deploy.roles.{role} is empty: nothing to launch")
    check_endpoints(cfg)
    extra = router_tls(cfg)
    zfile = cfg.deploy.router_zenoh_config
    if zfile and not Path(zfile).is_file():
        raise ConfigError(f"deploy.router_zenoh_config file not found: {zfile}")
    try:
        router: Router = open_router(cfg, zenoh_file=zfile or None, extra=extra)
    except BusError as exc:
        raise LaunchError(str(exc)) from exc
    report(
        f"seaservo launch: role {role}, router on {', '.join(router.listen)}"
        + (f" -> {', '.join(cfg.bus.router.connect)}" if cfg.bus.router.connect else "")
        + (f", identity {cfg.deploy.identity}" if cfg.deploy.identity else ", no TLS")
        + (f", t0 {cfg.scenario.t0:.3f}" if cfg.scenario.t0 >= 0 else "")
    )
    try:
        with open_session(cfg, "launcher", alive=False) as bus:
            sup = Supervisor(
                cfg,
                [ServiceSpec(n) for n in names],
                bus,
                config_path=cfg_path,
                log_dir=run_dir / "logs",
                stop=stop,
                report=report,
            )
            return sup.run()
    except BusError as exc:
        raise LaunchError(f"cannot reach this host's router: {exc}") from exc
    finally:
        router.close()
