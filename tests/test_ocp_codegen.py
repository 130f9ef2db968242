"""The FATROP solver generated to C (``mpc.codegen``, services/planner/codegen.py) plans what
CasADi's FATROP plans, is cached by a hash of the OCP and its options (rebuilt when either
changes), and falls back to CasADi's solver with a warning when it cannot be built.

The agreement tests build into the cache that the rest of the session uses (the default
``~/.cache/seaservo/ocp``, or ``$SEASERVO_CACHE_DIR``): one C build per OCP per machine, so
CI compiles each OCP at most once a session. The cache tests build small horizons into
their own directories. No timing assertions (bench/bench_nmpc.py measures the speed).
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import msgspec
import numpy as np
import pytest

from common.config import Config, default_config
from common.model import rollout
from services.planner.codegen import compiler
from services.planner.core import Planner
from services.planner.ocp import OcpParams, OcpSolution, OcpSolver
from services.simplant.plant import Plant

needs_cc = pytest.mark.skipif(shutil.which(compiler()) is None, reason="no C compiler")


def with_mpc(cfg: Config, **changes: object) -> Config:
    """Return ``cfg`` with the ``mpc`` fields ``changes`` replaced."""
    return msgspec.structs.replace(cfg, mpc=msgspec.structs.replace(cfg.mpc, **changes))


@pytest.fixture(scope="module")
def cfg() -> Config:
    """The default config with no solve-time budget: no outcome here depends on timing."""
    return with_mpc(default_config(), time_budget_ms=1e9)


@pytest.fixture
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty cache directory of this test only (``SEASERVO_CACHE_DIR``)."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("SEASERVO_CACHE_DIR", str(cache))
    monkeypatch.delenv("SEASERVO_CC", raising=False)
    return cache


def first_step(ocp: OcpSolver, cfg: Config, params: OcpParams | None = None) -> OcpSolution:
    """Return the solve of the reference first step: x_in, no terminal level, zero guess."""
    x0 = np.asarray(cfg.scenario.x_in, dtype=float)
    controls = np.zeros((ocp.N, 3))
    return ocp.solve(x0, 1e6, rollout(x0, controls, ocp.dt), controls, params)


@needs_cc
def test_generated_planner_flies_casadis_plans_along_the_reference_mission(cfg: Config) -> None:
    casadi_planner = Planner(with_mpc(cfg, codegen=False), policy="periodic")
    generated = Planner(with_mpc(cfg, codegen=True), policy="periodic")
    assert casadi_planner.ocp.codegen is False
    assert generated.ocp.codegen is True
    plant = Plant(cfg)
    statuses = set()
    for k in range(120):  # the approach and the arrival: active FOV constraints, fallbacks
        x = plant.state.copy()
        ref = casadi_planner.plan(x, k)
        got = generated.plan(x, k)
        assert got.status == ref.status, k
        assert got.d == ref.d, k
        np.testing.assert_allclose(got.controls, ref.controls, atol=1e-7, err_msg=f"step {k}")
        np.testing.assert_allclose(got.states, ref.states, atol=1e-7, err_msg=f"step {k}")
        assert got.cost == pytest.approx(ref.cost, rel=1e-7, abs=1e-9)
        statuses.add(ref.status)
        plant.step(ref.controls[0])
    assert "optimal" in statuses


@needs_cc
def test_generated_solver_takes_the_current_and_the_target_as_parameters(cfg: Config) -> None:
    casadi_ocp = OcpSolver(cfg, codegen=False)
    generated = OcpSolver(cfg, codegen=True)
    assert generated.codegen is True
    d = casadi_ocp.default_params
    for c, psi_s, V_s in [
        ([0.0, 0.0, 0.0], 0.0, [0.0, 0.0, 0.0]),
        ([0.004, -0.002, 0.0], 0.05, [-0.02, 0.01, 0.0]),
        ([-0.003, 0.003, 0.001], -0.1, [0.015, -0.015, -0.005]),
    ]:
        params = OcpParams(np.array(c), d.rho, d.dpsi, psi_s, np.array(V_s))
        ref = first_step(casadi_ocp, cfg, params)
        got = first_step(generated, cfg, params)
        assert ref.ok, ref.status
        assert got.ok, got.status
        assert got.iterations == ref.iterations
        np.testing.assert_allclose(got.controls, ref.controls, atol=1e-7)
        np.testing.assert_allclose(got.states, ref.states, atol=1e-7)
        assert got.cost == pytest.approx(ref.cost, rel=1e-7)


@needs_cc
def test_two_generated_solvers_of_one_ocp_keep_their_own_memory(cfg: Config) -> None:
    a, b = OcpSolver(cfg, codegen=True), OcpSolver(cfg, codegen=True)
    assert a.codegen and b.codegen
    x_out = np.array([-1.0, 1.5, 0.0, 0.0])  # infeasible: b's failure must not touch a
    ref = first_step(a, cfg)
    zeros = np.zeros((b.N, 3))
    assert not b.solve(x_out, 1e6, rollout(x_out, zeros, b.dt), zeros).ok
    again = a.solve(cfg.scenario.x_in, 1e6, ref.states, ref.controls)
    assert again.ok, again.status
    assert again.cost == pytest.approx(ref.cost, rel=1e-6)


@needs_cc
def test_generated_solver_is_cached_by_hash_and_rebuilt_when_ocp_or_options_change(
    cfg: Config, own_cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    ocp = OcpSolver(cfg, N=5, codegen=True)
    assert ocp.codegen is True
    libs = sorted(own_cache.glob("*.so"))
    assert len(libs) == 1
    again = OcpSolver(cfg, N=5, codegen=True)  # the same OCP: loaded, not compiled
    assert again.codegen is True
    assert sorted(own_cache.glob("*.so")) == libs
    OcpSolver(with_mpc(cfg, max_iter=cfg.mpc.max_iter + 1), N=5, codegen=True)  # an option
    assert len(list(own_cache.glob("*.so"))) == 2
    OcpSolver(cfg, N=6, codegen=True)  # another OCP
    assert len(list(own_cache.glob("*.so"))) == 3
    assert list(work.iterdir()) == []  # nothing generated into the working directory
    assert sorted(p.suffix for p in own_cache.iterdir()) == [".so"] * 3  # no leftovers


@needs_cc
def test_a_distributed_run_builds_the_planners_solver_before_its_clock_starts(
    cfg: Config, own_cache: Path
) -> None:
    """``seaservo.demo.warm_solver_cache`` (run_distributed, before scenario.t0 is set):
    the planner's generated solver is in the cache before the planner starts, which then
    loads it instead of compiling in the startup window; without codegen nothing is built."""
    from seaservo.demo import warm_solver_cache

    small = with_mpc(cfg, N=5)
    warm_solver_cache(with_mpc(small, codegen=False))
    assert not own_cache.exists() or not list(own_cache.glob("*.so"))
    warm_solver_cache(small)
    libs = sorted(own_cache.glob("*.so"))
    assert len(libs) == 1
    assert OcpSolver(small).codegen is True  # what the planner builds: found, not compiled
    assert sorted(own_cache.glob("*.so")) == libs


def test_generated_solver_falls_back_with_a_warning_without_a_compiler(
    cfg: Config,
    own_cache: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    monkeypatch.setenv("SEASERVO_CC", str(tmp_path / "no-such-compiler"))
    with caplog.at_level(logging.WARNING, logger="seaservo.planner.codegen"):
        ocp = OcpSolver(cfg, N=5, codegen=True)
    assert ocp.codegen is False
    assert "using CasADi's" in caplog.text
    assert "no-such-compiler" in caplog.text
    sol = first_step(ocp, cfg)
    assert sol.ok, sol.status
    plain = first_step(OcpSolver(cfg, N=5, codegen=False), cfg)
    assert sol.cost == pytest.approx(plain.cost, rel=1e-9)
    assert not list(own_cache.glob("*.so"))


@pytest.mark.skipif(shutil.which("false") is None, reason="no 'false' command")
def test_generated_solver_falls_back_with_a_warning_when_the_build_fails(
    cfg: Config, own_cache: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv("SEASERVO_CC", "false")  # a compiler that always fails
    with caplog.at_level(logging.WARNING, logger="seaservo.planner.codegen"):
        planner = Planner(with_mpc(cfg, codegen=True, N=5), policy="periodic")
    assert planner.ocp.codegen is False
    assert "false failed" in caplog.text
    assert planner.plan(np.asarray(cfg.scenario.x_in), 0).status == "optimal"
    assert not list(own_cache.glob("*.so"))


def test_only_fatrop_is_generated_the_others_run_as_configured(cfg: Config) -> None:
    ocp = OcpSolver(cfg, solver="ipopt", N=5, codegen=True)
    assert ocp.codegen is False
    assert first_step(ocp, cfg).ok


def test_default_config_generates_fatrop() -> None:
    cfg = default_config()
    assert cfg.mpc.solver == "fatrop"
    assert cfg.mpc.codegen is True
