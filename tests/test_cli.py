"""The ``seaservo`` command line guides: a version, help for every command and option with
its default, errors on stderr with the documented exit codes, ``--quiet``, ``--json`` and a
progress line on stderr."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from seaservo.cli import COMMANDS, EXIT_CODES, build_parser, command_parser, main, version

REPO = Path(__file__).resolve().parents[1]


def _seaservo(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """Run ``python -m seaservo.cli ARGV`` from the repository; return what it did."""
    return subprocess.run(
        [sys.executable, "-m", "seaservo.cli", *argv],
        cwd=REPO, capture_output=True, text=True, timeout=300,
        env={**os.environ, **(env or {})},
    )  # fmt: skip


def test_version_prints_the_installed_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.strip() == f"seaservo {version()}" and version() != "unknown"


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_of_every_command_has_help_and_states_its_default(name: str) -> None:
    parser, _ = command_parser(name)
    assert parser.description, name
    text = parser.format_help()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, (name, action.dest)
        has_default = action.default not in (None, False, [], argparse.SUPPRESS)
        if has_default and action.option_strings:
            assert "(default" in parser._get_formatter()._format_action(action), (name, action)
    assert "exit codes:" in text and "``" not in text


def test_top_level_help_lists_every_command_without_markup() -> None:
    text = build_parser().format_help()
    assert all(name in text for name in COMMANDS)
    assert "``" not in text and ":class:" not in text
    assert all(f"{code:>3}" in text for code in EXIT_CODES)


def test_an_unknown_command_is_bad_usage_on_stderr() -> None:
    done = _seaservo("fly")
    assert done.returncode == 2 and done.stdout == ""
    assert "invalid choice" in done.stderr


def test_errors_go_to_stderr_with_their_exit_code(tmp_path: Path) -> None:
    record = _seaservo("video", "--out", str(tmp_path / "m.mkv"), "--frames", "0")
    assert record.returncode == 2 and record.stdout == ""
    assert "--frames must be >= 1" in record.stderr
    certs = _seaservo("certs", "--out", str(tmp_path / "c"), "--renew", "laptop")
    assert certs.returncode == 1 and certs.stdout == ""
    assert "--renew laptop" in certs.stderr
    refused = _seaservo("sim", "--set", "mpc.N=1", "--out", str(tmp_path / "s"))
    assert refused.returncode == 2 and refused.stdout == ""
    assert "--set: 'mpc.N' must be in [2, 200]" in refused.stderr


def test_an_old_command_name_still_runs_its_new_command_and_says_so(tmp_path: Path) -> None:
    done = _seaservo("record", "--out", str(tmp_path / "m.mkv"), "--frames", "0")
    assert done.returncode == 2 and done.stdout == ""
    assert "'record' is now 'seaservo video'" in done.stderr
    assert "seaservo video: --frames must be >= 1" in done.stderr


def test_json_prints_only_the_summary_and_the_progress_goes_to_stderr(tmp_path: Path) -> None:
    done = _seaservo(
        "sim", "--duration", "6", "--no-recording", "--json", "--out", str(tmp_path / "s")
    )
    assert done.returncode in (0, 1), done.stderr
    summary = json.loads(done.stdout)
    assert summary["steps"] == 40 and summary["solves"] > 0
    lines = [ln for ln in done.stderr.splitlines() if "mission" in ln]
    assert lines and lines[-1].startswith("selftriggered: mission   6.0 / 6 s, error ")
    assert lines[-1].endswith(f"{summary['solves']} triggers")


def test_quiet_prints_nothing_but_the_exit_code_says_how_it_went(tmp_path: Path) -> None:
    done = _seaservo(
        "sim", "--duration", "6", "--no-recording", "--quiet", "--out", str(tmp_path / "s")
    )
    assert done.stdout == "" and done.stderr == ""
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert done.returncode == (0 if summary["converged"] else 1)


def test_demo_json_is_the_summary_of_each_run_and_the_progress_is_on_stderr(
    tmp_path: Path,
) -> None:
    out = tmp_path / "d"
    done = _seaservo("demo", "--policy", "periodic", "--duration", "4", "--startup", "6",
                     "--json", "--out", str(out))  # fmt: skip
    shown = json.loads(done.stdout)  # nothing but the JSON on stdout
    assert done.returncode == (0 if shown["ok"] else 1), done.stderr
    (run,) = shown["runs"]
    assert run["policy"] == "periodic" and run["plans"]["planner"] >= run["solves"] > 0
    assert run["plans"]["foreign"] == 0 and shown["plots"][0].endswith("states.png")
    lines = [ln for ln in done.stderr.splitlines() if ln.startswith("periodic: mission")]
    assert lines and lines[-1].startswith("periodic: mission   4.0 / 4 s, error ")
