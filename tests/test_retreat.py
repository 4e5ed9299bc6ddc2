"""cosim retreat: the search that asks whether reversing was a method's cheapest plan."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from experiments import plots, retreat
from orchestrator.inprocess import run_inprocess
from orchestrator.scenario import load_scenario
from services import protocol as p
from services.planner.nmpc import NmpcPlanner
from services.types import Command, Observation, Pose
from tests.helpers import SCENARIOS

REPO = SCENARIOS.parent


def _first_observation(sc):
    return Observation(0, 0.0, Pose(*sc.robot.start), sc.buffer.initial_Mb,
                       Command(0.0, 0.0, sc.buffer.psi_Mbps), ())


def test_objective_is_the_solvers_and_its_parts_add_up():
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "comm_baseline")])
    planner = NmpcPlanner(sc)
    obs = Observation(0, 0.0, Pose(*sc.robot.start), 400.0, Command(0.0, 0.0, 500.0),
                      tuple(_obstacles(sc)))
    w, success, _ = planner.resolve(obs, planner.cold_start(obs))
    assert success
    J, tracking, power = planner.objective(obs, w)
    # The cold solver's own objective value at its solution (its last output).
    assert J == pytest.approx(float(planner._solver_cold._outputs["f"][0]), rel=1e-12)
    assert tracking > 0 and power > 0
    # The rest is the slacks' penalties (a slack may sit 1e-8 below 0: Ipopt's bound
    # relaxation, times a weight of 1e6).
    lay, pl = planner.layout, sc.planner
    weights = {"power": pl.power_slack_weight, "collision": pl.collision_slack_weight}
    penalties = sum(weights[name] * lay.slack(lay.control(w, j), name)
                    for name in lay.slacks for j in range(lay.N))
    assert J == pytest.approx(tracking + power + penalties, rel=1e-12)
    # A plan that stands still tracks worse than the optimum from the same state.
    stand = planner.start_from_inputs(obs, np.zeros((planner.N, planner.nu)))
    assert planner.objective(obs, stand)[0] > J


def test_resolve_with_a_speed_floor_never_reverses_and_leaves_the_warm_start_alone():
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "comm_baseline")])
    searched, untouched = NmpcPlanner(sc), NmpcPlanner(sc)
    obs = _first_observation(sc)
    first = searched.make_step(obs)
    same = lambda a, b: dataclasses.replace(a, solve_ms=0.0) == dataclasses.replace(b, solve_ms=0.0)  # noqa: E731
    assert same(untouched.make_step(obs), first)
    reverse = np.tile([-0.5, 0.0], (searched.N, 1))
    w, success, _ = searched.resolve(obs, searched.start_from_inputs(obs, reverse), v_min_mps=0.0)
    inputs, _ = searched.layout.trajectory(w)
    assert success and inputs[:, 0].min() >= -1e-7
    # The next decision is the one a planner that never searched makes.
    c = first.command
    nxt = Observation(1, 0.1, Pose(*sc.robot.start), obs.buffer_Mb, c, ())
    assert same(searched.make_step(nxt), untouched.make_step(nxt))


def _obstacles(sc):
    from services.world.core import WorldCore
    return WorldCore(sc).initial_state().obstacles


@pytest.fixture(scope="module")
def scenario1_seed1():
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml",
                          [("seed", 1), ("planner.method", "comm_baseline")])
    return retreat.analyse_run(sc)


def test_every_reverse_onset_is_searched_and_reversing_was_the_cheaper_plan(scenario1_seed1):
    r = scenario1_seed1
    assert r.reverse_m > retreat.REVERSE_LIMIT_M and r.reached_goal
    assert len(r.onsets) >= 1
    v = np.array(r.series["v_mps"])
    # Every reverse segment of the applied commands begins at a searched onset (the
    # filter did not start one of its own).
    starts = [k for k in range(1, len(v)) if v[k] < retreat.REVERSE_BELOW_MPS <= v[k - 1]]
    reverse = [o for o in r.onsets if o.kind == "reverse"]
    assert {o.step for o in reverse} == set(starts)
    for o in r.onsets:
        assert o.kind == "reverse" or retreat.REVERSE_BELOW_MPS <= v[o.step] < 0.1
    for o in reverse:
        assert o.forward_solved >= 1
        # Measured (docs/results.md): forbidding reverse costs the method ~20x its own J
        # here, nearly all of it for sending at R = psi through the shadow ahead.
        assert o.ratio > 2.0, o
        assert o.forward_power_J > o.chosen_power_J


def test_table_json_and_figure(scenario1_seed1, tmp_path):
    d = retreat.to_dict(scenario1_seed1)
    path = retreat.write(tmp_path / "out" / "retreat.json", [d])
    runs = retreat.read(path)
    assert runs[0]["onsets"][0]["ratio"] == pytest.approx(scenario1_seed1.onsets[0].ratio)
    row, slow = retreat.table(runs)
    assert (row["kind"], slow["kind"]) == ("reverse", "slow")
    assert row["runs"] == 1 and row["runs_over_limit"] == 1
    reverse = [o for o in scenario1_seed1.onsets if o.kind == "reverse"]
    assert row["onsets"] == len(reverse) == row["forward_dearer"]
    assert slow["onsets"] == len(scenario1_seed1.onsets) - len(reverse)
    assert "scenario1" in retreat.format_table([row, slow])
    written = plots.plot_directory(tmp_path / "out")
    assert [p.name for p in written] == ["fig8_retreat_scenario1.png"]
    fig, axes = plots.plt.subplots(1, 2)
    drawn = plots.draw_retreat(axes, runs)
    assert sum(len(v) for v in drawn.values()) == len(scenario1_seed1.onsets)
    # The bands: a person is drawn only while nearer the base station than the robot.
    assert runs[0]["series"]["goal"] == [9.5, 5.0]   # the slow segments are drawn mid-course only
    t, bearing, bands = plots.shadow_bands(runs[0]["series"])
    assert len(bands) == 3 and len(t) == len(bearing)
    assert all(np.all(np.abs(centre - bearing) <= 180.0) for centre, _, _ in bands)


def test_a_run_without_reversing_has_no_onsets():
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "proposed")])
    r = retreat.analyse_run(sc)
    assert r.onsets == () and r.reverse_m == 0.0
    for row in retreat.table([retreat.to_dict(r)]):
        assert row["onsets"] == 0 and math.isnan(row["ratio_median"])


def test_a_method_without_an_nmpc_is_refused():
    sc, _ = load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", "best_fixed_rate")])
    with pytest.raises(ValueError, match="best_fixed_rate"):
        retreat.analyse_run(sc)


def test_cli_writes_the_result_and_refuses_a_method_without_an_nmpc(tmp_path):
    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "cosim.cli", "retreat", str(SCENARIOS / "scenario1.toml"),
           "--seeds", "1", "--jobs", "1", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO)
    assert done.returncode == 0, done.stderr
    assert "scenario1" in done.stdout and "comm_baseline" in done.stdout
    runs = json.loads((out / "retreat.json").read_text())["runs"]
    assert [r["seed"] for r in runs] == [1] and runs[0]["onsets"]
    bad = subprocess.run(cmd[:5] + ["--method", "best_fixed_rate"], capture_output=True,
                         text=True, timeout=60, cwd=REPO)
    assert bad.returncode == 2 and "best_fixed_rate" in bad.stderr


@pytest.mark.parametrize("seed, slow_check, steps, prefix, floor", [
    (19, False, 150, "forward:", 0.0),   # reverse onset at step 143, ratio 0.69
    (15, True, 145, "moving:", 0.1),     # slow onset at step 137, ratio 0.99
])
def test_reverse_check_takes_a_cheaper_moving_plan_and_changes_nothing_before(
        seed, slow_check, steps, prefix, floor):
    """Scenario 2 as it was laid out until 2026-12-18 (scenarios/scenario2_spread.toml): where `cosim retreat` found a plan of the communication baseline's own
    problem that keeps moving and costs less than the one it chose (docs/results.md),
    planner.reverse_check = 'onset' (with slow_check for a slow onset) takes it.

    The onsets were found with the planner before planner.blocked_now_is_nlos: with R = psi
    that setting changes only a constant of the problem, but it moves the solves within
    their tolerance, and over 140 steps seed 19's run drifts off this onset; so the case is
    run as it was found."""
    runs = {}
    for mode in ("off", "onset"):
        sc, _ = load_scenario(SCENARIOS / "scenario2_spread.toml", [
            ("seed", seed), ("planner.method", "comm_baseline"), ("planner.reverse_check", mode),
            ("planner.slow_check", slow_check), ("planner.blocked_now_is_nlos", False)])
        runs[mode] = run_inprocess(sc, max_steps=steps)
    stats = {m: [msg for t, msg in r.messages if t == p.PLANNER_STATS] for m, r in runs.items()}
    commands = {m: [msg for t, msg in r.messages if t == p.PLANNER_COMMAND] for m, r in runs.items()}
    switched = [i for i, s in enumerate(stats["onset"]) if s["status"].startswith(("forward:", "moving:"))]
    assert switched, "no plan taken"
    first = switched[0]
    assert stats["onset"][first]["status"].startswith(prefix)
    # Until then the check found the chosen plan cheaper (or did not run): the same decisions.
    strip = lambda ms: [{k: v for k, v in m.items() if k != "solve_ms"} for m in ms]  # noqa: E731
    assert strip(commands["onset"][:first]) == strip(commands["off"][:first])
    assert commands["off"][first]["v_mps"] < floor <= commands["onset"][first]["v_mps"] + 1e-7
