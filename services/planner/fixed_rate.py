"""`best_fixed_rate`: the cheapest plan of a search that a fixed-rate method could follow.

A reference policy beyond the paper: the rate is fixed at psi, as for both baselines, and
the motion is the cheapest of an explicit search with full knowledge of the obstacles'
nominal motion, so a reduction against it says what rate adaptation saves beyond moving
well. It is the best plan of its search, not a bound (the bound is the summary's
energy_floor_J, orchestrator/floor.py).

The plans searched: wait T_w at the start, then drive along the polyline start -> via ->
goal at cruise speed v_c, where the via point sits at the middle of the straight path,
offset d sideways. A coarse grid (``WAITS_S`` x ``OFFSETS_M`` x ``SPEEDS_MPS``) is simulated
at once with the world's unicycle and a pure-pursuit controller within the robot's input
and rate limits, then a fine grid around its best plan (``REFINE``); each plan costs its
motion energy (the paper's Pioneer model), its communication energy at R = psi in the
expected channel (the LOS state from the nominal obstacle positions, path loss, no fading)
and robot.idle_power_W x its arrival time. A plan is admissible if it reaches the goal by
planner.fixed_rate_arrival_cap_s (0: max_duration_s; the method's time knob), stays in the
workspace and keeps every nominal obstacle centre r_safe + safety.margin_m away.

Where the optimum lies: with no idle power, time is free and driving slower costs less
(the kinetic energy falls, the rolling friction of the path stays), so the cheapest plan is
the slowest that arrives by the cap. The grid's speeds reach down to 0.1 m/s, below what
arrives within any scenario's 60 s, so the edge the plan sits on is the arrival cap, not
the grid. With idle power the optimum moves inside the grid.

The cheapest admissible plan is followed in closed loop by the same controller (the safety
filter still acts on its commands); with none admissible the planner follows the straight
plan without waiting (status says so). Its status names the plan: wait, offset, speed,
expected arrival and energy.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from services.channel import physics
from services.settings import Scenario
from services.types import Command, Observation, PlannerOutput

WAITS_S = np.concatenate([np.arange(0.0, 9.99, 0.5), np.arange(10.0, 30.01, 1.0)])
OFFSETS_M = np.arange(-3.0, 3.01, 0.5)
SPEEDS_MPS = np.array([0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.5])
#: The fine grid around the coarse search's best plan: (half-width, step) of the wait [s],
#: the offset [m] and the speed [m/s] (one coarse step either side).
REFINE = ((0.5, 0.1), (0.5, 0.1), (0.1, 0.01))
LOOKAHEAD_M = 0.6          # pure pursuit: the carrot's distance along the path
HEADING_GAIN = 2.0         # omega wanted per rad of heading error (1/s)


@dataclass(frozen=True)
class Plans:
    """Candidate plans as arrays of equal length C."""
    wait_s: np.ndarray
    via_xy: np.ndarray          # (C, 2)
    speed_mps: np.ndarray


def _path_point(start, via, goal, s):
    """Point at arc length s (C,) along start -> via -> goal (clipped to the ends)."""
    l1 = np.hypot(*(via - start).T)
    l2 = np.hypot(*(goal - via).T)
    s = np.clip(s, 0.0, l1 + l2)
    on_first = s <= l1
    f1 = np.where(l1 > 0, s / np.where(l1 > 0, l1, 1.0), 0.0)[:, None]
    f2 = np.where(l2 > 0, (s - l1) / np.where(l2 > 0, l2, 1.0), 1.0)[:, None]
    return np.where(on_first[:, None], start + f1 * (via - start), via + f2 * (goal - via))


def _arc_length_of_closest(start, via, goal, p):
    """Arc length of the point of the polyline closest to p (C, 2)."""
    def project(a, b):
        ab = b - a
        ll = np.maximum((ab * ab).sum(axis=1), 1e-12)
        t = np.clip(((p - a) * ab).sum(axis=1) / ll, 0.0, 1.0)
        q = a + t[:, None] * ab
        return t * np.sqrt(ll), np.hypot(*(p - q).T)
    s1, d1 = project(start, via)
    s2, d2 = project(via, goal)
    return np.where(d1 <= d2, s1, np.hypot(*(via - start).T) + s2)


class _Controller:
    """Pure pursuit along the plan's polyline after its wait, within the robot's limits."""

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        rb = scenario.robot
        self.dt = scenario.dt_s
        self.goal = np.array(rb.goal, dtype=float)
        self.start = np.array(rb.start[:2], dtype=float)

    def command(self, plans: Plans, t_s: float, x, y, th, v, w):
        """(v, omega) for every plan at time t_s from its state (arrays of length C)."""
        rb, dt = self.sc.robot, self.dt
        p = np.column_stack([x, y])
        C = len(x)
        start, goal = np.broadcast_to(self.start, (C, 2)), np.broadcast_to(self.goal, (C, 2))
        s = _arc_length_of_closest(start, plans.via_xy, goal, p)
        carrot = _path_point(start, plans.via_xy, goal, s + LOOKAHEAD_M)
        to_goal = np.hypot(*(goal - p).T)
        error = np.arctan2(carrot[:, 1] - y, carrot[:, 0] - x) - th
        error = np.arctan2(np.sin(error), np.cos(error))
        v_want = plans.speed_mps * np.maximum(np.cos(error), 0.0)
        v_want = np.minimum(v_want, np.sqrt(2.0 * rb.accel_max_mps2 * to_goal))   # stop at the goal
        w_want = HEADING_GAIN * error
        waiting = t_s < plans.wait_s
        v_want = np.where(waiting, 0.0, v_want)
        w_want = np.where(waiting, 0.0, w_want)
        v_new = np.clip(v + np.clip(v_want - v, -rb.accel_max_mps2 * dt, rb.accel_max_mps2 * dt),
                        rb.v_min_mps, rb.v_max_mps)
        w_new = np.clip(w + np.clip(w_want - w, -rb.alpha_max_radps2 * dt, rb.alpha_max_radps2 * dt),
                        -rb.omega_max_radps, rb.omega_max_radps)
        return v_new, w_new


def arrival_cap_s(scenario: Scenario) -> float:
    """The latest arrival an admissible plan may have (planner.fixed_rate_arrival_cap_s)."""
    cap = scenario.planner.fixed_rate_arrival_cap_s
    return min(cap, scenario.max_duration_s) if cap > 0 else scenario.max_duration_s


def coarse_plans(scenario: Scenario) -> Plans:
    rb = scenario.robot
    mid = (np.array(rb.start[:2]) + np.array(rb.goal)) / 2.0
    path = np.array(rb.goal) - np.array(rb.start[:2])
    normal = np.array([-path[1], path[0]]) / max(np.hypot(*path), 1e-9)
    W, D, V = np.meshgrid(WAITS_S, OFFSETS_M, SPEEDS_MPS, indexing="ij")
    return Plans(wait_s=W.ravel(), via_xy=mid + D.ravel()[:, None] * normal, speed_mps=V.ravel())


def fine_plans(scenario: Scenario, around: Plans) -> Plans:
    """The REFINE grid around the one plan ``around`` (waits >= 0, speeds > 0)."""
    rb = scenario.robot
    mid = (np.array(rb.start[:2]) + np.array(rb.goal)) / 2.0
    path = np.array(rb.goal) - np.array(rb.start[:2])
    normal = np.array([-path[1], path[0]]) / max(np.hypot(*path), 1e-9)
    offset = float((around.via_xy[0] - mid) @ normal)
    axes = [np.round(centre + np.arange(-half, half + step / 2, step), 6)
            for centre, (half, step) in zip((around.wait_s[0], offset, around.speed_mps[0]), REFINE)]
    W, D, V = np.meshgrid(np.maximum(axes[0], 0.0), axes[1], np.maximum(axes[2], 0.05), indexing="ij")
    return Plans(wait_s=W.ravel(), via_xy=mid + D.ravel()[:, None] * normal, speed_mps=V.ravel())


def search(scenario: Scenario, plans: Plans | None = None, record: bool = False,
           prune: bool = True) -> tuple[Plans, dict]:
    """Simulate every candidate plan (default: the coarse grid) in the nominal world;
    returns the plans and, per plan, admissible, arrival step, motion, communication and
    idle energy (expected channel) and their total. ``prune``: a plan stops being
    simulated once it is not admissible (its arrival step is then -1); False simulates
    every plan to its arrival. ``record``: also the states (steps+1, C, 3) and the inputs
    (steps, C, 2) of every step simulated (for a few plans; implies prune=False)."""
    prune = prune and not record
    sc, rb, ch = scenario, scenario.robot, scenario.channel
    if plans is None:
        plans = coarse_plans(sc)
    C, dt = len(plans.wait_s), sc.dt_s
    ctrl = _Controller(sc)
    ox0 = np.array([o.position[0] for o in sc.obstacles], float)
    oy0 = np.array([o.position[1] for o in sc.obstacles], float)
    ovx = np.array([o.velocity[0] for o in sc.obstacles], float)
    ovy = np.array([o.velocity[1] for o in sc.obstacles], float)
    radius = np.array([o.radius_m for o in sc.obstacles], float)
    keep_out = sc.safety.r_safe_m + sc.safety.margin_m
    x_min, x_max, y_min, y_max = sc.workspace
    bs = sc.base_station.position
    psi = sc.buffer.psi_Mbps
    rolling = 2.0 * rb.friction_mu * rb.mass_kg * rb.gravity_mps2
    cap_steps = int(math.floor(arrival_cap_s(sc) / dt + 1e-9))
    # Per plan, over all C plans: what the search returns.
    motion, comm = np.zeros(C), np.zeros(C)
    arrived = np.full(C, -1)
    ok = np.ones(C, bool)
    # The plans still being simulated (``live``) and their state. A plan leaves when it
    # arrives or becomes inadmissible, and the arrays are compacted now and then: the
    # slow plans of a long cap are a small part of the grid.
    # A plan that cannot arrive by the cap even at its cruise speed all the way (the
    # controller never drives faster) is not admissible: not simulated.
    start, goal = np.array(rb.start[:2], float), np.array(rb.goal, float)
    length = np.hypot(*(plans.via_xy - start).T) + np.hypot(*(goal - plans.via_xy).T)
    reach = np.maximum(length - rb.goal_tolerance_m, 0.0)
    ok &= plans.wait_s + reach / np.maximum(plans.speed_mps, 1e-9) <= cap_steps * dt + 1e-9
    live = np.flatnonzero(ok) if prune else np.arange(C)
    x = np.full(C, rb.start[0], float)
    y = np.full(C, rb.start[1], float)
    th = np.full(C, rb.start[2], float)
    v, w, v_prev, w_prev = np.zeros(C), np.zeros(C), np.zeros(C), np.zeros(C)
    x, y, th, v, w, v_prev, w_prev = (a[live] for a in (x, y, th, v, w, v_prev, w_prev))
    sub = Plans(wait_s=plans.wait_s[live], via_xy=plans.via_xy[live], speed_mps=plans.speed_mps[live])
    states, inputs = [np.column_stack([x, y, th])], []
    # States 0..last are tested for arrival (a run of max_steps applied steps ends at its
    # state max_steps); a recording simulates the inputs of steps 0..max_steps-1.
    last = sc.max_steps - 1 if record else min(sc.max_steps, cap_steps)
    for k in range(last + 1):
        if not record and k % 10 == 0:
            keep = (ok[live] if prune else True) & (arrived[live] < 0)
            if not keep.any():
                break
            if keep.sum() < 0.8 * len(live):
                live, x, y, th, v, w, v_prev, w_prev = (a[keep] for a in (live, x, y, th, v, w, v_prev, w_prev))
                sub = Plans(wait_s=plans.wait_s[live], via_xy=plans.via_xy[live],
                            speed_mps=plans.speed_mps[live])
        active = arrived[live] < 0
        t = k * dt
        ox, oy = ox0 + ovx * t, oy0 + ovy * t
        # the state of step k: its link, its clearance, its goal test
        if len(ox):
            clearance = np.hypot(x[:, None] - ox[None, :], y[:, None] - oy[None, :]).min(axis=1)
            ok[live] &= ~active | (clearance >= keep_out)
            los = ~physics.blocked_array(x, y, bs, ox, oy, radius)
        else:
            los = np.ones(len(live), bool)
        ok[live] &= ~active | ((x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max))
        done_now = active & (np.hypot(x - rb.goal[0], y - rb.goal[1]) <= rb.goal_tolerance_m)
        arrived[live[done_now]] = k
        active &= ~done_now
        # The channel over arrays of plans (services/channel/physics.py): its scalar
        # functions would take ~1 s more per search.
        gain = physics.path_gain_dB_array(np.hypot(x - bs[0], y - bs[1]), los, ch)
        comm[live] += np.where(active, physics.required_power_W_array(psi, gain - ch.noise_dBm, ch)
                               * dt, 0.0)
        v, w = ctrl.command(sub, t, x, y, th, v, w)
        a, beta = (v - v_prev) / dt, (w - w_prev) / dt
        power = (rb.mass_kg * np.maximum(v * a, 0.0) + rb.inertia_kgm2 * np.maximum(w * beta, 0.0)
                 + rolling * np.maximum(np.abs(v), np.abs(rb.half_axle_m * w)))
        motion[live] += np.where(active, power * dt, 0.0)
        v_prev, w_prev = np.where(active, v, v_prev), np.where(active, w, w_prev)
        if record:   # a recorded plan keeps moving after its arrival, as the run would
            inputs.append(np.column_stack([v, w]))
            x, y, th = x + v * np.cos(th) * dt, y + v * np.sin(th) * dt, th + w * dt
            states.append(np.column_stack([x, y, th]))
            continue
        x = np.where(active, x + v * np.cos(th) * dt, x)
        y = np.where(active, y + v * np.sin(th) * dt, y)
        th = np.where(active, th + w * dt, th)
    ok &= (arrived >= 0) & (arrived <= cap_steps)
    idle = np.where(arrived >= 0, arrived * dt * rb.idle_power_W, 0.0)
    result = {"admissible": ok, "arrival_step": arrived, "motion_J": motion, "comm_J": comm,
              "idle_J": idle, "total_J": motion + comm + idle}
    if record:
        result["states"], result["inputs"] = np.array(states), np.array(inputs)
    return plans, result


def _cheapest(plans: Plans, result: dict) -> int:
    """The cheapest admissible plan; ties go to the earlier arrival (-1: none admissible)."""
    order = np.lexsort((result["arrival_step"], np.where(result["admissible"], result["total_J"], np.inf)))
    return int(order[0]) if result["admissible"][order[0]] else -1


def _one(plans: Plans, i: int) -> Plans:
    return Plans(wait_s=plans.wait_s[i:i + 1], via_xy=plans.via_xy[i:i + 1],
                 speed_mps=plans.speed_mps[i:i + 1])


#: The fine grid is laid around this many of the coarse grid's cheapest plans: with idle
#: power the cost has several valleys (fast and early, or after a wait), a fine grid
#: around the coarse best alone can miss a deeper one nearby.
REFINE_AROUND = 4


def best_plan(scenario: Scenario) -> tuple[Plans | None, dict]:
    """The cheapest admissible plan of the coarse grid and of the fine grids around its
    REFINE_AROUND best (None if no plan is admissible), with what the search expects of it
    and how many plans were searched."""
    plans, result = search(scenario)
    candidates, admissible = len(plans.wait_s), int(result["admissible"].sum())
    cost = np.where(result["admissible"], result["total_J"], np.inf)
    seeds = [int(i) for i in np.argsort(cost, kind="stable")[:REFINE_AROUND] if np.isfinite(cost[i])]
    if not seeds:
        return None, {"candidates": candidates, "admissible": 0}
    best_plans, best_result, best = plans, result, _cheapest(plans, result)
    for i in seeds:
        fine, fine_result = search(scenario, fine_plans(scenario, _one(plans, i)))
        candidates += len(fine.wait_s)
        admissible += int(fine_result["admissible"].sum())
        j = _cheapest(fine, fine_result)
        if j >= 0 and fine_result["total_J"][j] < best_result["total_J"][best]:
            best_plans, best_result, best = fine, fine_result, j
    expected = {name: float(best_result[name][best]) for name in ("motion_J", "comm_J", "idle_J", "total_J")}
    expected["arrival_s"] = float(best_result["arrival_step"][best]) * scenario.dt_s
    return _one(best_plans, best), {**expected, "candidates": candidates, "admissible": admissible}


def trajectory(scenario: Scenario, plan: Plans, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The states z_0..z_steps ([x, y, theta]) and inputs u_0..u_{steps-1} ([v, omega]) of
    one plan as the search simulates it, continued past its arrival."""
    short = scenario.replace(max_duration_s=steps * scenario.dt_s)
    _, result = search(short, plan, record=True)
    return result["states"][:, 0, :], result["inputs"][:, 0, :]


class FixedRatePlanner:
    """``make_step(obs) -> PlannerOutput``, like NmpcPlanner, for planner.method =
    'best_fixed_rate' (module docstring)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        started = time.perf_counter()
        plan, expected = best_plan(scenario)
        self.found = plan is not None
        if self.found:
            self.plan = plan
        else:   # nothing admissible: the straight plan without waiting, at the reference speed
            mid = (np.array(scenario.robot.start[:2]) + np.array(scenario.robot.goal)) / 2.0
            self.plan = Plans(wait_s=np.zeros(1), via_xy=mid[None, :],
                              speed_mps=np.array([scenario.planner.reference_speed_mps]))
            _, result = search(scenario, self.plan)   # what the search expects of it
            expected.update({name: float(result[name][0]) for name in
                             ("motion_J", "comm_J", "idle_J", "total_J")})
            expected["arrival_s"] = float(result["arrival_step"][0]) * scenario.dt_s
        self.expected = {**expected, "search_ms": (time.perf_counter() - started) * 1e3}
        self._ctrl = _Controller(scenario)
        self._reported_search = False

    def describe(self) -> str:
        """The chosen plan in a few words (the status of every step)."""
        sc, e = self.scenario, self.expected
        mid = (np.array(sc.robot.start[:2]) + np.array(sc.robot.goal)) / 2.0
        path = np.array(sc.robot.goal) - np.array(sc.robot.start[:2])
        normal = np.array([-path[1], path[0]]) / max(np.hypot(*path), 1e-9)
        offset = float((self.plan.via_xy[0] - mid) @ normal)
        return (f"wait={self.plan.wait_s[0]:.1f}s:offset={offset:+.2f}m:speed="
                f"{self.plan.speed_mps[0]:.2f}mps:arrival={e['arrival_s']:.1f}s:"
                f"expected={e['total_J']:.2f}J:searched={e['candidates']}")

    def make_step(self, obs: Observation) -> PlannerOutput:
        started = time.perf_counter()
        sc, dt, N = self.scenario, self.scenario.dt_s, self.scenario.planner.horizon
        psi = sc.buffer.psi_Mbps
        x, y, th = (np.array([obs.pose.x_m]), np.array([obs.pose.y_m]),
                    np.array([obs.pose.theta_rad]))
        v, w = np.array([obs.last_command.v_mps]), np.array([obs.last_command.omega_radps])
        xs, ys, vs, ws = [float(x[0])], [float(y[0])], [], []
        for j in range(N):   # the plan: the controller rolled out over the horizon
            v, w = self._ctrl.command(self.plan, obs.t_s + j * dt, x, y, th, v, w)
            vs.append(float(v[0]))
            ws.append(float(w[0]))
            x, y, th = x + v * np.cos(th) * dt, y + v * np.sin(th) * dt, th + w * dt
            xs.append(float(x[0]))
            ys.append(float(y[0]))
        status = (f"best_fixed_rate:{self.describe()}" if self.found
                  else "best_fixed_rate:none_admissible:straight")
        first, self._reported_search = not self._reported_search, True
        return PlannerOutput(
            command=Command(vs[0], ws[0], psi),
            plan_xy=tuple(zip(xs, ys)),
            plan_buffer_Mb=tuple([float(obs.buffer_Mb)] * (N + 1)),
            plan_rate_Mbps=tuple([psi] * N), plan_v_mps=tuple(vs), plan_omega_radps=tuple(ws),
            # The first step's time includes the search before the run (said once).
            solve_ms=(time.perf_counter() - started) * 1e3
            + (self.expected["search_ms"] if first else 0.0),
            iterations=0, status=status,
            success=True)
