"""rate_only: the motion baseline's motion exactly, the proposed method's rates along it."""

from __future__ import annotations

import pytest

from orchestrator.inprocess import run_inprocess
from orchestrator.scenario import load_scenario
from services import protocol as p
from services.planner.nmpc import NmpcPlanner
from services.types import Command, Observation, Pose
from tests.helpers import SCENARIOS


def test_the_motion_is_the_motion_baselines_bit_for_bit_and_only_the_rates_differ():
    runs = {}
    for method in ("motion_baseline", "rate_only"):
        sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", method)])
        runs[method] = run_inprocess(sc, max_steps=60)
    motion = {m: [(c["v_mps"], c["omega_radps"]) for t, c in r.messages if t == p.SAFETY_COMMAND]
              for m, r in runs.items()}
    assert motion["rate_only"] == motion["motion_baseline"]
    base, ro = runs["motion_baseline"].summary, runs["rate_only"].summary
    assert ro["motion_energy_J"] == base["motion_energy_J"]
    # The same path through the same shadows; scheduling the rate alone avoids most of
    # the NLOS transmissions, and the buffer stays within its limits.
    assert base["nlos_tx_steps"] > 5 and ro["nlos_tx_steps"] < base["nlos_tx_steps"] / 2
    assert ro["comm_energy_J"] < 0.1 * base["comm_energy_J"] and ro["lost_Mb"] == 0.0


def test_pinned_motion_is_kept_within_the_rate_limits():
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.horizon", 10)])
    planner = NmpcPlanner(sc)
    obs = Observation(0, 0.0, Pose(*sc.robot.start), 400.0, Command(0.0, 0.0, 500.0), ())
    out = planner.make_step(obs, motion=([0.35] * 10, [0.0] * 10))
    # From a standstill the pins are reached at 1 m/s^2: 0.1, 0.2, 0.3, then 0.35.
    assert out.plan_v_mps[:4] == pytest.approx([0.1, 0.2, 0.3, 0.35], abs=1e-7)
    assert out.plan_v_mps[4:] == pytest.approx([0.35] * 6, abs=1e-7)
    assert out.command.v_mps == pytest.approx(0.1, abs=1e-7) and out.success
