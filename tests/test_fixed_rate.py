"""best_fixed_rate: the cheapest admissible plan of the search, followed in closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from orchestrator.inprocess import run_inprocess
from orchestrator.scenario import load_scenario
from services.planner import fixed_rate as fr
from services.planner.fixed_rate import FixedRatePlanner, Plans, search
from services.types import Command, Observation, Pose
from tests import helpers
from tests.helpers import SCENARIOS


@pytest.fixture(scope="module")
def scenario1_planner():
    """Scenario 1's best fixed-rate planner with time free (its search takes seconds)."""
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "best_fixed_rate")])
    return sc, FixedRatePlanner(sc)


def test_the_planner_follows_the_cheapest_admissible_plan_of_its_search(scenario1_planner):
    sc, planner = scenario1_planner
    plans, result = search(sc)
    total = np.where(result["admissible"], result["total_J"], np.inf)
    assert result["admissible"].sum() > 100 and np.isfinite(total.min())
    assert planner.found
    # The fine grid around the coarse grid's best can only lower the cost.
    assert planner.expected["total_J"] <= total.min()
    assert planner.expected["total_J"] == pytest.approx(
        planner.expected["motion_J"] + planner.expected["comm_J"] + planner.expected["idle_J"])
    _, mine = search(sc, planner.plan)
    assert mine["admissible"][0] and mine["total_J"][0] == pytest.approx(planner.expected["total_J"])
    # No admissible plan of the coarse grid costs less: the straight one without waiting included.
    straight = (plans.wait_s == 0) & np.isclose(plans.speed_mps, 0.8) & np.all(
        np.isclose(plans.via_xy, (np.array(sc.robot.start[:2]) + np.array(sc.robot.goal)) / 2), axis=1)
    assert straight.sum() == 1 and total[straight][0] >= planner.expected["total_J"]


def test_with_time_free_the_plan_is_the_slowest_that_arrives_by_the_cap_not_the_grids_edge(
        scenario1_planner):
    """No idle power: driving slower always saves energy, so the cheapest plan is limited by
    its arrival cap (max_duration_s), and the grid's speeds reach below it."""
    sc, planner = scenario1_planner
    speed = planner.plan.speed_mps[0]
    assert fr.SPEEDS_MPS.min() < speed < 0.3
    # Slower plans of the same path exist in the grid and do not arrive in time.
    _, slower = search(sc, Plans(wait_s=np.zeros(1), via_xy=planner.plan.via_xy, speed_mps=np.array([0.1])))
    assert not slower["admissible"][0]


def test_the_arrival_cap_is_the_time_knob_and_idle_power_prices_time():
    base = [("planner.method", "best_fixed_rate")]
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", base)
    free = FixedRatePlanner(sc).expected
    capped = FixedRatePlanner(load_scenario(SCENARIOS / "scenario2.toml", base + [
        ("planner.fixed_rate_arrival_cap_s", 12.8)])[0]).expected
    assert capped["arrival_s"] <= 12.8 < free["arrival_s"]
    assert capped["total_J"] > free["total_J"]
    # The audit's plan: waiting ~1 s, then 0.8 m/s straight arrives by 12.8 s with 131.97 J in
    # the world; the search's own plan for that cap is no dearer in its model.
    assert capped["total_J"] < 131.97
    idle = FixedRatePlanner(load_scenario(SCENARIOS / "scenario2.toml", base + [
        ("robot.idle_power_W", 12.6)])[0]).expected
    assert idle["arrival_s"] < 15.0 and idle["idle_J"] == pytest.approx(12.6 * idle["arrival_s"])


def test_a_plan_through_an_obstacle_or_out_of_time_is_not_admissible():
    sc = helpers.scenario(obstacles=[{"position": [5.0, 5.0], "velocity": [0.0, 0.0],
                                      "noise_std_m": 0.0}], max_duration_s=30.0)
    mid = np.array([[5.0, 5.0], [5.0, 7.0], [5.0, 5.0]])
    plans = Plans(wait_s=np.array([0.0, 0.0, 25.0]), via_xy=mid, speed_mps=np.array([0.8, 0.8, 0.8]))
    _, result = search(sc, plans)
    # straight through the obstacle: no; around it 2 m to the side: yes; waiting 25 s: too late
    assert list(result["admissible"]) == [False, True, False]


def test_closed_loop_run_matches_the_searched_plan():
    """With the noise and the filter in the loop the run costs what the search expected
    (capped at 20 s: the uncapped plan crawls for 52 s)."""
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "best_fixed_rate"),
                                                        ("planner.fixed_rate_arrival_cap_s", 20.0)])
    planner = FixedRatePlanner(sc)
    s = run_inprocess(sc).summary
    assert s["reached_goal"] and s["collisions"] == 0 and s["lost_Mb"] == 0
    assert s["motion_energy_J"] == pytest.approx(planner.expected["motion_J"], rel=0.02)
    assert s["duration_s"] == pytest.approx(planner.expected["arrival_s"], abs=0.5)


def test_the_searchs_channel_arithmetic_is_the_channel_models():
    """The search evaluates the channel over arrays; it must agree with the channel model's
    scalar functions, which the simulated world uses."""
    import math

    from services.channel import model as cm
    from services.channel import physics
    from services.types import Obstacle  # noqa: PLC0415
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml")
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 10, 200), rng.uniform(0, 10, 200)
    ox, oy = rng.uniform(0, 10, 5), rng.uniform(0, 10, 5)
    radius = np.full(5, 0.6)
    bs = sc.base_station.position
    blocked = physics.blocked_array(x, y, bs, ox, oy, radius)
    obstacles = [Obstacle(i, ox[i], oy[i], 0.0, 0.0, 0.6) for i in range(5)]
    expected = [not cm.line_of_sight(a, b, bs, obstacles) for a, b in zip(x, y)]
    assert list(blocked) == expected and 10 < sum(expected) < 190
    cnr = rng.uniform(-20, 70, 50)
    power = physics.required_power_W_array(sc.buffer.psi_Mbps, cnr, sc.channel)
    for c, pw in zip(cnr, power):
        assert pw == pytest.approx(cm.required_power_W(sc.buffer.psi_Mbps, c, sc.channel), rel=1e-12)
    d = math.hypot(3.0, 4.0)
    assert cm.path_gain_dB(d, False, sc.channel) == pytest.approx(
        sc.channel.nlos_C_dB - 10 * sc.channel.nlos_eta * math.log10(d))


def test_without_an_admissible_plan_it_follows_the_straight_one():
    # An obstacle standing on the goal's doorstep for the whole mission: no plan is admissible.
    sc = helpers.scenario(obstacles=[{"position": [9.0, 5.0], "velocity": [0.0, 0.0],
                                      "noise_std_m": 0.0}], max_duration_s=20.0)
    planner = FixedRatePlanner(sc)
    assert not planner.found and planner.expected["admissible"] == 0
    assert planner.plan.wait_s[0] == 0.0 and list(planner.plan.via_xy[0]) == [5.0, 5.0]
    obs = Observation(0, 0.0, Pose(0.5, 5.0, 0.0), 400.0, Command(0.0, 0.0, 500.0), ())
    assert planner.make_step(obs).status == "best_fixed_rate:none_admissible:straight"


def test_the_status_names_the_plan_it_follows():
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", [("planner.method", "best_fixed_rate"),
                                                        ("planner.fixed_rate_arrival_cap_s", 12.8)])
    planner = FixedRatePlanner(sc)
    obs = Observation(0, 0.0, Pose(*sc.robot.start), 400.0, Command(0.0, 0.0, 500.0), ())
    status = planner.make_step(obs).status
    assert status.startswith("best_fixed_rate:wait=") and f"speed={planner.plan.speed_mps[0]:.2f}mps" in status
    assert len(status) <= 200
