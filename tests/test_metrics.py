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
