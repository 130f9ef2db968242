"""Fault tolerance: a malformed or unsafe config is refused before anything arms
(docs/failure-modes.md). ``seaservo demo`` and ``seaservo launch`` exit 2 naming the key,
and start no process (no log of a service is created)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

BAD = {
    # the input box (9) beyond what the vehicle can do
    "bounds": ("[limits]\nu_bar = 0.9\n[mavlink]\nmanual_gain_u = 1000.0\n", "vehicle.max_u"),
    # a start from which the target is not in view: infeasible (8a)-(8c)
    "infeasible_start": ("[scenario]\nx_in = [-1.2, 2.0, 0.1, 0.4]\n", "scenario.x_in"),
    # not TOML at all
    "malformed": ("[limits\nu_bar = \n", "TOML"),
    # a wrong type
    "wrong_type": ('[planner]\njump_gate_m = "far"\n', "planner"),
    # an unknown key (a typo must not silently fall back to a default)
    "unknown_key": ("[vehicle]\nfs_gcs_timout_s = 1.0\n", "fs_gcs_timout_s"),
}


def _run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "seaservo.cli", *argv],
        cwd=cwd, capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_is_refused_before_anything_starts(case: str, tmp_path: Path) -> None:
    text, named = BAD[case]
    bad = tmp_path / "bad.toml"
    bad.write_text(text, encoding="utf-8")
    root = Path(__file__).resolve().parents[1]
    demo = _run(["demo", "--config", str(bad), "--out", str(tmp_path / "demo")], root)
    assert demo.returncode == 2, demo.stderr
    assert named in demo.stderr, demo.stderr
    assert not (tmp_path / "demo" / "logs").exists()
    launch = _run(
        ["launch", "--role", "sim", "--config", str(bad), "--run-dir", str(tmp_path / "l")], root
    )
    assert launch.returncode == 2, launch.stderr
    assert named in launch.stderr, launch.stderr
    assert not (tmp_path / "l" / "logs").exists()
