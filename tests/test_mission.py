"""The paper's experiment in one process: outcomes and the files a run writes."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from common.config import default_config
from seaservo.cli import main
from seaservo.loop.mission import run_mission
from seaservo.report import build_summary


@pytest.fixture(scope="module")
def reference() -> dict[str, dict]:
    cfg = default_config()
    return {p: build_summary(run_mission(cfg, p)) for p in ("periodic", "selftriggered")}


def test_every_policy_keeps_all_constraints(reference: dict[str, dict]) -> None:
    for s in reference.values():
        assert s["max_state_violation"] == 0.0
        assert s["max_input_violation"] == 0.0
        assert s["converged"]


def test_selftriggered_matches_periodic_with_at_most_40_percent_of_the_solves(
    reference: dict[str, dict],
) -> None:
    per, st = reference["periodic"], reference["selftriggered"]
    assert per["solves"] == per["steps"]
    assert st["solves"] <= 0.4 * per["solves"]
    tol = max(0.1 * per["settled_error"], 0.01)
    assert st["settled_error"] <= per["settled_error"] + tol


def test_current_meets_the_issue_minimum(reference: dict[str, dict]) -> None:
    assert reference["periodic"]["params"]["current_mean"] >= 0.03


def test_sideways_current_is_reported_not_violated() -> None:
    cfg = default_config(disturbance__current_beta_deg=90.0, disturbance__current_alpha_deg=90.0)
    s = build_summary(run_mission(cfg, "selftriggered", duration_s=30.0))
    assert not s["station_keeping"]["feasible"]
    assert "field of view" in s["station_keeping"]["reason"]
    assert s["max_state_violation"] == 0.0
    assert s["max_input_violation"] == 0.0


def test_reference_current_can_be_held() -> None:
    s = build_summary(run_mission(default_config(), "periodic", duration_s=3.0))
    assert s["station_keeping"]["feasible"]


def test_sim_command_writes_summary_trajectory_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rc = main(["sim", "--policy", "selftriggered", "--out", str(out), "--seed", "2"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "policy",
        "steps",
        "solves",
        "final_error",
        "settled_error",
        "settled_position_error",
        "settled_yaw_error",
        "certificates",
        "current_estimate",
        "max_state_violation",
        "max_input_violation",
        "solve_ms",
        "triggers",
        "params",
    ):
        assert key in summary
    for key in (
        "dt",
        "N",
        "sigma",
        "a",
        "b",
        "y_T",
        "z_T",
        "R_max",
        "u_bar",
        "w_bar",
        "r_bar",
        "w_bar_total",
        "L_f",
        "L_F",
        "L_E",
        "x_in",
        "x_d",
    ):
        assert key in summary["params"]
    assert set(summary["solve_ms"]) == {"median", "p95", "max"}
    cert = summary["certificates"]
    assert set(cert["by_condition"]) == {"decrease", "ultimate", "partial", "none"}
    assert cert["certified"] + cert["uncertified"] == summary["solves"]
    assert sum(cert["by_condition"].values()) == summary["solves"]
    est = summary["current_estimate"]
    assert len(est["final"]) == 3 and len(est["truth"]) == 3
    assert est["error"] == pytest.approx(
        float(np.linalg.norm(np.subtract(est["final"], est["truth"])))
    )
    assert summary["settled_position_error"] <= summary["settled_error"]
    with (out / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["k", "t", "chi", "y", "z", "psi", "u", "w", "r", "triggered"]
    assert len(rows) == summary["steps"]
    assert sum(int(r["triggered"]) for r in rows) == summary["solves"]
    assert [int(r["k"]) for r in rows if r["triggered"] == "1"] == summary["triggers"]
    for png in ("states.png", "triggers.png", "inputs.png"):
        assert (out / png).stat().st_size > 10_000


def test_compare_command_runs_every_policy(tmp_path: Path) -> None:
    rc = main(["compare", "--out", str(tmp_path), "--duration", "15"])
    assert rc == 0
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert [d["policy"] for d in data] == ["periodic", "paper", "lipschitz", "selftriggered"]

    assert (tmp_path / "comparison.png").exists()


def test_broken_config_is_refused_with_exit_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[limits]\nu_bar = -1.0\n")
    assert main(["sim", "--config", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "limits.u_bar" in capsys.readouterr().err


def test_offset_free_station_keeping_holds_x_d_within_a_centimetre(
    reference: dict[str, dict],
) -> None:
    """The current is estimated and cancelled: both policies settle within 1 cm of x_d in
    position (the current's estimate within 3 mm/s of the truth), and the self-triggered
    rule needs at most 12 % of periodic's solves."""
    for s in reference.values():
        assert s["settled_position_error"] <= 0.01, s["settled_position_error"]
        assert s["current_estimate"]["error"] <= 0.003
    assert reference["selftriggered"]["solves"] <= 0.12 * reference["periodic"]["solves"]


@pytest.mark.parametrize("N", [10, 20, 30])
def test_every_horizon_settles_within_one_and_a_half_centimetres(N: int) -> None:
    cfg = default_config(mpc__N=N, trigger__max_open_loop_steps=N - 1)
    s = build_summary(run_mission(cfg, "selftriggered", seed=3))
    assert s["settled_position_error"] <= 0.015, (N, s["settled_position_error"])
    assert s["max_state_violation"] == 0.0


def test_a_current_step_is_re_estimated_and_the_error_recovers_within_ten_seconds() -> None:
    """A step of -0.02 m/s at 30 s (beyond the rate bound: the innovation check catches
    it): through vision the estimate catches up and the position error is back under 1.5
    cm within 10 s, for good."""
    from seaservo.loop.vision import VisionMeasurer

    cfg = default_config(disturbance__current_steps=[[30.0, -0.02]])
    result = run_mission(cfg, "selftriggered", measurer=VisionMeasurer(cfg, 1), seed=1)
    s = build_summary(result)
    xd = np.asarray(cfg.scenario.x_d)
    err = np.linalg.norm(result.states[:, :3] - xd[:3], axis=1)
    k_step = round(30.0 / cfg.scenario.dt)
    assert err[k_step + 10 :].max() > 0.015  # the step does push the vehicle off
    late = np.flatnonzero(err[k_step:] >= 0.015)
    assert (late[-1] + 1) * cfg.scenario.dt <= 10.0
    # the estimate within a quarter of the step (its noise through vision is ~2-3 mm/s)
    assert s["current_estimate"]["error"] <= 0.005
    assert result.currents is not None and abs(result.currents[-1][0]) < 0.015
    assert s["max_state_violation"] == 0.0
