"""CBF-QP safety filter (services/safety/cbf.py) in closed loop with the discrete unicycle.

The simulated world here is the paper's: x+ = x + v cos(theta) dt, y+ = y + v sin(theta) dt,
theta+ = theta + omega dt, obstacles p+ = p + v^o dt (+ optional white noise). The nominal
controller drives straight at the goal at 1 m/s (within the robot's own rate limits, so that
any change of the command is the filter's doing). Every barrier value below is the true one,
h = |p - p^o|^2 - r_safe^2 with r_safe = 0.35 m, at every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.integrate import quad

from services.safety.cbf import GRID_POINTS, CbfFilter, SafetyOutput
from services.settings import Scenario
from services.types import Command, Observation, Obstacle, Pose
from tests import helpers

R_SAFE = 0.35
RATE_MBPS = 437.0          # any value: the filter must pass it through untouched
START = (1.0, 5.0, 0.0)
GOAL = (9.0, 5.0)
BOUND_TOL = 1e-12          # float slack when checking bounds (v = v_prev + a dt rounds)


def make_scenario(obstacles=(), start=START, goal=GOAL, **safety) -> Scenario:
    """obstacles: ((x, y), (vx, vy)) pairs."""
    return helpers.scenario(start, goal, name="cbf-test", safety={"r_safe_m": R_SAFE, **safety},
                            obstacles=[{"position": list(p), "velocity": list(v)}
                                       for p, v in obstacles])


def nominal_command(pose: Pose, last: Command, scenario: Scenario) -> Command:
    """Straight at the goal at 1 m/s, heading by a P controller, within the rate limits."""
    robot, dt = scenario.robot, scenario.dt_s
    bearing = math.atan2(scenario.robot.goal[1] - pose.y_m, scenario.robot.goal[0] - pose.x_m)
    heading_error = (bearing - pose.theta_rad + math.pi) % (2 * math.pi) - math.pi
    v = min(1.0, last.v_mps + robot.accel_max_mps2 * dt)
    v = max(v, last.v_mps - robot.accel_max_mps2 * dt)
    omega = max(-robot.omega_max_radps, min(robot.omega_max_radps, 1.5 * heading_error))
    step = robot.alpha_max_radps2 * dt
    omega = max(last.omega_radps - step, min(last.omega_radps + step, omega))
    return Command(v, omega, RATE_MBPS)


@dataclass
class Run:
    true_h: list[float] = field(default_factory=list)       # every step, incl. the last state
    outputs: list[SafetyOutput] = field(default_factory=list)
    nominals: list[Command] = field(default_factory=list)
    previous: list[Command] = field(default_factory=list)    # last_command given to the filter
    reached_goal: bool = False


def simulate(scenario: Scenario, steps: int = 150, v0: float = 1.0, noise_std_m: float = 0.0,
             seed: int = 0) -> Run:
    dt = scenario.dt_s
    rng = np.random.default_rng(seed)
    filt = CbfFilter(scenario)
    x, y, theta = scenario.robot.start
    positions = [list(o.position) for o in scenario.obstacles]
    velocities = [o.velocity for o in scenario.obstacles]
    last = Command(v0, 0.0, RATE_MBPS)
    run = Run()

    def true_h() -> float:
        return min(((x - px) ** 2 + (y - py) ** 2 - R_SAFE ** 2 for px, py in positions),
                   default=math.inf)

    for k in range(steps):
        run.true_h.append(true_h())
        obstacles = tuple(Obstacle(i, p[0], p[1], vel[0], vel[1], 0.25)
                          for i, (p, vel) in enumerate(zip(positions, velocities)))
        obs = Observation(k, k * dt, Pose(x, y, theta), 400.0, last, obstacles)
        nominal = nominal_command(obs.pose, last, scenario)
        out = filt.make_step(obs, nominal)
        run.outputs.append(out)
        run.nominals.append(nominal)
        run.previous.append(last)
        v, omega = out.command.v_mps, out.command.omega_radps
        x, y, theta = x + v * math.cos(theta) * dt, y + v * math.sin(theta) * dt, theta + omega * dt
        for p, vel in zip(positions, velocities):
            p[0] += vel[0] * dt + noise_std_m * rng.standard_normal()
            p[1] += vel[1] * dt + noise_std_m * rng.standard_normal()
        last = out.command
        goal_x, goal_y = scenario.robot.goal
        if math.hypot(x - goal_x, y - goal_y) < scenario.robot.goal_tolerance_m:
            run.reached_goal = True
            break
    run.true_h.append(true_h())
    return run


def assert_admissible(scenario: Scenario, command: Command, previous: Command) -> None:
    robot, dt = scenario.robot, scenario.dt_s
    v, omega = command.v_mps, command.omega_radps
    assert robot.v_min_mps - BOUND_TOL <= v <= robot.v_max_mps + BOUND_TOL
    assert abs(omega) <= robot.omega_max_radps + BOUND_TOL
    assert abs(v - previous.v_mps) <= robot.accel_max_mps2 * dt + BOUND_TOL
    assert abs(omega - previous.omega_radps) <= robot.alpha_max_radps2 * dt + BOUND_TOL


# Obstacles that meet the robot on its path y = 5 (it is at x = 5 at t ~ 4 s at 1 m/s).
HEAD_ON = ((7.0, 5.0), (-0.4, 0.0))              # walks towards the robot along its path
HEAD_ON_OFFSET = ((7.0, 5.1), (-0.4, 0.0))       # the same, 0.1 m off the path
CROSSING_FROM_RIGHT = ((5.0, 3.0), (0.0, 0.5))   # crosses the path from the side
CROSSING_FROM_LEFT = ((5.0, 7.0), (0.0, -0.5))


# ----------------------------------------------------------------------------- encounters

@pytest.mark.parametrize("obstacle", [HEAD_ON, HEAD_ON_OFFSET, CROSSING_FROM_RIGHT,
                                      CROSSING_FROM_LEFT],
                         ids=["head_on", "head_on_offset", "crossing_right", "crossing_left"])
def test_moving_obstacle_encounter_keeps_h_nonnegative(obstacle):
    unfiltered = simulate(make_scenario([obstacle], enabled=False))
    assert min(unfiltered.true_h) < 0.0, "the encounter must be a collision without the filter"

    scenario = make_scenario([obstacle])
    run = simulate(scenario)
    assert min(run.true_h) >= 0.0
    assert any(out.intervened for out in run.outputs)
    assert all(out.feasible for out in run.outputs)
    for out, nominal, previous in zip(run.outputs, run.nominals, run.previous):
        assert out.command.rate_Mbps == nominal.rate_Mbps
        assert_admissible(scenario, out.command, previous)


def test_obstacle_velocity_enters_the_barrier_derivatives():
    """Same geometry, static vs approaching obstacle: only the approaching one is a threat
    at 2 m ahead (gap 1.55 m to the inflated disc), so only it makes the filter act (the
    prediction (3) and the derivatives of (1) include v^o)."""
    pose, last = Pose(1.0, 5.0, 0.0), Command(1.0, 0.0, RATE_MBPS)
    nominal = Command(1.0, 0.0, RATE_MBPS)
    outputs = {}
    for vx in (0.0, -1.0):
        scenario = make_scenario([((3.0, 5.0), (vx, 0.0))])
        obs = Observation(0, 0.0, pose, 400.0, last, (Obstacle(0, 3.0, 5.0, vx, 0.0, 0.25),))
        outputs[vx] = CbfFilter(scenario).make_step(obs, nominal)
    assert not outputs[0.0].intervened and outputs[0.0].status == "nominal_safe"
    moving = outputs[-1.0]
    assert moving.intervened
    assert moving.command.v_mps < 1.0 or moving.command.omega_radps != 0.0   # brakes or swerves


def test_hocbf_rows_match_finite_differences_of_the_continuous_model():
    """Row i of (1) evaluated at u = [a, omega] equals ddh + (a1 + a2) dh + a1 a2 h,
    differentiated numerically along the extended unicycle with a moving obstacle."""
    scenario = make_scenario([((3.0, 4.2), (-0.3, 0.4))])
    filt = CbfFilter(scenario)
    x0, y0, th0, v0 = 1.2, 4.9, 0.3, 0.8
    ox, oy, ovx, ovy = 3.0, 4.2, -0.3, 0.4
    a, omega = -0.7, 0.35
    obs = Observation(0, 0.0, Pose(x0, y0, th0), 400.0, Command(v0, 0.1, RATE_MBPS),
                      (Obstacle(0, ox, oy, ovx, ovy, 0.25),))
    cond = filt.conditions(obs)
    r = filt.r_cbf

    def h_at(t: float) -> float:
        # dz/dt = f(z) + g(z) u under constant u: v(s) = v0 + a s, theta(s) = th0 + omega s
        x = x0 + quad(lambda s: (v0 + a * s) * math.cos(th0 + omega * s), 0.0, t,
                      epsabs=1e-14, epsrel=1e-14)[0]
        y = y0 + quad(lambda s: (v0 + a * s) * math.sin(th0 + omega * s), 0.0, t,
                      epsabs=1e-14, epsrel=1e-14)[0]
        return (x - ox - ovx * t) ** 2 + (y - oy - ovy * t) ** 2 - r * r

    eps = 1e-3
    h_minus, h0, h_plus = h_at(-eps), h_at(0.0), h_at(eps)
    dh = (h_plus - h_minus) / (2 * eps)
    ddh = (h_plus - 2 * h0 + h_minus) / eps ** 2
    a1, a2 = scenario.safety.alpha1, scenario.safety.alpha2
    expected = ddh + (a1 + a2) * dh + a1 * a2 * h0
    value = cond.G[0] @ np.array([a, omega]) + cond.c[0]
    assert value == pytest.approx(expected, abs=1e-5)


# ----------------------------------------------------------------------------- nominal

def test_far_obstacles_leave_the_nominal_untouched():
    far = [((5.0, 9.0), (0.0, 0.0)), ((9.5, 1.0), (0.1, -0.1)), ((0.5, 9.5), (-0.2, 0.0))]
    run = simulate(make_scenario(far), steps=60)
    for out, nominal in zip(run.outputs, run.nominals):
        assert out.command == nominal
        assert not out.intervened
        assert out.feasible
        assert out.status == "nominal_safe"
        assert out.qp_ms == 0.0
    assert min(run.true_h) > 1.0


def test_no_obstacles():
    run = simulate(make_scenario([]), steps=20)
    for out, nominal in zip(run.outputs, run.nominals):
        assert out.command == nominal and not out.intervened
        assert out.status == "no_obstacles" and out.min_barrier == math.inf


def test_inadmissible_nominal_is_clipped_even_without_obstacles():
    scenario = make_scenario([])
    obs = Observation(0, 0.0, Pose(*START), 400.0, Command(0.0, 0.0, RATE_MBPS), ())
    out = CbfFilter(scenario).make_step(obs, Command(2.0, -3.0, RATE_MBPS))
    assert out.command.v_mps == pytest.approx(0.1)
    assert out.command.omega_radps == pytest.approx(-0.3)
    assert out.command.rate_Mbps == RATE_MBPS and out.intervened


# ----------------------------------------------------------------------------- bounds

def test_input_bounds_and_rate_limits_hold_on_every_command():
    """Random states, obstacles and (often inadmissible) nominal commands; the closed loops
    of test_noisy_obstacles_stay_outside check the same on every command they give."""
    rng = np.random.default_rng(7)
    scenario = make_scenario([((0.0, 0.0), (0.0, 0.0))])
    filt = CbfFilter(scenario)
    n_filtered = 0
    for k in range(300):
        robot = scenario.robot
        previous = Command(rng.uniform(robot.v_min_mps, robot.v_max_mps),
                           rng.uniform(-robot.omega_max_radps, robot.omega_max_radps), RATE_MBPS)
        obstacles = tuple(Obstacle(i, *rng.uniform(-1.5, 1.5, 2), *rng.uniform(-0.6, 0.6, 2), 0.25)
                          for i in range(rng.integers(1, 4)))
        obs = Observation(k, 0.0, Pose(0.0, 0.0, rng.uniform(-math.pi, math.pi)), 400.0,
                          previous, obstacles)
        nominal = Command(rng.uniform(-1.0, 2.0), rng.uniform(-1.0, 1.0), RATE_MBPS)
        out = filt.make_step(obs, nominal)
        assert_admissible(scenario, out.command, previous)
        assert out.command.rate_Mbps == RATE_MBPS
        n_filtered += out.intervened
    assert n_filtered > 100


def test_one_step_guard_holds_exactly_whenever_the_qp_is_feasible():
    """Condition (2): after any feasible step, with the obstacles on their constant-velocity
    prediction, h_{k+1} >= min(0, h_k) for the true r_safe (random states)."""
    rng = np.random.default_rng(11)
    scenario = make_scenario([((0.0, 0.0), (0.0, 0.0))])
    filt, dt, n_checked = CbfFilter(scenario), scenario.dt_s, 0
    for k in range(300):
        previous = Command(rng.uniform(-0.5, 1.5), rng.uniform(-0.5, 0.5), RATE_MBPS)
        theta = rng.uniform(-math.pi, math.pi)
        obstacles = tuple(Obstacle(i, *rng.uniform(-1.2, 1.2, 2), *rng.uniform(-0.6, 0.6, 2), 0.25)
                          for i in range(rng.integers(1, 3)))
        obs = Observation(k, 0.0, Pose(0.0, 0.0, theta), 400.0, previous, obstacles)
        out = filt.make_step(obs, Command(1.5, 0.0, RATE_MBPS))
        if not out.feasible:
            continue
        x, y = out.command.v_mps * math.cos(theta) * dt, out.command.v_mps * math.sin(theta) * dt
        for o in obstacles:
            h_now = o.x_m ** 2 + o.y_m ** 2 - R_SAFE ** 2
            h_next = ((x - o.x_m - o.vx_mps * dt) ** 2 + (y - o.y_m - o.vy_mps * dt) ** 2
                      - R_SAFE ** 2)
            assert h_next >= min(0.0, h_now) - 1e-7
            n_checked += 1
    assert n_checked > 100


# ----------------------------------------------------------------------------- bypass

def test_disabled_filter_passes_the_nominal_through():
    scenario = make_scenario([((1.5, 5.0), (-0.5, 0.0))], enabled=False)
    obs = Observation(0, 0.0, Pose(*START), 400.0, Command(1.0, 0.0, RATE_MBPS),
                      (Obstacle(0, 1.5, 5.0, -0.5, 0.0, 0.25),))
    nominal = Command(3.0, 0.9, RATE_MBPS)      # inadmissible, still passed through
    out = CbfFilter(scenario).make_step(obs, nominal)
    assert out.command == nominal
    assert not out.intervened and out.feasible
    assert out.status == "bypassed"
    assert out.min_barrier == pytest.approx(0.5 ** 2 - R_SAFE ** 2)


# ----------------------------------------------------------------------------- infeasible

@pytest.mark.parametrize("case", ["inside_heading_in", "at_centre", "boxed_in"])
def test_infeasible_case_brakes_within_limits(case):
    robot_pose = Pose(1.0, 5.0, 0.0)
    if case == "inside_heading_in":        # inside the disc, driving at its centre
        previous = Command(1.5, 0.0, RATE_MBPS)
        obstacles = (Obstacle(0, 1.2, 5.0, 0.0, 0.0, 0.25),)
    elif case == "at_centre":              # degenerate geometry: d = 0
        previous = Command(0.5, 0.2, RATE_MBPS)
        obstacles = (Obstacle(0, 1.0, 5.0, 0.3, 0.0, 0.25),)
    else:                                  # obstacles closing in from ahead and behind
        previous = Command(1.0, 0.0, RATE_MBPS)
        obstacles = (Obstacle(0, 1.45, 5.0, -0.5, 0.0, 0.25),
                     Obstacle(1, 0.55, 5.0, 0.5, 0.0, 0.25))
    scenario = make_scenario([((o.x_m, o.y_m), (o.vx_mps, o.vy_mps)) for o in obstacles])
    obs = Observation(0, 0.0, robot_pose, 400.0, previous, obstacles)
    nominal = Command(1.5, 0.0, RATE_MBPS)
    out = CbfFilter(scenario).make_step(obs, nominal)
    assert not out.feasible
    assert out.intervened
    assert_admissible(scenario, out.command, previous)
    assert out.command.rate_Mbps == RATE_MBPS
    dv_max = scenario.robot.accel_max_mps2 * scenario.dt_s
    if case == "inside_heading_in":
        # full brake: the fastest admissible deceleration
        assert out.command.v_mps == pytest.approx(previous.v_mps - dv_max, abs=1e-6)
    # ranking (4): the chosen command's predicted intrusion into the true disc over the
    # horizon is no deeper than that of a full brake and that of the (clipped) nominal
    filt = CbfFilter(scenario)
    alternatives = np.array([[previous.v_mps - dv_max, previous.omega_radps],
                             [min(nominal.v_mps, previous.v_mps + dv_max), 0.0],
                             [out.command.v_mps, out.command.omega_radps]])
    _, _, clearance = filt.rollout(obs, alternatives[:, 0], alternatives[:, 1],
                                   with_clearance=True)
    intrusion = np.minimum(clearance.min(axis=2), 0.0).max(axis=1)
    assert intrusion[2] >= intrusion[:2].max() - 1e-3
    assert math.isfinite(out.min_barrier) and out.min_barrier < 0.1


def test_infeasible_fallback_keeps_reversing_from_a_chasing_obstacle():
    """Reversing at v_min from an obstacle that closes in faster: no admissible input is
    safe, and braking towards 0 would be the worst choice; the least-violating input keeps
    reversing as fast as allowed."""
    obstacle = Obstacle(0, 5.5, 5.0, -0.8, 0.0, 0.25)
    scenario = make_scenario([((5.5, 5.0), (-0.8, 0.0))])
    previous = Command(-0.5, 0.0, RATE_MBPS)
    obs = Observation(0, 0.0, Pose(5.0, 5.0, 0.0), 400.0, previous, (obstacle,))
    nominal = nominal_command(obs.pose, previous, scenario)
    out = CbfFilter(scenario).make_step(obs, nominal)
    assert not out.feasible and out.intervened
    # within one cell of the candidate grid (0.2 m/s / (GRID_POINTS - 1)) of v_min
    assert out.command.v_mps <= scenario.robot.v_min_mps + 0.2 / (GRID_POINTS - 1) + 1e-9
    assert_admissible(scenario, out.command, previous)


def test_non_finite_input_does_not_raise():
    scenario = make_scenario([((2.0, 5.0), (0.0, 0.0))])
    previous = Command(0.5, 0.0, RATE_MBPS)
    obs = Observation(0, 0.0, Pose(1.0, 5.0, 0.0), 400.0, previous,
                      (Obstacle(0, float("nan"), 5.0, 0.0, 0.0, 0.25),))
    out = CbfFilter(scenario).make_step(obs, Command(1.0, 0.0, RATE_MBPS))
    assert not out.feasible and out.status == "invalid_input"
    assert_admissible(scenario, out.command, previous)
    assert out.command.v_mps == pytest.approx(0.4)


# ----------------------------------------------------------------------------- noise, paper

NOISY_ENCOUNTERS = {
    # walking speed (the paper's people: 0.2-0.3 m/s), head-on and crossing
    "walkers": [((7.0, 5.05), (-0.3, 0.0)), ((5.0, 3.7), (0.0, 0.3)), ((7.5, 7.0), (0.0, -0.3))],
    # a standing person on the path: the robot stops in front of it while the noise makes
    # it drift about (0.05 m of margin was not enough here, 0.1 m is)
    "standing": [((6.0, 5.0), (0.0, 0.0)), ((7.5, 7.0), (0.0, -0.3))],
}


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
@pytest.mark.parametrize("encounter", sorted(NOISY_ENCOUNTERS))
def test_noisy_obstacles_stay_outside(encounter, seed):
    """Process noise on the obstacle positions (0.01 m per step, the scenario default) is
    not in the filter's prediction: the margin must absorb it."""
    scenario = make_scenario(NOISY_ENCOUNTERS[encounter])
    run = simulate(scenario, steps=250, noise_std_m=0.01, seed=seed)
    assert min(run.true_h) >= 0.0
    assert any(out.intervened for out in run.outputs)
    for out, previous in zip(run.outputs, run.previous):   # input bounds and rate limits
        assert_admissible(scenario, out.command, previous)


@pytest.mark.parametrize("name", ["scenario1", "scenario2"])
def test_paper_scenarios_with_a_straight_nominal(name, request):
    """The paper's people walk across the straight crossing; a nominal that ignores them
    is kept outside every disc by the filter, and the robot still reaches the goal."""
    scenario = request.getfixturevalue(name)
    run = simulate(scenario, steps=scenario.max_steps, v0=0.0, noise_std_m=0.01, seed=1)
    assert min(run.true_h) >= 0.0
    assert run.reached_goal


def test_closed_loop_fallback_does_not_ratchet_into_a_disc():
    """Scenario 2's earlier layout at psi = 1000 Mbps, seed 20, proposed method, in process:
    the planner reverses toward a person walking up behind the robot, with another ahead,
    and no command keeps a way out for ~20 steps (infeasible). Ranked by the worst step of
    (3), the fallback went a little deeper every step (7 steps inside r_safe, 0.292 m);
    ranked by (4) it keeps out of the true disc."""
    from orchestrator.inprocess import run_inprocess
    from orchestrator.scenario import load_scenario
    scenario, _ = load_scenario(helpers.SCENARIOS / "scenario2_spread.toml",
                                [("buffer.psi_Mbps", 1000.0), ("seed", 20)])
    summary = run_inprocess(scenario).summary
    assert summary["cbf_infeasible"] >= 10          # the case is still the hard one
    assert summary["collisions"] == 0
    assert summary["min_clearance_m"] >= scenario.safety.r_safe_m
    assert summary["reached_goal"]


# ----------------------------------------------------------------------------- determinism

def test_outputs_are_bit_identical_for_identical_inputs():
    scenario = make_scenario([HEAD_ON_OFFSET, CROSSING_FROM_LEFT])
    first = simulate(scenario, steps=120, noise_std_m=0.01, seed=9)
    second = simulate(scenario, steps=120, noise_std_m=0.01, seed=9)
    strip = [(o.command, o.intervened, o.min_barrier, o.status, o.feasible)
             for o in first.outputs]
    assert strip == [(o.command, o.intervened, o.min_barrier, o.status, o.feasible)
                     for o in second.outputs]
    assert sum(o.qp_ms > 0 for o in first.outputs) > 5


def test_obstacles_that_cannot_come_near_are_left_out_and_change_nothing(monkeypatch):
    """The rollout leaves out the people no candidate can reach within the horizon
    (CbfFilter.can_come_near); on random crowded states, with every kind of outcome, the
    filter's output is the one it gives with every person kept."""
    rng = np.random.default_rng(7)
    scenario = make_scenario()
    pruned = CbfFilter(scenario)
    full = CbfFilter(scenario)
    monkeypatch.setattr(full, "can_come_near", lambda obs: np.ones(len(obs.obstacles), bool))
    robot = scenario.robot
    statuses, left_out = set(), 0
    for case in range(150):
        pose = Pose(rng.uniform(1, 9), rng.uniform(1, 9), rng.uniform(-math.pi, math.pi))
        last = Command(rng.uniform(0.0, robot.v_max_mps), rng.uniform(-0.5, 0.5), RATE_MBPS)
        people = []
        for i in range(30):
            # half of them around the robot, the rest anywhere on the site
            centre = (pose.x_m, pose.y_m) if i % 2 == 0 else (5.0, 5.0)
            spread = 1.5 if i % 2 == 0 else 6.0
            x, y = np.asarray(centre) + rng.uniform(-spread, spread, 2)
            heading, speed = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 0.8)
            people.append(Obstacle(i, float(x), float(y), speed * math.cos(heading),
                                   speed * math.sin(heading), 0.25))
        obs = Observation(step=case, t_s=0.1 * case, pose=pose, buffer_Mb=0.0, last_command=last,
                          obstacles=tuple(people))
        nominal = Command(min(robot.v_max_mps, last.v_mps + 0.05), last.omega_radps, RATE_MBPS)
        a, b = pruned.make_step(obs, nominal), full.make_step(obs, nominal)
        assert (a.command, a.intervened, a.min_barrier, a.status, a.feasible) == \
            (b.command, b.intervened, b.min_barrier, b.status, b.feasible), case
        statuses.add(a.status)
        left_out += int((~pruned.can_come_near(obs)).sum())
    # The cases cover what the filter does, and the rule did leave people out.
    assert {"nominal_safe", "filtered"} <= statuses and statuses & {"infeasible", "recovering"}
    assert left_out > 150


def test_no_reachable_point_comes_near_a_left_out_obstacle():
    """The reach bound itself: for people left out, no rollout of any candidate and backup
    brings the gap below zero (checked on the rollout with every person kept)."""
    rng = np.random.default_rng(11)
    scenario = make_scenario()
    filt = CbfFilter(scenario)
    for case in range(40):
        pose = Pose(rng.uniform(2, 8), rng.uniform(2, 8), rng.uniform(-math.pi, math.pi))
        people = tuple(Obstacle(i, float(x), float(y), float(vx), float(vy), 0.25)
                       for i, (x, y, vx, vy) in enumerate(zip(rng.uniform(0, 10, 12), rng.uniform(0, 10, 12),
                                                              rng.uniform(-0.6, 0.6, 12),
                                                              rng.uniform(-0.6, 0.6, 12))))
        obs = Observation(step=0, t_s=0.0, pose=pose, buffer_Mb=0.0,
                          last_command=Command(0.8, 0.0, RATE_MBPS), obstacles=people)
        near = filt.can_come_near(obs)
        gv = np.linspace(scenario.robot.v_min_mps, scenario.robot.v_max_mps, 7)
        gw = np.linspace(-scenario.robot.omega_max_radps, scenario.robot.omega_max_radps, 7)
        cv, cw = np.repeat(gv, 7), np.tile(gw, 7)
        for i in np.flatnonzero(~near):
            alone = Observation(step=0, t_s=0.0, pose=pose, buffer_Mb=0.0,
                                last_command=obs.last_command, obstacles=(people[i],))
            full = CbfFilter(scenario)
            full.can_come_near = lambda o: np.ones(len(o.obstacles), bool)
            values, first = full.rollout(alone, cv, cw)
            assert (values > 0).all() and (first == full.horizon_steps).all(), (case, i)
