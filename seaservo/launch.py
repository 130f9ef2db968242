"""One host of a deployment: its Zenoh router and its services under one supervisor.

Owns what ``seaservo launch --role {vehicle,topside,sim}`` does on a host:

- the run config handed to the services: the role's TOML files (a role config, then
  overlays such as ``deploy/sim-vehicle.toml``, each merged over the one before) with the
  paths of ``[deploy]`` resolved against the directory of the file that names them and the
  mission clock (``scenario.t0``) fixed, written to ``<run-dir>/config.toml``;
- the safety checks before anything listens: a router endpoint on a non-loopback address
  must be ``tls/`` with this host's identity and certificates (nothing listens in the
  clear beyond 127.0.0.1), every certificate file must exist and be readable by this
  user, and no access-control subject may trust an interface for a TLS link;
- the router: opened from Python in router mode (:func:`common.bus.open_router`) with the
  role's json5 (access control) and mutual TLS from ``deploy.certs_dir``; the services are
  clients of it (``bus.mode = "client"``) and the routers meet over the tether;
- :class:`Supervisor`: starts the role's services in order (each must show its liveliness
  token within ``deploy.start_timeout_s`` before the next starts), restarts them by
  ``[deploy.restart]`` policy with at most ``deploy.max_restarts`` restarts per
  ``deploy.restart_window_s``, and stops everything in reverse order on SIGINT / SIGTERM.
  A required service that keeps failing stops the launch with exit code 1 and a message
  naming it, with the tail of its log;
- the mission as this host sees it (:class:`seaservo.observe.MissionMonitor`): a status
  line every ``deploy.status_period_s``, the end of the mission once it has flown
  ``scenario.duration_s`` (the role then stops cleanly, exit 0) and ``<run-dir>/summary.json``;
- what the router refused (:mod:`seaservo.router_watch`): Zenoh's own log of refused TLS
  connections and access-control denials, reported in the launcher's output and counted in
  the Health message ``router-<role>``.

A service's liveliness token is what "ready" means: ``up`` is announced once every
service's token is seen (the actuator declares its token once the vehicle answered its
handshake). The recorder, when a role lists it, writes ``<run-dir>/recording.rrd``.

Nothing here does I/O at import time.
"""

from __future__ import annotations

import getpass
import ipaddress
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from common import keys
from common.bus import Bus, BusError, Router, open_router, open_session
from common.clock import now
from common.config import Config, ConfigError, merge_tables
from common.config_layers import Layer, build_layered, file_layer
from common.messages import Health
from seaservo.observe import MissionMonitor
from seaservo.procs import ProcessGroup, ServiceSpec, write_toml
from seaservo.report import _jsonable
from seaservo.router_watch import RouterWatch, ZenohLogCapture

__all__ = [
    "ROLES",
    "LaunchError",
    "Supervisor",
    "check_acl",
    "check_endpoints",
    "launch",
    "monotonic_of_wall",
    "prepare_run_config",
    "role_services",
    "router_tls",
    "service_specs",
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


def prepare_run_config(
    config_files: Path | Sequence[Path | Layer] | None,
    run_dir: Path,
    *,
    t0: float | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[Config, Path]:
    """Write the services' config of this launch to ``run_dir/config.toml``; return it loaded
    and its path.

    ``config_files``: the user's layers in order (:mod:`common.config_layers`): TOML files
    (a role config, then overlays), each merged over the ones before after its paths
    (:data:`common.config_layers.PATH_KEYS`: certificates, json5 files, the camera
    calibration) were resolved against its own directory, or layers already read (the
    ``SEASERVO_CONFIG`` files, ``--set``); or only the defaults. Then ``overrides`` (a
    nested table) and ``scenario.t0 = t0`` (monotonic s) when given. Raises ConfigError
    for a missing, malformed or refused layer, naming it.
    """
    if config_files is None:
        given: list[Path | Layer] = []
    elif isinstance(config_files, Path):
        given = [config_files]
    else:
        given = list(config_files)
    layers = [c if isinstance(c, Layer) else file_layer(c) for c in given]
    extra: dict[str, Any] = dict(overrides or {})
    if t0 is not None:
        extra = merge_tables(extra, {"scenario": {"t0": float(t0)}})
    if extra:
        layers.append(Layer("launch", extra))
    cfg, table, _ = build_layered(layers)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        return cfg, write_toml(run_dir / "config.toml", table)
    except OSError as exc:
        raise ConfigError(
            f"cannot write the run directory {run_dir}: {exc.strerror} (it must be writable"
            " by the user that runs the role: docs/deploy.md)"
        ) from exc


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
    identity. Raises ConfigError naming a missing certificate file, or one this process's
    user cannot read (the key's mode and group: docs/deploy.md, step 3)."""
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
        try:
            path.open("rb").close()
        except FileNotFoundError:
            raise ConfigError(
                f"deploy: {key} {path} not found (make it with: seaservo certs --out {d})"
            ) from None
        except OSError as exc:
            raise ConfigError(
                f"deploy: {key} {path}: {exc.strerror} for user {getpass.getuser()!r} (the"
                " user that runs the role must read it: docs/deploy.md, step 3)"
            ) from None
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


def service_specs(names: Sequence[str], run_dir: Path, config_path: Path) -> list[ServiceSpec]:
    """Return the process specs of ``names``: ``python -m services.<name> --config
    <run config>``; the recorder also gets ``--rrd <run_dir>/recording.rrd``."""
    specs = []
    for name in names:
        if name == "recorder":
            argv = [sys.executable, "-m", "services.recorder", "--config", str(config_path)]
            argv += ["--rrd", str(run_dir / "recording.rrd")]
            specs.append(ServiceSpec(name, argv=argv))
        else:
            specs.append(ServiceSpec(name))
    return specs


#: Link protocols of a tether (authenticated by a certificate): no ACL subject may trust
#: them for an interface alone.
TETHER_PROTOCOLS = frozenset({"tls", "quic"})


def check_acl(zenoh_file: str) -> list[str]:
    """Refuse (ConfigError) a router json5 whose access control trusts a link for its
    interface (or zid, user name) alone on a tether protocol: a subject without
    ``cert_common_names`` must name ``link_protocols`` and none of TLS / QUIC, or a tether
    over that interface (one machine: over lo) would bypass the certificate checks.

    Returns the ids of the access control's subjects ([] when it is off)."""
    try:
        zc = zenoh.Config.from_file(zenoh_file)
        acl = json.loads(zc.get_json("access_control"))
    except (zenoh.ZError, ValueError) as exc:
        raise ConfigError(f"deploy.router_zenoh_config {zenoh_file}: {exc}") from exc
    if not isinstance(acl, dict) or not acl.get("enabled"):
        return []
    subjects = acl.get("subjects") or []
    for subject in subjects:
        if subject.get("cert_common_names"):
            continue
        protocols = subject.get("link_protocols")
        if not protocols or TETHER_PROTOCOLS & {str(p) for p in protocols}:
            raise ConfigError(
                f"{zenoh_file}: access_control subject {subject.get('id')!r} trusts"
                f" {subject.get('interfaces') or 'any interface'} without a certificate name"
                f" for {protocols or 'every link protocol'}: a tether on"
                " that interface would bypass the certificate checks; give it link_protocols:"
                ' ["tcp"] (docs/deploy.md, "Security on the tether")'
            )
    return [str(subject.get("id")) for subject in subjects]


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
        tick: Callable[[], bool] | None = None,
    ) -> None:
        self.cfg = cfg
        self.specs = list(specs)
        self.bus = bus
        self.stop = stop
        self.report = report
        self.tick = tick
        self.group = ProcessGroup(self.specs, config=config_path, log_dir=log_dir)
        self.tracks = {s.name: _Track() for s in self.specs}
        self.failure: str | None = None
        self.finished = False  # ``tick`` said the work is done (the mission flew its duration)
        self.up = False  # every service came alive once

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
        """Start the services in order, supervise them until :attr:`stop` is set, a
        required service gives up or ``tick`` (called about every 0.1 s once all are up)
        returns True, stop them all; return the exit code (0 stopped by a signal, finished
        or all ended cleanly, 1 a required service failed)."""
        try:
            for spec in self.specs:
                self._bring_up(spec.name)
                if self.stop.is_set() or self.failure is not None:
                    break
            else:
                self.up = True
                self.report("seaservo launch: up: " + ", ".join(s.name for s in self.specs))
            while not self.stop.is_set() and self.failure is None:
                if self.up and self.tick is not None and self.tick():
                    self.finished = True
                    break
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


def _check_start_in(names: Sequence[str], role: str) -> None:
    """Refuse ``--start-in`` (ConfigError) for a role that does not run both the planner
    and the actuator: with two launchers each would take its own "now"."""
    if not {"planner", "actuator"} <= set(names):
        raise ConfigError(
            f"--start-in is for one launcher that runs the whole mission (planner and"
            f" actuator); role {role} runs {', '.join(names)}: give every launcher the same"
            " --start-at UNIX_S (synchronised clocks), or neither (the planner starts the"
            " mission, docs/deploy.md 'Mission clock across hosts')"
        )


class _MissionWatch:
    """The launcher's ``tick``: the status line, the router's Health, the mission's end."""

    def __init__(
        self,
        cfg: Config,
        role: str,
        bus: Bus,
        monitor: MissionMonitor,
        watch: RouterWatch,
        report: Callable[[str], None],
    ) -> None:
        self.cfg, self.role, self.bus = cfg, role, bus
        self.monitor, self.watch, self.report = monitor, watch, report
        self._next_status = now() + cfg.deploy.status_period_s
        self._next_health = now()

    def publish_health(self, state: str = "ok") -> None:
        """Publish the router's Health (refusals counted, recent ones as alarms)."""
        k = self.monitor.step()
        try:
            self.bus.publish(
                keys.health_key(self.cfg.bus.vehicle_id, f"router-{self.role}"),
                Health(
                    stamp=now(),
                    k=-1 if k is None else k,
                    service=f"router-{self.role}",
                    state=state,
                    counters=self.watch.counters(),
                    alarms=self.watch.alarms(),
                ),
            )
        except (BusError, ValueError) as exc:
            log.warning("launch: cannot publish the router's Health: %s", exc)

    def __call__(self) -> bool:
        """Report and publish what is due; return True once the mission has ended."""
        t = now()
        if t >= self._next_health:
            self._next_health = t + self.cfg.services.health_period_s
            self.publish_health()
        period = self.cfg.deploy.status_period_s
        if period > 0 and t >= self._next_status:
            self._next_status = t + period
            self.report(f"seaservo launch: {self.monitor.status_line()}")
        return self.monitor.ended()


def write_summary(
    monitor: MissionMonitor, run_dir: Path, *, ended: bool, failed: bool = False
) -> dict[str, Any]:
    """Write ``run_dir/summary.json`` (the mission as this host saw it); return it.
    ``ended``: it flew its duration; ``failed``: a required service gave up."""
    summary = monitor.summary(ended=ended, failed=failed)
    (run_dir / "summary.json").write_text(json.dumps(_jsonable(summary), indent=2))
    return summary


def _summary_line(summary: Mapping[str, Any]) -> str:
    """Return one line of a mission summary: steps, convergence by estimate (and truth)."""
    est = summary["estimate"]
    if not summary["steps"]:
        return "no mission flown (no plan reached the actuator)"
    text = (
        f"{summary['steps']} steps, {len(summary['triggers'])} plans seen; estimate: final"
        f" error {est['final_error']:.3f} m, settled {est['settled_error']:.3f} m,"
        f" {'converged' if est['converged'] else 'NOT converged'}"
    )
    if summary.get("ground_truth") and "final_error" in summary:
        text += (
            f"; truth: final error {summary['final_error']:.3f} m, settled"
            f" {summary['settled_error']:.3f} m,"
            f" {'converged' if summary['converged'] else 'NOT converged'}, constraint"
            f" violation {summary['max_state_violation']:.3g}"
        )
    return text


def launch(
    role: str,
    config_files: Path | Sequence[Path | Layer] | None,
    run_dir: Path,
    *,
    t0: float | None = None,
    start_in: bool = False,
    stop: threading.Event | None = None,
    report: Callable[[str], None] = print,
) -> int:
    """Run ``role`` on this host until the mission has flown ``scenario.duration_s``,
    ``stop`` is set, or a required service gives up: write the run config, open the router
    (with its refusals watched), supervise the services, report the mission's status,
    write ``run_dir/summary.json``; return the exit code.

    ``start_in``: ``t0`` came from ``--start-in`` (refused unless the role runs the planner
    and the actuator). Raises ConfigError for a refused config and LaunchError when the
    router cannot open.
    """
    stop = stop or threading.Event()
    cfg, cfg_path = prepare_run_config(config_files, run_dir, t0=t0)
    names = role_services(cfg, role)
    if not names:
        raise ConfigError(f"deploy.roles.{role} is empty: nothing to launch")
    if start_in:
        _check_start_in(names, role)
    check_endpoints(cfg)
    extra = router_tls(cfg)
    zfile = cfg.deploy.router_zenoh_config
    if zfile and not Path(zfile).is_file():
        raise ConfigError(f"deploy.router_zenoh_config file not found: {zfile}")
    subjects = check_acl(zfile) if zfile else []
    watch = RouterWatch(report)
    capture = ZenohLogCapture(cfg.deploy.zenoh_log, watch.on_line)
    try:
        try:
            router: Router = open_router(cfg, zenoh_file=zfile or None, extra=extra)
        except BusError as exc:
            raise LaunchError(str(exc)) from exc
        try:
            acl = f"access control subjects {', '.join(subjects)}" if subjects else "no ACL"
            return _run_role(cfg, role, names, router, watch, cfg_path, run_dir, stop, report, acl)
        finally:
            router.close()
    finally:
        capture.close()


def _run_role(
    cfg: Config,
    role: str,
    names: Sequence[str],
    router: Router,
    watch: RouterWatch,
    cfg_path: Path,
    run_dir: Path,
    stop: threading.Event,
    report: Callable[[str], None],
    acl: str,
) -> int:
    """Supervise the role's services over ``router``; return the exit code (see launch).
    ``acl`` says what the router's access control is, for the first line."""
    links = router.session.info.declare_link_events_listener(watch.on_link_event, history=True)
    report(
        f"seaservo launch: role {role}, router on {', '.join(router.listen)}"
        + (f" -> {', '.join(cfg.bus.router.connect)}" if cfg.bus.router.connect else "")
        + (f", identity {cfg.deploy.identity}" if cfg.deploy.identity else ", no TLS")
        + f", {acl}"
        + (f", t0 {cfg.scenario.t0:.3f}" if cfg.scenario.t0 >= 0 else "")
        + f", mission {cfg.scenario.duration_s:g} s"
    )
    try:
        with open_session(cfg, "launcher", alive=False) as bus:
            monitor = MissionMonitor(cfg)
            monitor.attach(bus)
            tick = _MissionWatch(cfg, role, bus, monitor, watch, report)
            sup = Supervisor(
                cfg,
                service_specs(names, run_dir, cfg_path),
                bus,
                config_path=cfg_path,
                log_dir=run_dir / "logs",
                stop=stop,
                report=report,
                tick=tick,
            )
            code = sup.run()
            if sup.up:
                time.sleep(0.2)  # the services' last Health messages
                tick.publish_health("stopped")
                summary = write_summary(
                    monitor, run_dir, ended=sup.finished, failed=sup.failure is not None
                )
                how = "over" if sup.finished else "stopped"
                report(
                    f"seaservo launch: mission {how}: {_summary_line(summary)};"
                    f" summary in {run_dir / 'summary.json'}"
                )
            return code
    except BusError as exc:
        raise LaunchError(f"cannot reach this host's router: {exc}") from exc
    finally:
        links.undeclare()
