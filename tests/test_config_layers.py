"""Config a user can layer: the defaults, ``SEASERVO_CONFIG``'s files, ``--config`` files in
order, ``--set`` values; every layer checked as a config is, errors naming the layer, and
``seaservo config show`` saying where each value came from."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import ConfigError
from common.config_layers import (
    ENV_VAR,
    build_layered,
    file_layer,
    merge_layers,
    set_layer,
    user_layers,
)
from seaservo.procs import write_toml

REPO = Path(__file__).resolve().parents[1]


def _seaservo(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "seaservo.cli", *argv],
        cwd=REPO, capture_output=True, text=True, timeout=120,
        env={k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None},
    )  # fmt: skip


def test_files_layer_in_order_and_each_value_keeps_the_layer_that_set_it(tmp_path: Path) -> None:
    a = write_toml(tmp_path / "a.toml", {"mpc": {"N": 12}, "scenario": {"seed": 4}})
    b = write_toml(tmp_path / "b.toml", {"mpc": {"N": 15}})
    cfg, table, origin = build_layered(user_layers([a, b], ["scenario.seed=7"], environ={}))
    assert (cfg.mpc.N, cfg.scenario.seed) == (15, 7)
    assert table == {"mpc": {"N": 15}, "scenario": {"seed": 7}}
    assert origin == {"mpc.N": str(b), "scenario.seed": "--set"}


def test_a_relative_path_is_taken_from_the_directory_of_its_own_file(tmp_path: Path) -> None:
    (tmp_path / "etc").mkdir()
    f = write_toml(tmp_path / "etc" / "v.toml", {"camera": {"calibration_file": "cam.yaml"}})
    layer = file_layer(f)
    assert layer.table["camera"]["calibration_file"] == str(tmp_path / "etc" / "cam.yaml")


@pytest.mark.parametrize(
    ("text", "value"),
    [("20", 20), ("0.5", 0.5), ("true", True), ("[1, 2.5]", [1, 2.5]), ("periodic", "periodic"),
     ('"a b"', "a b"), ("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550")],
)  # fmt: skip
def test_a_set_value_is_read_as_toml_and_a_bare_word_as_a_string(text: str, value: object) -> None:
    # the layer reads the value; its type is checked with the merged config (build_layered)
    assert set_layer([f"mavlink.url={text}"]).table == {"mavlink": {"url": value}}


@pytest.mark.parametrize(
    ("item", "named"),
    [("mpc.N", "write section.key=value"), ("N=20", "write section.key=value"),
     ("mpc.horizon=10", "unknown config key 'mpc.horizon'"), ("nope.x=1", "'nope'")],
)  # fmt: skip
def test_a_broken_set_is_refused_naming_it(item: str, named: str) -> None:
    with pytest.raises(ConfigError, match="--set") as exc:
        set_layer([item])
    assert named in str(exc.value)


def test_every_layer_is_checked_alone_and_an_error_names_the_layer(tmp_path: Path) -> None:
    good = write_toml(tmp_path / "good.toml", {"mpc": {"N": 12}})
    typo = write_toml(tmp_path / "typo.toml", {"mpc": {"horizon": 12}})
    with pytest.raises(ConfigError, match=rf"{typo.name}: unknown config key 'mpc.horizon'"):
        user_layers([good, typo], environ={})
    small = write_toml(tmp_path / "small.toml", {"mpc": {"N": 1}})
    with pytest.raises(ConfigError, match=rf"{small.name}: 'mpc.N' must be in \[2, 200\]"):
        build_layered(user_layers([good, small], environ={}))
    wrong = write_toml(tmp_path / "wrong.toml", {"mpc": {"N": "twenty"}})
    with pytest.raises(ConfigError, match=rf"{wrong.name}: invalid config.*\$\.mpc\.N"):
        build_layered(user_layers([good, wrong], environ={}))
    # a value that is right alone but wrong with another layer's: named with the layers
    with pytest.raises(ConfigError, match="--set"):
        build_layered(user_layers([good], ["scenario.x_in=[-1.2, 3.0, 0.1, 0.4]"], environ={}))


def test_seaservo_config_comes_before_the_command_line(tmp_path: Path) -> None:
    env1 = write_toml(tmp_path / "e1.toml", {"mpc": {"N": 11}, "scenario": {"seed": 3}})
    env2 = write_toml(tmp_path / "e2.toml", {"mpc": {"N": 13}})
    cli = write_toml(tmp_path / "cli.toml", {"scenario": {"seed": 5}})
    environ = {ENV_VAR: f"{env1}{os.pathsep}{env2}"}
    layers = user_layers([cli], environ=environ)
    _, origin = merge_layers(layers)
    assert origin == {"mpc.N": f"{ENV_VAR}: {env2}", "scenario.seed": str(cli)}
    assert user_layers([cli], environ=environ, use_env=False)[0].source == str(cli)


def test_config_show_prints_the_effective_config_with_the_source_of_each_value(
    tmp_path: Path,
) -> None:
    env = write_toml(tmp_path / "env.toml", {"mpc": {"N": 11}})
    cli = write_toml(tmp_path / "cli.toml", {"trigger": {"sigma": 0.5}})
    done = _seaservo("config", "show", "--config", str(cli), "--set", "scenario.seed=9",
                     env={ENV_VAR: str(env)})  # fmt: skip
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("# effective configuration (defaults < ")
    assert "N = 11" in done.stdout and f"# {ENV_VAR}: {env}" in done.stdout
    assert any(ln.startswith("sigma = 0.5") and ln.endswith(f"# {cli}") for ln in lines)
    assert any(ln.startswith("seed = 9") and ln.endswith("# --set") for ln in lines)
    assert any(ln.startswith("dt = 0.15") and ln.endswith("# defaults") for ln in lines)
    as_json = _seaservo("config", "show", "--set", "scenario.seed=9", "--json", "--changed",
                        env={ENV_VAR: ""})  # fmt: skip
    shown = json.loads(as_json.stdout)
    assert shown["config"] == {"scenario": {"seed": 9}}
    assert shown["sources"] == {"scenario.seed": "--set"}
    assert shown["layers"] == ["defaults", "--set"]


def test_every_command_refuses_a_broken_layer_the_same_way(tmp_path: Path) -> None:
    bad = write_toml(tmp_path / "bad.toml", {"trigger": {"sigma": 2.0}})
    for argv in (["config", "show"], ["sim", "--out", str(tmp_path / "s")],
                 ["demo", "--out", str(tmp_path / "d")], ["target", "--out", str(tmp_path / "t")],
                 ["launch", "--role", "sim", "--run-dir", str(tmp_path / "l")]):  # fmt: skip
        done = _seaservo(*argv, "--config", str(bad))
        assert done.returncode == 2, (argv, done.stderr)
        assert f"{bad}: 'trigger.sigma' must be in (0, 1)" in done.stderr, (argv, done.stderr)
        assert done.stdout == "", argv


def test_building_a_config_leaves_the_callers_table_as_it_was() -> None:
    """The demo builds one config per policy from the same user table: the overrides of
    the first (its mission clock, ports) must not leak into the second."""
    from common.config import build_config

    table = {"scenario": {"seed": 3}, "bus": {"ports": {"planner": 17001}}}
    build_config(table, {"scenario.t0": 5.0, "bus.ports.planner": 17002})
    assert table == {"scenario": {"seed": 3}, "bus": {"ports": {"planner": 17001}}}
