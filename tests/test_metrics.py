"""The summary's fair-accounting fields, recomputed independently from the messages."""

from __future__ import annotations

import math

import pytest

from orchestrator.inprocess import run_inprocess
from orchestrator.scenario import load_scenario
from services import protocol as p
from services.channel.model import required_power_W
from tests.helpers import SCENARIOS


def test_expected_channel_energy_and_energy_per_delivered_gigabit():
    # The motion baseline sends psi through the shadows: fading matters to its energy.
    scenario, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "motion_baseline")])
    run = run_inprocess(scenario, max_steps=80)
    s = run.summary
    steps: dict[int, dict] = {}
    for topic, message in run.messages:
        steps.setdefault(message["step"], {})[topic] = message
    applied = sorted(steps)[:-1]
    ch = scenario.channel
    # Without fading the CNR is the path gain against the noise (docs/model.md "Channel").
    expected = sum(required_power_W(steps[k][p.CHANNEL_TX]["rate_sent_Mbps"],
                                    steps[k][p.CHANNEL_LINK]["path_gain_dB"] - ch.noise_dBm, ch)
                   for k in applied) * scenario.dt_s
    assert s["comm_energy_expected_J"] == pytest.approx(expected, rel=1e-12)
    assert any(not steps[k][p.CHANNEL_LINK]["los"] for k in applied)   # a shadow was crossed
    assert s["comm_energy_expected_J"] != pytest.approx(s["comm_energy_J"], rel=1e-3)
    sent = steps[applied[-1] + 1][p.WORLD_STATE]["sent_Mb"]
    assert s["sent_Mb"] == sent > 0
    assert s["energy_per_delivered_Gb_J"] == pytest.approx(s["total_energy_J"] / (sent / 1000))
    assert math.isfinite(s["energy_per_delivered_Gb_J"])


def test_the_motion_energy_is_that_of_what_the_world_applied():
    # A genuine run: the world applies the filter's commands bit for bit, so reading them
    # from the next state's last_command changes nothing.
    from orchestrator import metrics
    from services.world.energy import motion_energy_J
    scenario, _ = load_scenario(SCENARIOS / "scenario1.toml")
    run = run_inprocess(scenario, max_steps=40)
    states = {m["step"]: m for t, m in run.messages if t == p.WORLD_STATE}
    commands = {m["step"]: m for t, m in run.messages if t == p.SAFETY_COMMAND}
    K = max(states)
    for k in range(K):
        assert states[k + 1]["last_command"]["v_mps"] == commands[k]["v_mps"]
        assert states[k + 1]["last_command"]["omega_radps"] == commands[k]["omega_radps"]
    # A corrupt command the world clamped: the energy is the clamped motion's, not the
    # command's (a 100 m/s command at step 5 moved the robot at most a_max dt faster).
    k = 5
    forged = [(t, dict(m, v_mps=100.0) if t == p.SAFETY_COMMAND and m["step"] == k else m)
              for t, m in run.messages]
    applied_v = [states[j + 1]["last_command"]["v_mps"] for j in range(K)]
    applied_w = [states[j + 1]["last_command"]["omega_radps"] for j in range(K)]
    expected = motion_energy_J(applied_v, applied_w, scenario.robot, scenario.dt_s)
    summary = metrics.summarize(scenario, forged)
    assert summary["motion_energy_J"] == pytest.approx(expected, rel=1e-12)
    assert summary["motion_energy_J"] == pytest.approx(run.summary["motion_energy_J"], rel=1e-12)
    forged_v = [100.0 if j == k else commands[j]["v_mps"] for j in range(K)]
    assert motion_energy_J(forged_v, applied_w, scenario.robot, scenario.dt_s) > 10 * expected
