"""Smoke test of the benchmark plumbing: tiny runs of the mission benchmarks and the
generated Markdown. Benchmarks are not tests: nothing here checks a time."""

from __future__ import annotations

import json
from pathlib import Path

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
    for name in ("do-mpc", "acados"):  # either measured or skipped, with the reason said
        assert (name in anchors["solvers"]) != (name in anchors["skipped"])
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
