"""Scenario files: loading, overrides, refusal of bad input (exit 2, nothing written)."""

import re
import subprocess
import sys

import pytest

from cosim.cli import main
from orchestrator.scenario import load_scenario, parse_override
from services.settings import Scenario, ScenarioError, iter_keys
from tests.helpers import REPO, SCENARIOS


def test_paper_scenarios_load(scenario1, scenario2):
    assert scenario1.base_station.position == (0.0, 0.0) and len(scenario1.obstacles) == 3
    assert scenario1.planner.horizon == 30
    assert scenario2.base_station.position == (10.0, 0.0) and len(scenario2.obstacles) == 5
    assert scenario2.planner.horizon == 40
    for sc in (scenario1, scenario2):
        assert sc.workspace == (0.0, 10.0, 0.0, 10.0)
        assert sc.buffer.initial_Mb == 400 and sc.buffer.max_Mb == 700 and sc.buffer.psi_Mbps == 500
        assert sc.safety.r_safe_m == 0.35 and sc.planner.power_weight == 10.0
        assert sc.channel.kind == "model" and sc.channel.power_policy == "report"


def test_overrides():
    sc, resolved = load_scenario(SCENARIOS / "scenario1.toml", [
        parse_override("planner.method=comm_baseline"), parse_override("safety.enabled=false"),
        parse_override("obstacles.1.radius_m=0.4"), parse_override("workspace=[0, 12, 0, 12]")])
    assert sc.planner.method == "comm_baseline" and sc.safety.enabled is False
    assert sc.obstacles[1].radius_m == 0.4 and sc.workspace == (0, 12, 0, 12)
    assert Scenario.from_dict(resolved) == sc


@pytest.mark.parametrize("override, key, words", [
    ("buffer.psi_Mbps=-5", "buffer.psi_Mbps", "out of range"),
    ("planner.method=fastest", "planner.method", "must be one of 'proposed'"),
    ("planner.horizon=3.5", "planner.horizon", "integer"),
    ("robot.goal=[1, 2, 3]", "robot.goal", "array of 2"),
    ("safety.enabled=1", "safety.enabled", "true or false"),
    ("channel.kind=measured", "channel.kind", "must be one of"),
    ("buffer.nonsense=1", "buffer.nonsense", "unknown key"),
    ("robot.goal=[20, 5]", "robot.goal", "inside the workspace"),
    ("obstacles.7.radius_m=1", "obstacles.7.radius_m", "index"),
])
def test_bad_values_name_file_key_value_and_allowed(override, key, words):
    with pytest.raises(ScenarioError) as err:
        load_scenario(SCENARIOS / "scenario1.toml", [parse_override(override)])
    text = str(err.value)
    assert "scenario1.toml" in text and f"'{key}'" in text and words in text


def test_cli_refuses_bad_scenario_with_exit_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS / "scenario1.toml").read_text().replace("psi_Mbps = 500.0", "psi_Mbps = \"fast\""))
    out = tmp_path / "out"
    assert main(["run", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "buffer.psi_Mbps" in err and "'fast'" in err and "number" in err
    assert not out.exists()
    assert main(["run", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    assert main(["run", str(SCENARIOS / "scenario1.toml"), "--set", "novalue", "--out", str(out)]) == 2
    assert not out.exists()


@pytest.mark.process
def test_cosim_console_script_help():
    out = subprocess.run([sys.executable, "-m", "cosim.cli", "run", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for flag in ("--method", "--seed", "--psi-Mbps", "--set", "--out"):
        assert flag in out


def test_every_key_is_documented():
    doc = (REPO / "docs" / "scenarios.md").read_text()
    documented = set(re.findall(r"^\| `([^`]+)` \|", doc, flags=re.M))
    keys = {k for k, *_ in iter_keys()}
    assert keys == documented, (sorted(keys - documented), sorted(documented - keys))


def test_scenario_files_set_every_model_parameter():
    """Every docs/model.md parameter is written in the paper's scenario files (not only defaulted)."""
    import tomllib
    for name in ("scenario1.toml", "scenario2.toml", "scenario2_spread.toml"):
        data = tomllib.loads((SCENARIOS / name).read_text())
        for section in ("robot", "buffer", "base_station", "planner", "safety", "channel"):
            assert section in data, (name, section)
        for key in ("mass_kg", "inertia_kgm2", "friction_mu", "half_axle_m", "v_max_mps",
                    "accel_max_mps2", "alpha_max_radps2"):
            assert key in data["robot"], (name, key)
        for key in ("los_eta", "nlos_eta", "los_K_dB", "nlos_K_dB", "noise_dBm", "p_ber", "p_max_W",
                    "bandwidth_MHz", "rate_max_Mbps", "rate_accel_max_Mbps2"):
            assert key in data["channel"], (name, key)


def test_solver_options_are_a_table_of_prefixed_scalars():
    sc, resolved = load_scenario(SCENARIOS / "scenario1.toml",
                                 [parse_override('planner.solver_options={"ipopt.max_iter" = 7, '
                                                 '"hpipm.mode" = "robust"}')])
    assert sc.planner.solver_options == {"ipopt.max_iter": 7, "hpipm.mode": "robust"}
    assert Scenario.from_dict(resolved).planner.solver_options == sc.planner.solver_options
    for bad, key in (('{"max_iter" = 7}', "planner.solver_options.max_iter"),
                     ('{"ipopt." = 7}', "planner.solver_options.ipopt."),
                     ('{"ipopt.tol" = [1, 2]}', "planner.solver_options.ipopt.tol"),
                     ("12", "planner.solver_options")):
        with pytest.raises(ScenarioError) as err:
            load_scenario(SCENARIOS / "scenario1.toml",
                          [parse_override(f"planner.solver_options={bad}")])
        assert err.value.key == key, (bad, err.value.key)
