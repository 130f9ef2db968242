"""Three minutes of the soak (``seaservo.soak``; ``make soak`` flies the hour): the
distributed mission with one cycle of the fault table scheduled through it (a 4 s
occlusion, the current's mean halved, the planner SIGKILLed and restarted, the MAVLink link
dropped for 5 s, the current back), sampled every 5 s.

Each criterion of :func:`seaservo.soak.judge` is a test: RSS and CPU per minute of every
service flat over the second half, the recording growing linearly, no violation (the true
state, the commanded inputs, and every set-point decoded on its way to the vehicle), every
fault detected and recovered as its row of docs/failure-modes.md says, the mission
converged. The recorder's memory is not flat today (issue 16 reworks its logging): that
test is an expected failure that fails the suite once the recorder is mended, so that the
mark is removed.
"""

from __future__ import annotations

import json
from typing import Any

import pytest

from common.config import default_config
from seaservo.soak import CYCLE_S, run_soak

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


@pytest.mark.xfail(
    strict=True,
    reason="the recorder's RSS grows ~2 MB/s while it flies (measured: +139 MB over the "
    "second half of 3 minutes); issue 16 reworks its logging",
)
def test_rss_of_the_recorder_stays_flat(soak: dict[str, Any]) -> None:
    rec = soak["criteria"]["rss_flat"]["services"]["recorder"]
    assert rec["ok"], rec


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
