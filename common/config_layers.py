"""Layered configuration: the defaults, then config files in order, then ``--set`` values.

Owns the one way every ``seaservo`` command builds its Config from what a user gives:

1. the packaged defaults (``common/default.toml``, the source of every default value);
2. the files named by the environment variable :data:`ENV_VAR` (``SEASERVO_CONFIG``,
   several joined with ``:``), in order;
3. the ``--config`` files, in order, each merged over the ones before;
4. the ``--set section.key=value`` assignments, in order (the value is read as a TOML
   value; a bare word is a string: ``--set trigger.policy=periodic``).

A relative path in a file (the keys of :data:`PATH_KEYS`: certificates, Zenoh's json5
files, the camera calibration) is taken from that file's directory. Every layer is checked
alone for unknown keys and tables (the error names the layer), and the merged table goes
through the same :func:`common.config.build_config` as any config: types, ranges and the
feasibility of the start; an error names the key and the layer that set it.
:func:`merge_layers` also returns where each value came from, for ``seaservo config show``.

The services' own ``--config`` (``python -m services.X``) is the complete run config a
launcher wrote; they load it alone (:func:`common.config.load_config`), not this stack, so
that an environment variable cannot change a running mission behind the launcher's back.
Nothing here does I/O at import time.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import (
    Config,
    ConfigError,
    build_config,
    default_table,
    merge_tables,
    read_table,
)

__all__ = [
    "DEFAULTS",
    "ENV_VAR",
    "PATH_KEYS",
    "Layer",
    "build_layered",
    "dotted",
    "env_layers",
    "file_layer",
    "merge_layers",
    "set_layer",
    "user_layers",
]

#: The environment variable naming config files under the command line's (``:``-separated).
ENV_VAR = "SEASERVO_CONFIG"
#: The source name of a value nobody set.
DEFAULTS = "defaults"

#: The config keys that name files: a relative path in a file is taken from that file's
#: directory (in a ``--set`` value, from the working directory).
PATH_KEYS: tuple[tuple[str, str], ...] = (
    ("deploy", "certs_dir"),
    ("deploy", "router_zenoh_config"),
    ("bus", "zenoh_config"),
    ("camera", "calibration_file"),
)

_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)+")


@dataclass(frozen=True)
class Layer:
    """One layer of a configuration: its nested TOML ``table`` and its ``source`` (a file
    path, ``SEASERVO_CONFIG: <path>``, ``--set`` or an internal name such as ``demo``)."""

    source: str
    table: dict[str, Any]


def dotted(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Return the leaves of the TOML ``table`` as dotted keys (``{"a": {"b": 1}}`` ->
    ``{"a.b": 1}``)."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        where = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out |= dotted(value, where + ".")
        else:
            out[where] = value
    return out


def _resolve(path: str, base_dir: Path) -> str:
    """Return ``path`` made absolute against ``base_dir`` ("" stays "")."""
    if not path:
        return path
    p = Path(path)
    return str(p if p.is_absolute() else (base_dir / p).resolve())


def _check(layer: Layer) -> Layer:
    """Return ``layer`` once its keys and tables exist in the defaults; raise ConfigError
    naming the layer and the key otherwise."""
    try:
        merge_tables(default_table(), layer.table, known_only=True)
    except ConfigError as exc:
        raise ConfigError(f"{layer.source}: {exc}") from exc
    return layer


def file_layer(path: str | Path, source: str | None = None) -> Layer:
    """Return the layer of the TOML file at ``path``, its :data:`PATH_KEYS` made absolute
    against the file's directory. ``source`` names it (default: the path). Raises
    ConfigError for a missing, unreadable or malformed file or an unknown key."""
    p = Path(path)
    table = read_table(p)
    base_dir = p.resolve().parent
    for section, key in PATH_KEYS:
        sub = table.get(section)
        if isinstance(sub, dict) and isinstance(sub.get(key), str) and sub[key]:
            sub[key] = _resolve(sub[key], base_dir)
    return _check(Layer(source or str(p), table))


def _value(text: str) -> Any:
    """Return the TOML value of ``text`` (``20``, ``0.5``, ``true``, ``[1, 2]``,
    ``"a b"``), or ``text`` itself when it is not one (a bare word is a string)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def set_layer(assignments: Sequence[str], source: str = "--set") -> Layer:
    """Return the layer of ``--set section.key=value`` assignments (later ones win).

    Raises ConfigError naming the assignment when it has no ``=``, its key is not a dotted
    ``section.key`` or is unknown."""
    table: dict[str, Any] = {}
    for item in assignments:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not _KEY.fullmatch(key):
            raise ConfigError(
                f"{source} {item!r}: write section.key=value (e.g. mpc.N=20, "
                "trigger.policy=periodic)"
            )
        *parents, leaf = key.split(".")
        node = table
        for part in parents:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{source} {item!r}: '{part}' was set as a value before")
            node = child
        node[leaf] = _value(text.strip())
    return _check(Layer(source, table))


def env_layers(environ: Mapping[str, str] | None = None) -> list[Layer]:
    """Return the layers of the files in :data:`ENV_VAR` (``:``-separated; empty parts
    are skipped), each named ``SEASERVO_CONFIG: <path>``."""
    value = (os.environ if environ is None else environ).get(ENV_VAR, "")
    return [file_layer(p, f"{ENV_VAR}: {p}") for p in value.split(os.pathsep) if p.strip()]


def user_layers(
    files: Sequence[str | Path] | None = None,
    sets: Sequence[str] | None = None,
    *,
    environ: Mapping[str, str] | None = None,
    use_env: bool = True,
) -> list[Layer]:
    """Return a command's layers in order: :data:`ENV_VAR`'s files (unless ``use_env`` is
    False), the ``files`` (``--config``), then the ``sets`` (``--set``) as one layer."""
    layers = env_layers(environ) if use_env else []
    layers += [file_layer(f) for f in files or []]
    if sets:
        layers.append(set_layer(sets))
    return layers


def merge_layers(layers: Sequence[Layer]) -> tuple[dict[str, Any], dict[str, str]]:
    """Return the user table of ``layers`` merged in order (not over the defaults) and
    ``{dotted key: source}`` of the layer that set each of its values last."""
    table: dict[str, Any] = {}
    origin: dict[str, str] = {}
    for layer in layers:
        table = merge_tables(table, layer.table)
        origin |= dict.fromkeys(dotted(layer.table), layer.source)
    return table, origin


def _named(message: str) -> str | None:
    """Return the dotted config key an error ``message`` names, or None."""
    m = re.search(r"\$\.([A-Za-z0-9_.]+)", message) or re.search(
        r"'([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_]+)+)'", message
    )
    return m.group(1) if m else None


def build_layered(
    layers: Sequence[Layer], overrides: Mapping[str, Any] | None = None
) -> tuple[Config, dict[str, Any], dict[str, str]]:
    """Return the validated Config of ``layers`` over the defaults (then the dotted
    ``overrides`` of the calling command), the merged user table and the source of each
    of its keys.

    Raises ConfigError: for a broken layer, naming it; for a broken merged config, naming
    the key and the layer that set it (every layer when the key kept its default)."""
    table, origin = merge_layers(layers)
    try:
        cfg = build_config(table, dict(overrides or {}))
    except ConfigError as exc:
        text = str(exc)
        key = _named(text)
        if key is not None and key in origin:
            where = origin[key]
        else:  # a default value, refused with what the layers set
            where = ", ".join(dict.fromkeys(layer.source for layer in layers))
        raise ConfigError(f"{where}: {text}" if where else text) from exc
    return cfg, table, origin
