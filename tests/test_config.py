"""The config loads the paper's defaults and refuses broken or infeasible configs."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import ConfigError, build_config, default_config, load_config


def test_defaults_are_the_papers_experiment() -> None:
    cfg = default_config()
    assert cfg.scenario.x_in == [-1.2, 0.45, 0.1, 0.401]
    assert cfg.scenario.x_d == [-0.6, 0.0, 0.0, 0.0]
    assert cfg.scenario.dt == 0.15
    assert (cfg.limits.u_bar, cfg.limits.w_bar, cfg.limits.r_bar) == (0.2, 0.3, 0.3)
    assert cfg.cost.Q == [0.5, 4.5, 4.5, 0.1]
    assert cfg.cost.R == [0.17, 0.1, 1.0]
    assert cfg.cost.P == [1.0, 1.0, 1.0, 1.0]


def test_unknown_key_is_refused_with_its_name(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[mpc]\nhorizon = 10\n")
    with pytest.raises(ConfigError, match=r"mpc\.horizon"):
        load_config(f)


def test_unknown_section_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[mcp]\nN = 10\n")
    with pytest.raises(ConfigError, match="'mcp'"):
        load_config(f)


def test_wrong_type_is_refused_with_its_path(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text('[mpc]\nN = "ten"\n')
    with pytest.raises(ConfigError, match=r"\$\.mpc\.N"):
        load_config(f)


def test_malformed_toml_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[mpc\nN = 10\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_config(f)


def test_infeasible_initial_state_names_the_constraint(tmp_path: Path) -> None:
    # Turned to starboard, the target leaves the port edge of the view (8a_2).
    f = tmp_path / "c.toml"
    f.write_text("[scenario]\nx_in = [-1.2, 0.45, 0.1, -0.401]\n")
    with pytest.raises(ConfigError, match=r"x_in.*infeasible.*8a_2"):
        load_config(f)


def test_out_of_range_value_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"trigger\.sigma"):
        default_config(trigger__sigma=1.5)


def test_a_predecode_lead_that_would_come_after_the_wake_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"vision\.predecode_lead_s.*wake_lead_s"):
        default_config(vision__predecode_lead_s=0.05)  # the planner wakes 0.06 s ahead
    assert default_config(vision__predecode_lead_s=0.0).vision.predecode_lead_s == 0.0


def test_override_merges_over_defaults(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[mpc]\nN = 10\n")
    cfg = load_config(f)
    assert cfg.mpc.N == 10
    assert cfg.scenario.dt == 0.15


def test_building_a_config_leaves_the_callers_table_as_it_was() -> None:
    table = {"scenario": {"seed": 3}}
    build_config(table, {"scenario.t0": 5.0})
    assert table == {"scenario": {"seed": 3}}


def test_a_horizon_whose_tightened_set_leaves_x_d_outside_is_refused_by_name() -> None:
    """Without the estimate the whole current bound enters every step of the tightening:
    N = 30 leaves x_d outside X_N and is refused naming mpc.N; with it N = 30 is fine."""
    default_config(mpc__N=30, trigger__max_open_loop_steps=29)
    with pytest.raises(ConfigError, match=r"'mpc\.N' = 30"):
        default_config(mpc__N=30, mpc__disturbance_model="none")
    default_config(mpc__N=20, mpc__disturbance_model="none")


@pytest.mark.parametrize("scales", [[0.5, 0.5], [0.25, 0.5], [1.0, 0.5], [0.5, -0.1]])
def test_promise_scales_that_do_not_decrease_within_0_1_are_refused(scales: list[float]) -> None:
    with pytest.raises(ConfigError, match=r"trigger\.promise_scales"):
        default_config(trigger__promise_scales=scales)


def test_no_promise_scales_is_a_valid_config() -> None:
    assert default_config(trigger__promise_scales=[]).trigger.promise_scales == []


def test_a_command_batch_as_long_as_the_planner_s_join_wait_is_refused() -> None:
    # 7 steps of 0.15 s = 1.05 s >= join_wait_s = 1 s: a restarting planner could hear none
    with pytest.raises(ConfigError, match=r"actuator\.command_batch.*planner\.join_wait_s"):
        default_config(actuator__command_batch=7)
    assert default_config(actuator__command_batch=6).actuator.command_batch == 6
    with pytest.raises(ConfigError, match=r"command_batch"):
        default_config(actuator__command_batch=0)
