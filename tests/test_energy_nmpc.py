"""energy_nmpc: an NMPC whose cost is the energy the summary counts (services/planner/nmpc.py,
docs/model.md "energy_nmpc")."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from orchestrator.inprocess import run_inprocess
from orchestrator.scenario import load_scenario
from services.planner import nmpc, solvers
from services.world.energy import motion_power_W
from tests.helpers import SCENARIOS


def _planner(**planner):
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", [
        ("planner.method", "energy_nmpc"), ("planner.energy_arrival_s", 12.8),
        *((f"planner.{k}", v) for k, v in planner.items())])
    return sc, nmpc.NmpcPlanner(sc)


def test_its_motion_power_over_estimates_the_worlds_by_at_most_the_stated_bound():
    sc, planner = _planner()
    rb = sc.robot
    rolling = 2.0 * rb.friction_mu * rb.mass_kg * rb.gravity_mps2
    u, before = ca.SX.sym("u", 2), ca.SX.sym("b", 2)
    smooth = ca.Function("p", [u, before], [planner._motion_power_W(u, before, rolling)])
    bound = ((rb.mass_kg + rb.inertia_kgm2) * nmpc.SMOOTH_POWER_M2PS3 / 2
             + 1.5 * rolling * nmpc.SMOOTH_SPEED_MPS)
    rng = np.random.default_rng(7)
    for _ in range(2000):
        v, w = rng.uniform(-0.5, 1.5), rng.uniform(-0.5, 0.5)
        v0, w0 = v - rng.uniform(-0.1, 0.1), w - rng.uniform(-0.3, 0.3)
        exact = motion_power_W(v, w, v0, w0, rb, sc.dt_s)
        approx = float(smooth([v, w], [v0, w0]))
        assert exact - 1e-9 <= approx <= exact + bound + 1e-9, (v, w, v0, w0)
    assert bound < 0.07   # W: under 0.007 J per step


def test_the_cost_to_go_is_rolling_friction_and_the_cheapest_cruise_to_the_goal():
    sc, planner = _planner()
    m, rolling = sc.robot.mass_kg, 14.48
    d, v, P = ca.SX.sym("d"), ca.SX.sym("v"), ca.SX.sym("P")
    V = ca.Function("V", [d, v, P], [planner._cost_to_go(d, v, rolling, P)])
    eps = planner._GOAL_SMOOTHING_M
    for dist, price in ((5.0, 1.0), (2.0, 4.0), (8.0, 0.5)):
        v_opt = (price * (dist + eps) / m) ** (1 / 3)
        slow, fast = 0.3 * v_opt, 2.0 * v_opt
        # Slower than v_opt: accelerate to it once, then cruise (the smoothing 0.05 m/s).
        expect_slow = rolling * dist + 1.5 * m * v_opt ** 2 - 0.5 * m * slow ** 2
        assert float(V(dist, slow, price)) == pytest.approx(expect_slow, rel=0.02)
        # Faster: keep the speed (braking recovers nothing).
        assert float(V(dist, fast, price)) == pytest.approx(rolling * dist + price * dist / fast, rel=0.02)
        # Never below the rolling friction of the distance, and smooth across v_opt.
        grid = np.linspace(0.0, 2.5 * v_opt, 200)
        values = np.array([float(V(dist, x, price)) for x in grid])
        assert values.min() >= rolling * dist
        assert np.abs(np.diff(values, 2)).max() < 1.0


def test_it_arrives_on_its_target_with_less_energy_than_the_proposed_method():
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", [("planner.method", "energy_nmpc"),
                                                        ("planner.energy_arrival_s", 12.8)])
    mine = run_inprocess(sc).summary
    proposed = run_inprocess(sc.replace(planner=dataclasses.replace(sc.planner, method="proposed"))).summary
    assert mine["reached_goal"] and mine["collisions"] == 0 and mine["lost_Mb"] == 0.0
    assert abs(mine["duration_s"] - 12.8) <= 0.5
    assert mine["total_energy_J"] < proposed["total_energy_J"]
    assert mine["total_energy_J"] >= mine["energy_floor_at_arrival_J"]


def test_by_default_it_takes_its_arrival_target_from_the_proposed_run():
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", [("planner.method", "energy_nmpc"),
                                                        ("max_duration_s", 3.0)])
    with pytest.raises(ValueError, match="energy_arrival_s"):
        nmpc.NmpcPlanner(sc)
    from orchestrator.offline_targets import needs_targets, with_targets_of
    assert needs_targets(sc)
    summary = {"reached_goal": True, "duration_s": 12.3, "final_buffer_Mb": 600.0, "lost_Mb": 0.0}
    assert with_targets_of(sc, summary).planner.energy_arrival_s == 12.3
    priced = sc.replace(planner=dataclasses.replace(sc.planner, energy_time_knob="price",
                                                    energy_time_price_W=2.0))
    assert not needs_targets(priced)
    assert nmpc.NmpcPlanner(priced).time_price_W(_observation(priced)) == pytest.approx(2.0)


def test_the_arrival_target_raises_the_price_behind_schedule_and_lowers_it_ahead():
    sc, planner = _planner()
    on_time = planner.time_price_W(_observation(sc, x=0.5, t=0.0))
    late = planner.time_price_W(_observation(sc, x=0.5, t=4.0))
    early = planner.time_price_W(_observation(sc, x=6.0, t=4.0))
    assert early < on_time < late
    # On time: the cost-to-go's best cruise is the speed that arrives at the target.
    d = 9.0 - sc.robot.goal_tolerance_m
    assert (on_time * d / sc.robot.mass_kg) ** (1 / 3) == pytest.approx(d / 12.8)


def test_its_real_time_iteration_is_convexified_exact_hessian_sqp_close_to_the_converged_plan():
    """solver 'sqp_rti': one exact-Hessian SQP step per decision, every stage block of its
    Hessian made positive definite, each step lowering the merit function; in Scenario 2 it
    spends about what the converged (Ipopt) mode spends (docs/model.md, "energy_nmpc")."""
    sc, planner = _planner(solver="sqp_rti")
    first, retry = planner._rti_attempts
    assert isinstance(first, solvers.ConvexifiedSqpStep)
    obs = _observation(sc)
    planner.make_step(obs)                                  # step 0: the converged cold solve
    w, lam_x, lam_g = planner._guess
    params = planner._parameters(obs)
    lbx, ubx = planner._variable_bounds(obs)
    h = first.convexified_hessian(w, params, lam_g)
    size = planner.layout.n_stage
    stage_blocks = h[:planner.N * size * size].reshape(planner.N, size, size)
    assert np.linalg.eigvalsh(stage_blocks).min() >= 0.99 * nmpc._SQP_HESSIAN_MARGIN
    w_new, *_rest, ok, status, _its = first.solve(w, params, lbx, ubx, planner._lbg,
                                                  planner._ubg, lam_g=lam_g)
    merit = lambda x: float(first._merit.call(w=x, p=params, lbg=planner._lbg,  # noqa: E731
                                              ubg=planner._ubg)["phi"][0])
    assert ok and status.startswith("step") and merit(w_new) <= merit(w)

    rti = run_inprocess(sc).summary
    converged = run_inprocess(sc.replace(planner=dataclasses.replace(sc.planner,
                                                                     solver="ipopt"))).summary
    assert rti["reached_goal"] and rti["collisions"] == 0 and rti["lost_Mb"] == 0.0
    assert abs(rti["duration_s"] - 12.8) <= 0.5
    assert rti["total_energy_J"] <= 1.02 * converged["total_energy_J"]


def test_a_step_that_lowers_no_merit_is_not_taken_and_ipopt_solves_that_decision(monkeypatch):
    sc, planner = _planner(solver="sqp_rti")
    obs = _observation(sc)
    planner.make_step(obs)
    monkeypatch.setattr(solvers.ConvexifiedSqpStep, "STEP_LENGTHS", ())
    out = planner.make_step(obs)
    assert out.success and out.status.startswith("rti_no_descent:ipopt:")


def _observation(sc, x: float | None = None, t: float = 0.0):
    from services.types import Command, Observation, Pose
    sx, sy, th = sc.robot.start
    return Observation(int(round(t / sc.dt_s)), t, Pose(sx if x is None else x, sy, th),
                       sc.buffer.initial_Mb, Command(0.0, 0.0, sc.buffer.psi_Mbps), ())
