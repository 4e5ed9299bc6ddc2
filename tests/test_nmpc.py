"""NMPC planner core (services/planner/nmpc.py) on hand-made observations.

Each test builds a small scenario, feeds the planner observations and checks the plan
itself (not a closed loop): what it sends across a predicted shadow, that it respects the
bounds, the rate limits and the workspace, that it is deterministic and that the
fixed-rate baselines send psi. The shadow, bounds/rate-limit and determinism tests run for
every solver mode (planner.solver); their plans come from a warm step (the second), so
that the real-time iteration is what is tested, not its converged first step. The JIT
test compiles a tiny problem into a cache directory in tmp.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planner import solvers
from services.planner.nmpc import NmpcPlanner
from services.types import Command, Observation, Obstacle, PlannerOutput, Pose
from tests import helpers

PSI = 500.0
TOL = 1e-6
MODES = ("ipopt", "sqp_rti")

# A static person at (4.5, 4.0) seen from the base station at (0, 0) shadows the straight
# path y = 5 for x in about [5.3, 5.9] (a window of a few steps at the robot's speed).
SHADOW_OBSTACLE = {"position": [4.5, 4.0], "velocity": [0.0, 0.0], "radius_m": 0.2,
                   "noise_std_m": 0.0}


def make_scenario(method="proposed", horizon=30, obstacles=(SHADOW_OBSTACLE,), solver="ipopt",
                  **extra):
    sections = {"base_station": {"position": [0.0, 0.0]},
                "planner": {"method": method, "horizon": horizon, "solver": solver}}
    for key, value in extra.items():   # planner__max_iterations=1: one key of a section
        section, _, name = key.partition("__")
        if name:
            sections.setdefault(section, {})[name] = value
        else:
            sections[section] = value
    return helpers.scenario(name="nmpc-test", obstacles=obstacles, **sections)


def observation(scenario, x, y, theta, v, buffer_Mb=400.0, rate_Mbps=PSI, step=0,
                t_s=None, omega=0.0):
    """The robot cruising along the reference: t_s puts the reference waypoint at x."""
    if t_s is None:
        t_s = max(x - scenario.robot.start[0], 0.0) / scenario.planner.reference_speed_mps
    obstacles = tuple(Obstacle(id=i, x_m=o.position[0], y_m=o.position[1], vx_mps=o.velocity[0],
                               vy_mps=o.velocity[1], radius_m=o.radius_m)
                      for i, o in enumerate(scenario.obstacles))
    return Observation(step=step, t_s=t_s, pose=Pose(x, y, theta), buffer_Mb=buffer_Mb,
                       last_command=Command(v, omega, rate_Mbps), obstacles=obstacles)


def blocked(scenario, x, y, shrink_m=0.0):
    """True LOS test of the world: the segment BS -> robot crosses an obstacle disc."""
    bx, by = scenario.base_station.position
    for o in scenario.obstacles:
        cx, cy = o.position
        ex, ey = x - bx, y - by
        t = min(max(((cx - bx) * ex + (cy - by) * ey) / (ex * ex + ey * ey), 0.0), 1.0)
        if math.hypot(cx - bx - t * ex, cy - by - t * ey) < o.radius_m - shrink_m:
            return True
    return False


def assert_plan_admissible(planner: NmpcPlanner, out: PlannerOutput, obs: Observation):
    sc = planner.scenario
    rb, ch = sc.robot, sc.channel
    inputs = np.column_stack([out.plan_v_mps, out.plan_omega_radps, out.plan_rate_Mbps])
    assert inputs.shape == (sc.planner.horizon, 3)
    assert np.all(inputs[:, 0] >= rb.v_min_mps - TOL) and np.all(inputs[:, 0] <= rb.v_max_mps + TOL)
    assert np.all(np.abs(inputs[:, 1]) <= rb.omega_max_radps + TOL)
    assert np.all(inputs[:, 2] >= 0.0) and np.all(inputs[:, 2] <= ch.rate_max_Mbps + TOL)
    prev = np.array([obs.last_command.v_mps, obs.last_command.omega_radps,
                     obs.last_command.rate_Mbps])
    steps = np.diff(np.vstack([prev, inputs]), axis=0)
    limits = np.array([rb.accel_max_mps2, rb.alpha_max_radps2, ch.rate_accel_max_Mbps2]) * sc.dt_s
    if sc.planner.method != "proposed":
        limits[2] = np.inf                                 # R is not a decision variable
    assert np.all(np.abs(steps) <= limits * (1 + 1e-6) + TOL), np.abs(steps).max(axis=0)
    x_min, x_max, y_min, y_max = sc.workspace
    xy = np.array(out.plan_xy)
    assert len(xy) == sc.planner.horizon + 1 and len(out.plan_buffer_Mb) == len(xy)
    assert len(out.plan_rate_Mbps) == sc.planner.horizon
    assert np.all(xy[1:, 0] >= x_min - TOL) and np.all(xy[1:, 0] <= x_max + TOL)
    assert np.all(xy[1:, 1] >= y_min - TOL) and np.all(xy[1:, 1] <= y_max + TOL)
    # The command is the plan's u_0 and lies within one rate-limit step of the last command.
    c = out.command
    assert abs(c.v_mps - prev[0]) <= limits[0] + TOL and abs(c.omega_radps - prev[1]) <= limits[1] + TOL
    assert c.v_mps == pytest.approx(inputs[0, 0], abs=1e-6)


def next_observation(sc, obs: Observation, out: PlannerOutput) -> Observation:
    """The observation one step later if the plan's z_1 is reached exactly."""
    c = out.command
    return Observation(step=obs.step + 1, t_s=obs.t_s + sc.dt_s,
                       pose=Pose(*out.plan_xy[1], obs.pose.theta_rad + c.omega_radps * sc.dt_s),
                       buffer_Mb=out.plan_buffer_Mb[1], last_command=c, obstacles=obs.obstacles)


def warm_step(planner: NmpcPlanner, obs: Observation, steps: int = 1):
    """A cold step at obs, then ``steps`` warm (for sqp_rti: real-time iteration) steps
    along the plan. Every output must be admissible; returns the last observation and output.
    """
    out = planner.make_step(obs)
    for _ in range(steps):
        assert out.success, out.status
        assert_plan_admissible(planner, out, obs)
        obs = next_observation(planner.scenario, obs, out)
        out = planner.make_step(obs)
    return obs, out


@pytest.fixture(scope="module", params=MODES)
def shadow_plans(request):
    """Proposed and motion-baseline plans from x ~ 3, the shadow ~2.5 m ahead, after five
    warm steps from x = 2.6 (a real-time iteration improves its plan from step to step)."""
    plans = {}
    for method in ("proposed", "motion_baseline"):
        sc = make_scenario(method, solver=request.param)
        planner = NmpcPlanner(sc)
        obs, out = warm_step(planner, observation(sc, 2.6, 5.0, 0.0, v=0.8), steps=5)
        plans[method] = (sc, planner, obs, out)
    return plans


def test_proposed_stops_sending_in_a_predicted_shadow_and_empties_the_buffer_before(shadow_plans):
    sc, planner, obs, out = shadow_plans["proposed"]
    assert out.success, out.status
    xy = out.plan_xy
    # Rate R_j is sent from position j. Deep inside the shadow (5 cm inside the disc's edge).
    inside = [j for j in range(sc.planner.horizon) if blocked(sc, *xy[j], shrink_m=0.05)]
    assert len(inside) >= 3, "the plan must cross the shadow for the test to mean anything"
    rates = np.array(out.plan_rate_Mbps)
    assert rates[inside].max() < 0.02 * PSI, rates[inside]
    # Before the shadow it sends above psi (pre-empties the buffer for the window) ...
    before = rates[:inside[0]]
    assert before.max() > 1.2 * PSI, before
    buffer = np.array(out.plan_buffer_Mb)
    # ... over the approach: the buffer enters the window below the 400 Mb it had at
    # x = 2.6. The converged plan also does so from this step on (the real-time
    # iteration's plan ramps R down from psi a step earlier: mean 499 Mbps here).
    assert buffer[inside[0]] < 400.0 - 10.0
    if sc.planner.solver == "ipopt":
        assert before.mean() > PSI, before
        assert buffer[inside[0]] < obs.buffer_Mb
    # ... so that the buffer fills up inside the window without overflowing.
    assert buffer.max() <= sc.buffer.max_Mb + 1e-3 and buffer.min() >= -1e-3
    assert_plan_admissible(planner, out, obs)


def test_motion_baseline_sends_psi_through_the_shadow(shadow_plans):
    sc, planner, obs, out = shadow_plans["motion_baseline"]
    assert out.success, out.status
    inside = [j for j in range(sc.planner.horizon) if blocked(sc, *out.plan_xy[j], shrink_m=0.05)]
    assert len(inside) >= 3
    assert out.plan_rate_Mbps == (PSI,) * sc.planner.horizon
    assert out.command.rate_Mbps == PSI
    assert_plan_admissible(planner, out, obs)


def test_prediction_model_sees_the_shadow(shadow_plans):
    """E[gamma] blends LOS/NLOS: ~NLOS deep in the shadow, ~LOS well outside it."""
    sc, planner, obs, _ = shadow_plans["proposed"]
    ch = sc.channel
    d = math.hypot(5.6, 5.0)
    nlos = ch.nlos_C_dB - 10 * ch.nlos_eta * math.log10(d) - ch.noise_dBm
    los = ch.los_C_dB - 10 * ch.los_eta * math.log10(d) - ch.noise_dBm
    assert blocked(sc, 5.6, 5.0, shrink_m=0.1)
    assert planner.expected_cnr_dB(obs, 5.6, 5.0) == pytest.approx(nlos, abs=0.5)
    d = math.hypot(3.0, 5.0)
    los = ch.los_C_dB - 10 * ch.los_eta * math.log10(d) - ch.noise_dBm
    assert planner.expected_cnr_dB(obs, 3.0, 5.0) == pytest.approx(los, abs=0.1)
    assert los == pytest.approx(85 - 25 * math.log10(d))  # docs/model.md CNR decision


@pytest.mark.parametrize("edge_offset_m", [-0.03, 0.03])
def test_a_link_blocked_now_is_nlos_in_the_plan_and_a_lit_one_keeps_the_smooth_edge(edge_offset_m):
    """Stage 0 (the robot where it is, the person where it is): just inside the disc the
    planned power of u_0 is the NLOS power, where the smooth indicator alone would say
    partly lit; just outside it both settings plan the same smooth, partly shadowed power."""
    from services.channel.model import path_gain_dB, required_power_W
    r_o = SHADOW_OBSTACLE["radius_m"]
    cx, cy = SHADOW_OBSTACLE["position"]
    xs = np.linspace(5.0, 5.6, 60001)
    dist = np.abs(cx * 5.0 - cy * xs) / np.hypot(xs, 5.0)   # person to segment (0, 0)-(x, 5)
    x = float(xs[np.argmin(np.abs(dist - (r_o + edge_offset_m)))])
    rate_Mbps = 50.0

    def planned_power_W(blocked_now_is_nlos):
        sc = make_scenario(planner__blocked_now_is_nlos=blocked_now_is_nlos)
        planner = NmpcPlanner(sc)
        obs = observation(sc, x, 5.0, 0.0, v=0.8, rate_Mbps=rate_Mbps)
        inputs = np.zeros((sc.planner.horizon, 3))
        inputs[:, 0] = 0.8
        inputs[0, 2] = rate_Mbps / 1000.0           # R_0 only: the power term is P_T,0 alone
        _J, _quad, power = planner.objective(obs, planner.start_from_inputs(obs, inputs))
        return sc, power / sc.planner.power_weight

    sc, exact = planned_power_W(True)
    _, smooth = planned_power_W(False)
    ch, d = sc.channel, math.hypot(x, 5.0)
    nlos_W = required_power_W(rate_Mbps, path_gain_dB(d, False, ch) - ch.noise_dBm, ch)
    los_W = required_power_W(rate_Mbps, path_gain_dB(d, True, ch) - ch.noise_dBm, ch)
    assert blocked(sc, x, 5.0) == (edge_offset_m < 0)
    if edge_offset_m < 0:
        assert exact == pytest.approx(nlos_W, rel=1e-9)
        assert smooth < 0.2 * nlos_W            # the smooth edge alone: partly lit (0.13x)
    else:
        assert exact == smooth
        assert 10 * los_W < exact < nlos_W      # a lit link near the edge keeps its blur


def test_real_time_mode_predicts_shadows_with_its_extra_margin():
    """solver = 'sqp_rti' widens every blocking disc by rti_extra_blocking_margin_m: at a
    point whose line of sight passes the person between the two predicted edges, the
    converged mode predicts mostly LOS and the real-time mode mostly NLOS; with the extra
    margin at 0 both predict the same."""
    r_o = SHADOW_OBSTACLE["radius_m"]
    cx, cy = SHADOW_OBSTACLE["position"]
    xs = np.linspace(5.7, 7.5, 4001)
    # Distance from the person's centre to the segment base station (0, 0) -> (x, 5).
    dist = np.abs(cx * 5.0 - cy * xs) / np.hypot(xs, 5.0)

    def cnr(solver, **planner):
        sc = make_scenario(solver=solver, **{f"planner__{k}": v for k, v in planner.items()})
        pl = sc.planner
        between = r_o + pl.blocking_margin_m + 0.5 * pl.rti_extra_blocking_margin_m
        x = float(xs[np.argmin(np.abs(dist - between))])
        return NmpcPlanner(sc).expected_cnr_dB(observation(sc, x, 5.0, 0.0, v=0.8), x, 5.0)

    assert cnr("ipopt") > cnr("sqp_rti") + 10.0
    assert cnr("sqp_rti", rti_extra_blocking_margin_m=0.0) == pytest.approx(
        cnr("ipopt", rti_extra_blocking_margin_m=0.0), abs=1e-9)


@pytest.mark.parametrize("mode", MODES)
def test_fixed_rate_methods_send_psi_even_inside_a_shadow(mode):
    for method in ("comm_baseline", "motion_baseline"):
        sc = make_scenario(method, solver=mode)
        planner = NmpcPlanner(sc)
        # Standing in the shadow: psi <= R_max_P is infeasible here, only the slack helps.
        obs, out = warm_step(planner, observation(sc, 5.6, 5.0, 0.0, v=0.5))
        assert out.success, (method, out.status)
        assert out.command.rate_Mbps == PSI
        assert out.plan_rate_Mbps == (PSI,) * sc.planner.horizon
        assert all(b == pytest.approx(obs.buffer_Mb) for b in out.plan_buffer_Mb)
        assert_plan_admissible(planner, out, obs)


@pytest.mark.parametrize("mode", MODES)
def test_rate_limits_hold_from_an_extreme_previous_input(mode):
    """u_prev at the bounds: the whole plan keeps |u_j - u_{j-1}| <= a dt, from u_prev."""
    sc = make_scenario("proposed", horizon=20, solver=mode)
    planner = NmpcPlanner(sc)
    obs = observation(sc, 2.0, 5.0, 0.3, v=1.5, omega=-0.5, rate_Mbps=1200.0, buffer_Mb=100.0)
    out = planner.make_step(obs)
    assert out.success, out.status
    assert_plan_admissible(planner, out, obs)
    # The rate can only come down 100 Mbps per step from 1200.
    assert out.command.rate_Mbps >= 1100.0 - TOL
    # The warm step from there (the previous input still at the edge of the limits).
    obs1 = next_observation(sc, obs, out)
    out1 = planner.make_step(obs1)
    assert out1.success, out1.status
    assert_plan_admissible(planner, out1, obs1)
    assert out1.command.rate_Mbps >= out.command.rate_Mbps - 100.0 - TOL


@pytest.mark.parametrize("mode", MODES)
def test_inside_a_shadow_the_deadband_stops_sending_even_a_residue_above_the_ramp(mode):
    """Ramping down into a shadow, R_prev lands a solver residue above a multiple of the
    100 Mbps step (here 100.0005 Mbps): the rate limit alone would floor the next rate at
    0.0005 Mbps, which the world counts as sending in NLOS. The deadband sends exactly 0."""
    sc = make_scenario("proposed", horizon=20, solver=mode)
    planner = NmpcPlanner(sc)
    x = 5.6   # inside the static person's shadow on y = 5
    assert blocked(sc, x, 5.0)
    obs = observation(sc, x, 5.0, 0.0, v=0.8, rate_Mbps=100.0005, buffer_Mb=50.0)
    out = planner.make_step(obs)
    assert out.success, out.status
    assert out.plan_rate_Mbps[0] < sc.planner.rate_deadband_Mbps
    assert out.command.rate_Mbps == 0.0

@pytest.mark.parametrize("mode", MODES)
def test_plan_stays_in_the_workspace_when_heading_out_of_it(mode):
    """A narrow corridor y in [4.5, 5.5]: heading up-right at 1 m/s, the plan must turn."""
    sc = make_scenario("proposed", horizon=30, obstacles=(), workspace=[0.0, 10.0, 4.5, 5.5],
                       solver=mode)
    planner = NmpcPlanner(sc)
    obs, out = warm_step(planner, observation(sc, 1.92, 5.0, 0.8, v=1.0))
    assert out.success, out.status
    assert_plan_admissible(planner, out, obs)
    ys = np.array(out.plan_xy)[:, 1]
    assert ys.max() > 5.2   # the bound was in play (straight on it would leave at ~5.5)


def rollout(planner: NmpcPlanner, steps: int):
    """A short loop in the exact model: the next observation is the plan's z_1.

    Returns the observations and the outputs.
    """
    sc = planner.scenario
    obs = observation(sc, 0.5, 5.0, 0.0, v=0.0, t_s=0.0)
    observations, outs = [], []
    for k in range(steps):
        out = planner.make_step(obs)
        observations.append(obs)
        outs.append(out)
        x, y = out.plan_xy[1]
        c = out.command
        theta = obs.pose.theta_rad + c.omega_radps * sc.dt_s
        buffer = obs.buffer_Mb + (sc.buffer.psi_Mbps - c.rate_Mbps) * sc.dt_s
        obs = Observation(step=k + 1, t_s=(k + 1) * sc.dt_s, pose=Pose(x, y, theta),
                          buffer_Mb=buffer, last_command=c, obstacles=obs.obstacles)
    return observations, outs


def decision(out: PlannerOutput):
    """Everything of an output except the wall-clock time."""
    return (out.command, out.plan_xy, out.plan_buffer_Mb, out.plan_rate_Mbps, out.iterations,
            out.status, out.success)


@pytest.mark.parametrize("mode", MODES)
def test_deterministic_two_fresh_planners_give_identical_outputs(mode):
    sc = make_scenario("proposed", horizon=20, solver=mode)
    observations, outs_a = rollout(NmpcPlanner(sc), 8)
    assert all(o.success for o in outs_a)
    b = NmpcPlanner(sc)
    outs_b = [b.make_step(obs) for obs in observations]
    assert [decision(o) for o in outs_a] == [decision(o) for o in outs_b]
    # reset() forgets the warm start: the next solve is the cold one of a fresh planner.
    b.reset()
    assert decision(b.make_step(observations[0])) == decision(outs_a[0])


def test_a_built_problem_is_reused_with_its_inputs_cleared():
    """A second planner of the same problem (another seed) takes the first one's solvers,
    and starts exactly as a new one would: the same outputs as the first planner's on the
    same observations, after the first has left its own inputs in the solvers' buffers."""
    from services.planner import nmpc
    sc = make_scenario("proposed", horizon=20)
    a = NmpcPlanner(sc)
    observations, outs_a = rollout(a, 6)
    b = NmpcPlanner(sc.replace(seed=sc.seed + 1))
    assert b._solver_warm is a._solver_warm and b._solver_cold is a._solver_cold
    assert [decision(b.make_step(obs)) for obs in observations] == [decision(o) for o in outs_a]
    other = NmpcPlanner(make_scenario("comm_baseline", horizon=20))
    assert other._solver_warm is not a._solver_warm
    assert len(nmpc._BUILT) <= nmpc._BUILT_MAX


def test_warm_start_makes_later_steps_cheap():
    sc = make_scenario("proposed", horizon=30)
    planner = NmpcPlanner(sc)
    _, outs = rollout(planner, 12)
    assert all(o.success for o in outs)
    assert np.median([o.iterations for o in outs[1:]]) <= 10


def test_real_time_iteration_follows_the_converged_plan():
    """sqp_rti: step 0 is the converged Ipopt solve, later steps are single QPs whose plans
    stay close to the converged planner's on the same observations over the next stages
    (measured from a standstill: <= 4.5 cm over the first 5 stages, v equal, R within
    ~70 Mbps; the far tail and omega differ more: not converged, so not identical)."""
    sc_rti = make_scenario("proposed", horizon=20, solver="sqp_rti")
    observations, outs = rollout(NmpcPlanner(sc_rti), 10)
    assert all(o.success for o in outs)
    assert outs[0].status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert all(o.status == "rti" for o in outs[1:]), [o.status for o in outs]
    ref = NmpcPlanner(make_scenario("proposed", horizon=20))
    ref_outs = [ref.make_step(obs) for obs in observations]
    for a, b in zip(outs, ref_outs):
        assert np.abs(np.array(a.plan_xy[:6]) - np.array(b.plan_xy[:6])).max() < 0.06
        assert abs(a.command.v_mps - b.command.v_mps) < 1e-3
        assert abs(a.command.rate_Mbps - b.command.rate_Mbps) < 100.0


def test_jit_builds_once_per_problem_and_reuses_the_cache(tmp_path, monkeypatch):
    """A tiny problem (N = 3, no obstacles, motion baseline): the first planner compiles,
    a second one of the same problem loads the cached libraries and decides the same."""
    monkeypatch.setenv(solvers.CACHE_ENV, str(tmp_path))
    sc = make_scenario("motion_baseline", horizon=3, obstacles=(), solver="sqp_rti",
                       planner={"method": "motion_baseline", "horizon": 3,
                                "solver": "sqp_rti", "jit": True})
    before = solvers.compile_count
    a = NmpcPlanner(sc)
    built = solvers.compile_count - before
    assert built == 2                                   # the NLP's and the RTI's functions
    libraries = sorted(p.name for p in tmp_path.glob("*.so"))
    assert len(libraries) == 2
    b = NmpcPlanner(sc)
    assert solvers.compile_count - before == built      # cache hit: nothing compiled
    assert sorted(p.name for p in tmp_path.glob("*.so")) == libraries
    observations, outs_a = rollout(a, 3)
    outs_b = [b.make_step(obs) for obs in observations]
    assert all(o.success for o in outs_a)
    assert [decision(o) for o in outs_a] == [decision(o) for o in outs_b]
    # Another problem (horizon 4) is another hash: compiled again, next to the first.
    NmpcPlanner(make_scenario("motion_baseline", horizon=4, obstacles=(),
                              planner={"method": "motion_baseline", "horizon": 4,
                                       "jit": True}))
    assert solvers.compile_count - before == built + 1
    assert len(list(tmp_path.glob("*.so"))) == 3


def test_failed_solve_returns_an_admissible_fallback():
    # One iteration is never enough: every solve fails.
    sc = make_scenario("proposed", horizon=20, planner={"method": "proposed", "horizon": 20,
                                                          "max_iterations": 1,
                                                          "cold_max_iterations": 1})
    planner = NmpcPlanner(sc)
    obs = observation(sc, 2.0, 5.0, 0.0, v=1.2, rate_Mbps=800.0)
    out = planner.make_step(obs)
    assert not out.success and out.status
    # No previous plan: brake (v and omega toward 0 within one rate-limit step), keep R.
    assert out.command.v_mps == pytest.approx(1.2 - 0.1)
    assert out.command.omega_radps == 0.0 and out.command.rate_Mbps == pytest.approx(800.0)

    # With a previous good plan, a failure sends that plan's next input.
    good = NmpcPlanner(make_scenario("proposed", horizon=20))
    first = good.make_step(obs)
    assert first.success
    planned_next = (first.plan_v_mps[1], first.plan_omega_radps[1], first.plan_rate_Mbps[1])
    good._solver_warm = planner._solver_warm          # the 1-iteration solver: fails
    nxt = Observation(step=1, t_s=obs.t_s + 0.1, pose=Pose(*first.plan_xy[1], 0.0),
                      buffer_Mb=first.plan_buffer_Mb[1], last_command=first.command,
                      obstacles=obs.obstacles)
    out = good.make_step(nxt)
    assert not out.success
    assert out.command.v_mps == pytest.approx(planned_next[0], abs=1e-9)
    assert out.command.rate_Mbps == pytest.approx(planned_next[2], abs=1e-6)


def test_unknown_extra_obstacles_keep_the_nearest():
    sc = make_scenario("proposed", horizon=10)
    planner = NmpcPlanner(sc)
    obs = observation(sc, 3.0, 5.0, 0.0, v=0.8)
    far = Obstacle(id=7, x_m=9.0, y_m=9.0, vx_mps=0.0, vy_mps=0.0, radius_m=0.25)
    extra = Observation(step=0, t_s=obs.t_s, pose=obs.pose, buffer_Mb=obs.buffer_Mb,
                        last_command=obs.last_command, obstacles=obs.obstacles + (far,))
    assert planner.make_step(extra).command == NmpcPlanner(sc).make_step(obs).command


def test_solver_prints_nothing(capfd):
    sc = make_scenario("proposed", horizon=10)
    planner = NmpcPlanner(sc)
    planner.make_step(observation(sc, 3.0, 5.0, 0.0, v=0.8))
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""


def test_sqp_steps_stop_at_the_step_tolerance_and_never_exceed_the_limit():
    """rti_step_tolerance_m > 0: the SQP steps of a decision stop once a step moves no
    planned position by more than it (status 'rti_converged'), at most rti_iterations."""
    observations, single = rollout(NmpcPlanner(make_scenario("proposed", horizon=20,
                                                             solver="sqp_rti")), 10)

    def decisions(iterations, tolerance):
        planner = NmpcPlanner(make_scenario("proposed", horizon=20, solver="sqp_rti",
                                            planner__rti_iterations=iterations,
                                            planner__rti_step_tolerance_m=tolerance))
        return [planner.make_step(obs) for obs in observations]

    # A tolerance no step can miss: one step per decision, exactly the single-step mode.
    loose = decisions(6, 10.0)
    plan = lambda o: (o.command, o.plan_xy, o.plan_rate_Mbps, o.iterations)  # noqa: E731
    assert [plan(o) for o in loose] == [plan(o) for o in single]
    assert all(o.status == "rti_converged" for o in loose[1:])
    # Without a tolerance every decision takes all its steps; with one, some stop early
    # and take fewer QP iterations than the full count on the same observations.
    full, early = decisions(4, 0.0), decisions(4, 1e-3)
    assert all(o.status == "rti" for o in full[1:])
    stopped = [i for i, o in enumerate(early[1:], 1) if o.status == "rti_converged"]
    assert stopped, [o.status for o in early]
    assert early[stopped[0]].iterations < full[stopped[0]].iterations
    assert all(o.success for o in early)


def test_real_time_mode_drives_scenario2_with_loose_single_qps():
    """The real-time mode in closed loop (Scenario 2's earlier layout, the one its QP
    settings were measured on: scenarios/scenario2_spread.toml; seed 1, in-process;
    benchmarks/NOTES.md, "Real-time iteration"): it reaches the
    goal without collision, every warm step is one QP that HPIPM solved at the first
    attempt (no retry, no fallback to Ipopt), and the QPs are cheap: the loose exit from a
    large barrier (mu0 = 1e5, 1e-4) in the absolute formulation needs 6 HPIPM iterations
    at the median on this run, where HPIPM's tight defaults with mu0 = 100 needed 20.
    Iteration counts, unlike times, are deterministic for the same inputs."""
    from dataclasses import replace

    from orchestrator.inprocess import run_inprocess
    from services import protocol as p

    from orchestrator.scenario import load_scenario

    spread, _ = load_scenario(helpers.SCENARIOS / "scenario2_spread.toml")
    sc = replace(spread, planner=replace(spread.planner, solver="sqp_rti"))
    run = run_inprocess(sc)
    assert run.summary["reached_goal"] and run.summary["collisions"] == 0
    stats = [m for topic, m in run.messages if topic == p.PLANNER_STATS]
    warm = stats[1:]
    assert len(warm) > 100
    assert all(m["status"] == "rti" for m in warm), {m["status"] for m in warm}
    assert np.median([m["iterations"] for m in warm]) <= 10


def test_a_qp_that_hpipm_does_not_finish_is_retried_then_solved_by_ipopt():
    """Real-time mode: a QP that the first HPIPM set-up does not finish (here: one that
    may take a single iteration) is retried with the second (mu0 = 1e4), and if that
    fails too the step is a warm Ipopt solve; the statuses say which."""
    sc = make_scenario(solver="sqp_rti")
    planner = NmpcPlanner(sc)
    first, retry = planner._rti_attempts
    one_iteration = first.variant(iter_max=1)
    obs = observation(sc, 2.6, 5.0, 0.0, v=0.8)
    obs, out = warm_step(planner, obs)
    assert out.status == "rti"

    planner._rti_attempts = (one_iteration, retry)
    obs = next_observation(sc, obs, out)
    out = planner.make_step(obs)
    assert out.success and out.status == "rti_retry"
    assert out.iterations > 1                       # 1 of the first attempt + the retry's
    assert_plan_admissible(planner, out, obs)

    planner._rti_attempts = (one_iteration, one_iteration)
    obs = next_observation(sc, obs, out)
    out = planner.make_step(obs)
    assert out.status.startswith("rti_qp_failed:ipopt:")
    assert out.success
    assert_plan_admissible(planner, out, obs)


def test_solver_options_pass_through_to_ipopt_and_hpipm():
    """planner.solver_options override the project's own options (do-mpc's nlpsol_opts)."""
    obs_of = lambda sc: observation(sc, 0.5, 5.0, 0.0, v=0.0)  # noqa: E731
    default = NmpcPlanner(make_scenario("proposed", horizon=20))
    assert default.make_step(obs_of(default.scenario)).success
    capped = NmpcPlanner(make_scenario("proposed", horizon=20,
                                       planner__solver_options={"ipopt.max_iter": 1}))
    out = capped.make_step(obs_of(capped.scenario))
    assert not out.success and out.iterations == 1 and out.status == "Maximum_Iterations_Exceeded"

    # hpipm.*: one HPIPM iteration finishes no QP, so the real-time step falls back to Ipopt.
    rti = NmpcPlanner(make_scenario("proposed", horizon=20, solver="sqp_rti",
                                    planner__solver_options={"hpipm.iter_max": 1}))
    first = rti.make_step(obs_of(rti.scenario))
    nxt = Observation(step=1, t_s=0.1, pose=Pose(*first.plan_xy[1], 0.0),
                      buffer_Mb=first.plan_buffer_Mb[1], last_command=first.command, obstacles=())
    assert rti.make_step(nxt).status.startswith("rti_qp_failed:ipopt:")
