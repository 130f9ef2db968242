"""Every supported OCP solver solves the reference first step to the same feasible plan,
and a failed JIT build falls back to the uncompiled solver (no timing assertions)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.config import Config, default_config
from common.constraints import state_constraints
from common.model import nominal_step, rollout
from services.planner.ocp import OcpSolution, OcpSolver

SOLVERS = ("ipopt", "fatrop", "sqp")


def first_step(ocp: OcpSolver, cfg: Config) -> OcpSolution:
    """Return the solve of the reference first step: x_in, no terminal level, zero guess."""
    x0 = np.asarray(cfg.scenario.x_in, dtype=float)
    controls = np.zeros((ocp.N, 3))
    return ocp.solve(x0, 1e6, rollout(x0, controls, ocp.dt), controls)


def assert_feasible(ocp: OcpSolver, cfg: Config, sol: OcpSolution) -> None:
    """Assert that ``sol`` starts at x_in, follows (3), keeps the box (9) and every X_j."""
    x0 = np.asarray(cfg.scenario.x_in, dtype=float)
    np.testing.assert_allclose(sol.states[0], x0, atol=1e-7)
    for j in range(ocp.N):
        nxt = np.asarray(nominal_step(sol.states[j], sol.controls[j], ocp.dt), dtype=float)
        np.testing.assert_allclose(sol.states[j + 1], nxt, atol=1e-6)
    assert np.all(np.abs(sol.controls) <= ocp.bounds + 1e-12)
    for j in range(1, ocp.N + 1):
        g = state_constraints(sol.states[j], ocp.geo, float(ocp.rho[j]))
        assert min(g) >= -1e-6, f"stage {j} outside the tightened set X_j: {g}"
    assert ocp.max_violation(sol.states, sol.controls, x0, 1e6) <= 1e-5


@pytest.fixture(scope="module")
def cfg() -> Config:
    """The default config with no solve-time budget: no outcome here depends on timing."""
    base = default_config()
    return msgspec.structs.replace(base, mpc=msgspec.structs.replace(base.mpc, time_budget_ms=1e9))


@pytest.fixture(scope="module")
def ipopt_cost(cfg: Config) -> float:
    sol = first_step(OcpSolver(cfg, solver="ipopt", jit=False), cfg)
    assert sol.ok, sol.status
    return sol.cost


@pytest.mark.parametrize("solver", SOLVERS)
def test_solver_solves_first_step_feasibly_at_ipopts_cost(
    cfg: Config, ipopt_cost: float, solver: str
) -> None:
    ocp = OcpSolver(cfg, solver=solver, jit=False)
    sol = first_step(ocp, cfg)
    assert sol.ok, sol.status
    assert_feasible(ocp, cfg, sol)
    assert sol.cost == pytest.approx(ipopt_cost, rel=1e-4)


@pytest.mark.parametrize("N", [2, 10, 30])
def test_fatrop_stage_structure_for_any_horizon(cfg: Config, N: int) -> None:
    ocp = OcpSolver(cfg, solver="fatrop", N=N, jit=False)
    sol = first_step(ocp, cfg)
    assert sol.ok, sol.status
    assert_feasible(ocp, cfg, sol)
    ref = first_step(OcpSolver(cfg, solver="ipopt", N=N, jit=False), cfg)
    assert sol.cost == pytest.approx(ref.cost, rel=1e-4)


def test_fatrop_warm_start_at_the_optimum_converges_to_it(cfg: Config) -> None:
    ocp = OcpSolver(cfg, solver="fatrop", jit=False)
    sol = first_step(ocp, cfg)
    again = ocp.solve(cfg.scenario.x_in, 1e6, sol.states, sol.controls)
    assert again.ok, again.status
    assert again.cost == pytest.approx(sol.cost, rel=1e-6)
    assert again.iterations <= sol.iterations


def test_default_solver_is_fatrop_without_jit() -> None:
    cfg = default_config()
    assert cfg.mpc.solver == "fatrop"
    assert cfg.mpc.jit is False


def test_jit_without_compiler_falls_back(
    cfg: Config,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    monkeypatch.setenv("SEASERVO_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("SEASERVO_CC", str(tmp_path / "no-such-compiler"))
    with caplog.at_level(logging.WARNING, logger="seaservo.planner.ocp"):
        ocp = OcpSolver(cfg, solver="fatrop", N=5, jit=True, codegen=False)
    assert ocp.jit is False
    assert "JIT build failed" in caplog.text
    sol = first_step(ocp, cfg)
    assert sol.ok, sol.status
    assert not list((tmp_path / "cache").glob("*.so"))


def test_jit_with_unusable_cache_dir_falls_back(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("SEASERVO_CACHE_DIR", str(blocker / "cache"))
    ocp = OcpSolver(cfg, solver="ipopt", N=5, jit=True, codegen=False)
    assert ocp.jit is False
    assert first_step(ocp, cfg).ok


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
def test_jit_build_is_cached_outside_the_working_dir_and_agrees(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cache = tmp_path / "cache"
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.setenv("SEASERVO_CACHE_DIR", str(cache))
    monkeypatch.delenv("SEASERVO_CC", raising=False)
    monkeypatch.chdir(work)
    ocp = OcpSolver(cfg, solver="fatrop", N=5, jit=True, codegen=False)
    assert ocp.jit is True
    libs = sorted(cache.glob("*.so"))
    assert len(libs) == 1
    sol = first_step(ocp, cfg)
    assert sol.ok, sol.status
    assert_feasible(ocp, cfg, sol)
    plain = first_step(OcpSolver(cfg, solver="fatrop", N=5, jit=False, codegen=False), cfg)
    assert sol.cost == pytest.approx(plain.cost, rel=1e-8)
    # loads the cached library
    again = OcpSolver(cfg, solver="fatrop", N=5, jit=True, codegen=False)
    assert again.jit is True
    assert sorted(cache.glob("*.so")) == libs
    assert list(work.iterdir()) == []
    assert [p.name for p in cache.iterdir()] == [libs[0].name]


@pytest.mark.parametrize("solver", SOLVERS)
def test_infeasible_start_is_reported_not_raised(cfg: Config, solver: str) -> None:
    ocp = OcpSolver(cfg, solver=solver, jit=False)
    x_out = np.array([-1.0, 1.5, 0.0, 0.0])  # the target far outside the field of view
    controls = np.zeros((ocp.N, 3))
    sol = ocp.solve(x_out, 1e6, rollout(x_out, controls, ocp.dt), controls)
    assert not sol.ok
    assert np.all(np.abs(sol.controls) <= ocp.bounds + 1e-12)
    assert first_step(ocp, cfg).ok  # the solver is still usable afterwards
