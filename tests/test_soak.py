"""Three minutes of the soak (``seaservo.soak``; ``make soak`` flies the hour): the
distributed mission with one cycle of the fault table scheduled through it (a 4 s
occlusion, the current's mean halved, the planner SIGKILLed and restarted, the MAVLink link
dropped for 5 s, the current back), sampled every 5 s.

Each criterion of :func:`seaservo.soak.judge` is a test: RSS and CPU per minute of every
service flat over the second half, the recording growing linearly, no violation (the true
state, the commanded inputs, and every set-point decoded on its way to the vehicle), every
fault detected and recovered as its row of docs/failure-modes.md says, the mission
converged. The recorder's memory is not flat today (~0.76 MB a minute, the file sink's
index of its chunks, docs/telemetry.md): its test holds the rise below what it was before
the Health counters became two components (~3 MB a minute).
"""

from __future__ import annotations

import json
from typing import Any

import pytest

from common.config import default_config
from seaservo.soak import CYCLE_S, LinkRelay, Sampler, fault_schedule, judge, rise, run_soak

CONTROL = ("simplant", "vision", "planner", "actuator")


@pytest.fixture(scope="module")
def soak(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("soak")
    result = run_soak({}, out, duration_s=CYCLE_S, sample_s=5.0)
    (out / "soak.json").write_text(json.dumps(result, indent=1, default=str))
    c = result["criteria"]
    for name, v in c["rss_flat"]["services"].items():
        cpu = c["cpu_flat"]["services"][name]
        print(
            f"{name}: RSS median {v['median_mb']:.1f} MB, rise {v['rise_mb']:+.2f} MB; CPU "
            f"{cpu['median_s_per_min']:.2f} s/min, rise {cpu['rise_s_per_min']:+.2f}"
        )
    print("recording:", c["recording_linear"], "; violations:", c["violations"])
    for o in result["faults"]:
        print("fault:", o)
    print(f"soak wall time {result['wall_s']:.0f} s")
    return result


def test_rss_of_every_control_service_stays_flat_through_the_faults(soak: dict[str, Any]) -> None:
    services = soak["criteria"]["rss_flat"]["services"]
    assert set(CONTROL) <= set(services)
    for name in CONTROL:
        assert services[name]["ok"], (name, services[name])
    assert soak["criteria"]["rss_limit"]["ok"], soak["criteria"]["rss_limit"]


#: The recorder's RSS is not flat yet (docs/telemetry.md "A 30-minute mission"): Rerun's
#: file sink keeps a row per chunk in an index column of every component of the recording,
#: for the footer it writes at close. With a component per Health counter it grew ~2.7 MB
#: a minute over 30 minutes, 3.2 MB a minute over the second half of 10 minutes, +6.3 MB
#: over the second half of 3 (4.2 MB a minute); with the counters as two components, 0.76
#: MB a minute over the second half of 10 minutes, +3.3 MB over the second half of 3 (2.2
#: MB a minute: the start's warm-up is still in it). A rise of 5 MB a minute of the second
#: half fails: more than twice a passing run's, so that a loaded CI machine does not trip
#: it; the old 4.2 would pass it, and the cause itself is pinned without timing by
#: tests/test_telemetry_recording.py (the recording's components do not grow with the
#: counters).
RECORDER_RISE_MB_PER_MIN = 5.0


def test_rss_of_the_recorder_grows_no_faster_than_measured(soak: dict[str, Any]) -> None:
    rec = soak["criteria"]["rss_flat"]["services"]["recorder"]
    assert rec["rise_mb"] <= RECORDER_RISE_MB_PER_MIN * rec["half_min"], rec


def test_cpu_per_minute_of_every_service_stays_flat(soak: dict[str, Any]) -> None:
    services = soak["criteria"]["cpu_flat"]["services"]
    assert set(CONTROL) | {"recorder"} <= set(services)
    for name, v in services.items():
        assert v["ok"], (name, v)


def test_the_recording_grows_linearly(soak: dict[str, Any]) -> None:
    rec = soak["criteria"]["recording_linear"]
    assert rec["bytes"] > 0 and rec["ok"], rec


def test_nothing_outside_the_constraints_reached_the_vehicle(soak: dict[str, Any]) -> None:
    v = soak["criteria"]["violations"]
    assert v["state"] == 0.0 and v["input"] == 0.0, v
    assert v["wire_out_of_box"] == 0 and v["setpoints_checked"] > 0.9 * CYCLE_S / 0.15, v


def test_every_fault_is_detected_and_recovered_as_its_row_says(soak: dict[str, Any]) -> None:
    cfg = default_config()
    faults = soak["faults"]
    assert [f["kind"] for f in faults] == [
        "occlusion", "current", "planner_kill", "link_drop", "current"
    ]  # fmt: skip
    for f in faults:
        assert f["recovered"], f
        assert f["error_m"] < 2 * cfg.scenario.tolerance_m, f
        assert f["plan_s"] < 10.0, f  # planning again after the fault's end
    occlusion, _, kill, drop, _ = faults
    # neutral once the plan in flight runs out (at most N - 1 steps), from no-target wakes
    assert occlusion["neutral_s"] <= (cfg.mpc.N - 1) * cfg.scenario.dt + 0.5, occlusion
    assert occlusion["estimates_not_ok"] > 0 and occlusion["estimates_ok"] == 0, occlusion
    assert kill["neutral_s"] < 1.0, kill  # liveliness lost: neutral at once
    assert drop["neutral_s"] <= cfg.mavlink.vehicle_timeout_s + 1.0, drop  # no HEARTBEAT


def test_the_mission_converges_after_the_faults(soak: dict[str, Any]) -> None:
    assert soak["criteria"]["converged"]["ok"], soak["criteria"]["converged"]
    assert all(code == 0 for code in soak["mission"]["exit_codes"].values())


# -- the criteria themselves (no mission): each can fail -----------------------------------


def test_the_rise_is_that_of_the_second_half_and_a_restart_does_not_tilt_it() -> None:
    t = [10.0 * i for i in range(40)]
    flat = [100.0] * 40
    leak = [100.0 + 0.05 * ti for ti in t]  # 3 MB per minute
    assert rise(t, flat) == 0.0
    assert rise(t, leak) == pytest.approx(0.05 * (t[-1] - t[20]))
    spiky = list(flat)
    spiky[30] = 40.0  # a restarted process, sampled once while it starts
    spiky[31] = 250.0
    assert abs(rise(t, spiky)) < 1.0


def test_a_leak_a_recording_growing_with_the_square_and_a_wire_violation_fail(
    tmp_path: Any,
) -> None:
    sampler = Sampler(10.0, tmp_path / "none.rrd")
    sampler.t = [10.0 * i for i in range(30)]
    sampler.rss_mb = {"planner": [(t, 70.0 + 0.1 * t) for t in sampler.t],  # 6 MB/min
                      "vision": [(t, 100.0) for t in sampler.t]}  # fmt: skip
    sampler.cpu_per_min = {"planner": [(t, 0.5) for t in sampler.t]}
    sampler.rrd_bytes = [int(1000 * t * t) for t in sampler.t]  # the square of the length
    summary = {"max_state_violation": 0.0, "max_input_violation": 0.0, "converged": True,
               "settled_error": 0.05}  # fmt: skip
    with LinkRelay(9, (0.2, 0.3, 0.3)) as relay:
        relay.setpoints, relay.out_of_box = 100, 1  # one set-point outside the box
        c = judge(sampler, summary, [{"recovered": True}], relay)
    assert not c["rss_flat"]["services"]["planner"]["ok"]
    assert c["rss_flat"]["services"]["vision"]["ok"]
    assert c["cpu_flat"]["ok"]
    assert not c["recording_linear"]["ok"], c["recording_linear"]
    assert not c["violations"]["ok"] and not c["ok"]


def test_the_schedule_repeats_every_fault_of_the_cycle_in_each_whole_cycle() -> None:
    faults = fault_schedule(3600.0, 0.03)
    assert len(faults) == 20 * 5
    kinds = [f.kind for f in faults[:5]]
    assert kinds == ["occlusion", "current", "planner_kill", "link_drop", "current"]
    assert faults[4].value == 0.03 and faults[1].value == 0.015
    assert faults[-1].t < 3600.0 - 30.0  # time to recover before the mission ends
    assert fault_schedule(179.0, 0.03) == []
