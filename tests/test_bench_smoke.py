"""Smoke test of the benchmark plumbing: tiny runs of the mission benchmarks and the
generated Markdown. Benchmarks are not tests: nothing here checks a time."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench import (
    bench_anchors,
    bench_certificate,
    bench_missions,
    bench_nmpc,
    bench_plan,
    bench_stream,
    bench_sweep,
    report,
)
from bench.__main__ import discover
from bench.util import merge_results
from common.config import default_config


def test_every_bench_module_is_discovered() -> None:
    names = discover()
    for name in (
        "bench_nmpc", "bench_vision", "bench_missions", "bench_sweep", "bench_trigger",
        "bench_stream", "bench_plan", "bench_anchors", "bench_certificate",
    ):  # fmt: skip
        assert name in names


def test_missions_sweep_and_report_tiny(tmp_path: Path) -> None:
    missions = bench_missions.run(
        seeds=(1,), currents=((0.015, 0.0175),), duration_s=3.0, with_distributed=False
    )
    assert [h["N"] for h in missions["horizons"]] == [10, 20, 30]
    assert len(missions["current_step"]["missions"]) == 1

    case = missions["cases"][0]
    assert {m["policy"] for m in case["missions"]} == {"periodic", "selftriggered"}
    per = case["summary"]["periodic"]
    assert per["frames"] > 0 and per["cpu_vision_s"] > 0.0 and per["cpu_planner_s"] > 0.0
    assert "cpu_vision_planner" in case["summary"]["ratio"]
    sweep = bench_sweep.run(
        seeds=(1,), duration_s=3.0, grid={"sigma": (0.5, 0.8)}, plot=tmp_path / "s.png"
    )
    assert len(sweep["points"]) == 2 and (tmp_path / "s.png").stat().st_size > 0
    nmpc = bench_nmpc.run(horizons=(10,), repeats=1)
    assert nmpc["cases"][0]["variant"] == bench_nmpc.chosen_variant(bench_nmpc.default_config())
    results = tmp_path / "results.json"
    merged = merge_results(
        results, {"bench_missions": missions, "bench_sweep": sweep, "bench_nmpc": nmpc}
    )
    assert json.loads(results.read_text()).keys() == merged.keys()
    doc = tmp_path / "performance.md"
    stale = f"{report.BEGIN}\nSTALE-BLOCK\n{report.END}"
    doc.write_text(f"# Performance\n\nprose\n\n{stale}\n\nafter\n")
    report.write_doc(merged, doc)
    text = doc.read_text()
    assert "STALE-BLOCK" not in text
    assert text.startswith("# Performance") and text.endswith("after\n")
    assert "### Targets (issues 9, 13 and 15)" in text and "self / periodic" in text
    assert "/home/" not in json.dumps(merged) and str(Path.cwd()) not in json.dumps(merged)


def test_stream_bench_tiny_and_its_table() -> None:
    res = bench_stream.run(asleep_s=1.0, awake_s=1.0, wakes=3)
    assert res["wake_to_estimate_ms"]["n"] == 3 and res["encoder"]["frames"] > 0
    assert res["cpu_ms_per_s"]["awake"] > res["cpu_ms_per_s"]["asleep"] > 0.0
    table = report.stream_section(res)
    assert "asleep / awake" in table and "wake -> ok estimate" in table
    names = [t["target"] for t in report.targets({"bench_stream": res})]
    assert any("asleep / awake" in n for n in names)


def test_plan_bench_against_a_revision_and_the_anchors_tiny() -> None:
    plan = bench_plan.run(baseline="HEAD", repeats=1, steps=6)
    assert plan["order"] == ["baseline", "casadi", "generated"]
    assert all(v["plan_ms"]["n"] == 6 for v in plan["variants"].values())
    assert plan["variants"]["baseline"]["ratio"] == 1.0
    assert "| baseline |" in report.plan_section(plan)
    anchors = bench_anchors.run(steps=4)
    assert anchors["instances"] == 4 and "seaservo" in anchors["order"]
    assert anchors["solvers"]["seaservo-casadi"]["max_du0"] < 1e-6  # the same OCP, solved
    assert anchors["solvers"]["seaservo"]["violating"] == 0  # its plans within its tolerance
    assert ("do-mpc" in anchors["solvers"]) != ("do-mpc" in anchors["skipped"])
    acados = {"acados-sqp", "acados-rti"} <= anchors["solvers"].keys()
    assert acados != ("acados" in anchors["skipped"])  # measured, or skipped with its reason
    assert "| seaservo |" in report.anchors_section(anchors)


def test_certificate_bench_takes_apart_each_uncertified_trigger_of_the_approach() -> None:
    res = bench_certificate.run(seeds=1, duration_s=4.0)
    assert res["uncertified"] > 0  # the approach of seed 1 starts uncertified
    assert res["triggers"]["none"] == res["uncertified"]
    ab = res["ablations"]
    assert ab["as flown"]["conditions"] == {"none": res["uncertified"]}
    for name in bench_certificate.ABLATIONS:
        assert sum(ab[name]["conditions"].values()) == res["uncertified"], name
    # with every bound at 0 the plan's own decrease is what is left: certified
    assert ab["every bound at 0"]["median_ratio"] < 1.0
    assert "I(1) / L_Q(1)" in bench_certificate.report(res)


def test_anchors_skip_acados_with_its_reason_where_acados_template_is_absent(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    real = importlib.util.find_spec

    def without_acados(name: str, *args: Any) -> Any:
        return None if name.split(".")[0] in ("acados", "acados_template") else real(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", without_acados)
    assert bench_anchors.acados_template_module() == (
        None,
        "not installed (acados_template not importable)",
    )
    anchors = bench_anchors.run(steps=2)
    assert anchors["skipped"]["acados"] == "not installed (acados_template not importable)"
    assert not any(name.startswith("acados") for name in anchors["solvers"])
    assert "| acados | - | - | - | - | skipped: not installed" in report.anchors_section(anchors)


def test_acados_sqp_solves_the_ocps_of_the_reference_mission_as_seaservo_does() -> None:
    module, version = bench_anchors.acados_template_module()
    if module is None:
        pytest.skip(f"acados: {version}")
    cfg = default_config()
    instances = bench_anchors.reference_instances(cfg, 3)
    ours = bench_anchors.SeaservoAnchor(cfg, codegen=True)
    sqp = bench_anchors.AcadosAnchor(module, cfg, ours.ocp.N, ours.ocp.P_terminal, "SQP")
    rti = bench_anchors.AcadosAnchor(module, cfg, ours.ocp.N, ours.ocp.P_terminal, "SQP_RTI")
    for inst in instances:
        _, _, controls = ours.solve(inst)
        ok, states_a, controls_a = sqp.solve(inst)
        assert ok
        assert np.max(np.abs(controls_a - controls)) < 1e-4  # the same OCP, the same optimum
        viol = ours.ocp.max_violation(states_a, controls_a, inst.x0, inst.alpha_f, inst.params)
        assert viol < 1e-6
        ok_rti, _, controls_rti = rti.solve(inst)  # one iteration: its QP solved, in the box
        assert ok_rti and np.all(np.abs(controls_rti) <= ours.ocp.bounds + 1e-9)
    assert len(sqp.inside_ms) == len(instances) and min(sqp.inside_ms) > 0.0
