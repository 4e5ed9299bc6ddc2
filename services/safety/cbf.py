"""CBF-QP safety filter (paper Sec. IV-C): the pure core (no bus, no serialisation).

Equations first, in the paper's symbols.

Model (decision, docs/model.md "Safety filter"). For the kinematic unicycle with inputs
(v, omega) the barrier h has relative degree 1 in v and omega never appears, so the
paper's second-order form h_2 = L_f h + alpha_1(h) needs a model whose inputs are
accelerations. We use the unicycle extended with its speed as a state,

    z = [x, y, theta, v],   u = [a, omega],   dz/dt = f(z) + g(z) u,
    f(z) = [v cos(theta), v sin(theta), 0, 0],   g(z) u = [0, 0, omega, a],

and each obstacle o moves with its measured (nominal) velocity v^o held constant
(constant-velocity prediction, d p^o/dt = v^o, d^2 p^o/dt^2 = 0). With
d = p - p^o, e = [cos(theta), sin(theta)], e_perp = [-sin(theta), cos(theta)]:

    h     = |d|^2 - r^2                                   (r = r_safe + margin, below)
    dh    = 2 d . (v e - v^o)                             (= L_f h, time derivative included)
    ddh   = 2 |v e - v^o|^2 + 2 (d . e) a + 2 v (d . e_perp) omega
    h_2   = dh + alpha_1 h                                (alpha_i(s) = alpha_i s, linear)
    HOCBF:  dh_2 + alpha_2 h_2 >= 0, i.e.
            ddh + (alpha_1 + alpha_2) dh + alpha_1 alpha_2 h >= 0,            (1)

which is affine in u = [a, omega]. Here v is the speed state, the command applied in the
previous step (v_prev), and the command sent is v = v_prev + a dt. Steering enters through
2 v (d . e_perp) omega, so the filter can turn around an obstacle instead of only braking.
With the obstacle advanced by v^o dt, w = d - v^o dt and v = v_prev + a dt, the one-step
discrete guard (linear in a, an inner approximation of the exact sampled condition) is

    |w|^2 + 2 v dt (w . e) - r_safe^2  >=  min(0, h_k).                                (2)

Predictive condition (decision; this is what decides). (1)-(2) look one instant ahead:
they brake early for distant obstacles, and with the robot nearly at rest (v ~ 0: the
omega term of (1) vanishes) obstacles converging on it can make them infeasible for many
steps (observed in closed loop: benchmarks/NOTES.md "Safety filter"). The filter
therefore asks whether a collision is actually possible within a short horizon
T = horizon_s (H = T/dt steps), on the exact sampled dynamics of the world
(p_{k+1} = p_k + v_k dt e(theta_k), theta_{k+1} = theta_k + omega_k dt) with
constant-velocity obstacles p^o_{k+j} = p^o_k + j dt v^o. A first command
u_0 = (v_0, omega_0) is safe if, after it, one of the backup manoeuvres b in B keeps every
predicted gap to the inflated disc r = r_safe + margin_m non-negative:

    g_o(j) = |p_{k+j} - p^o_{k+j}| - r - tau_o (1 - kappa dt)^j,   tau_o = min(0, g_o(0)),
    J(u_0) = max_{b in B} min_{j = 1..H} min_o g_o(j)  >=  0,                        (3)

B = {v -> v_target, omega -> omega_target at the acceleration limits}, v_target in
{v_min, 0, v_max/3, v_max}, omega_target in {-omega_max, 0, omega_max} (brake, reverse,
spin, turn-and-go escape arcs both ways), plus "hold u_0"; 13 manoeuvres, so escape
directions (turning away, reversing, driving on) are all considered. tau_o only matters
inside the inflated ring (obstacle noise pushed the robot there): the allowed depth must then
shrink at kappa = RECOVERY_RATE (1 /s) from the first step, so the robot backs off instead of
letting a random-walking obstacle creep into it.

Step (one per control period):

  * nominal admissible and J(u_nom) >= 0: returned bit-exact, status "nominal_safe", no
    optimisation (qp_ms = 0). The filter binds only when the nominal would leave no way out
    within T.
  * otherwise candidates u_0 in the admissible box: the clipped nominal, the HOCBF-QP's answer

        min_u  w_a (a - a_nom)^2 + w_omega (omega - omega_nom)^2   s.t. (1), (2), u admissible

    (if it is feasible), the first step of every backup from the previous command (this keeps
    the previous step's safe plan available), and a GRID_POINTS^2 grid over the box. Among
    the safe ones (3) the one with the least cost w_a (a - a_nom)^2 + w_omega (omega -
    omega_nom)^2 (a = (v - v_prev)/dt), then the closest safe point on the segment from the
    clipped nominal to it (SEGMENT_POINTS points). Status "filtered".
  * no safe candidate (infeasible, feasible = False, status "infeasible"): the candidate
    ranked lexicographically by                                                      (4)
      1. the least intrusion into a true disc, D(u_0) = max_b min(0, min_{j,o}
         |p_{k+j} - p^o_{k+j}| - r_safe), rounded to 1 mm (0 if a backup keeps out of
         every true disc: the margin and tau_o left out),
      2. the least total predicted penetration of (3) over the horizon,
         P(u_0) = max_b sum_{j=1..H} min(0, min_o g_o(j)), rounded to 1 mm,
      3. the latest first violation max_b min{j : min_o g_o(j) < 0} (time to collision),
      4. the cost
    (each of D, P and the first violation with its own best backup; input limits kept).
    D first: a collision is a collision, however briefly, so driving on through a disc
    (a short total) never beats braking in front of it. P, the total, and not the worst
    step of (3) (J, the maximin, which ranked first until 2026-12-21): J ranks a plan
    that stays inside for longer no worse than one that backs off sooner, as long as its
    worst step is no deeper. In closed loop the promised recovery was postponed step
    after step, and with tau_o taken anew from each step's depth the robot ratcheted into
    a person's disc (scenario2_spread, psi = 1000 Mbps, seed 20: 7 collision steps with J,
    none now; benchmarks/NOTES.md "Safety filter"). P counts every step a plan stays
    inside, so a postponed recovery costs.
    The penetration comes before the first violation because braking to postpone contact
    by a step (ranking by the first violation) can brake the robot into a closing gap that
    the planner is escaping (tried and dropped: benchmarks/NOTES.md "Safety filter").
    Typical outcomes: swerving at speed from a fast head-on obstacle, reversing from one
    that chases the robot, braking when inside a disc and heading in.
  * already inside a true disc (h < 0) with a safe (recovering) candidate: that candidate,
    feasible = False, status "recovering".

Every command lies in the input box v_min <= v <= v_max, |v - v_prev| <= a_max dt,
|omega| <= omega_max, |omega - omega_prev| <= alpha_max dt. Non-finite inputs (NaN pose,
obstacle or command) skip everything: v and omega toward 0 within the limits, status
"invalid_input". The filter never raises on the values it is given.

One-step guarantee: for any feasible step, j = 1 of (3) gives |p_{k+1} - p^o_{k+1}| >= r >
r_safe, or (inside the ring) not deeper than now: h_{k+1} >= min(0, h_k) with the true
r_safe whenever the obstacles follow their prediction, as (2) did.

Gains (decision, defaults in SafetySettings): horizon_s = 3 s (the head-on closing speed of
the scenarios, ~1.8 m/s, times T covers the braking distance and an escape arc), margin_m =
0.1 m (obstacle position noise 0.01 m per step; the rollout itself has no sampling error),
alpha_1 = 1 /s, alpha_2 = 2 /s for the HOCBF candidate (1)-(2).

Known limitation. Constant-velocity prediction: an obstacle that turns is only seen when it
does. An obstacle coming head-on faster than |v_min| (0.5 m/s) from within ~3.5 m cannot be
escaped (turning takes pi/(2 omega_max) ~ 3 s); the filter then brakes (4). Going around
obstacles is the planner's job; the filter keeps a way out.

Statuses: "bypassed" (safety.enabled = false: the nominal is returned untouched),
"no_obstacles", "nominal_safe", "filtered", "infeasible", "recovering", "invalid_input".
qp_ms is the wall-clock time of the candidate search (QP and rollouts), 0 for the nominal.

Outputs are bit-identical for identical inputs (qp_ms excepted): no randomness, fixed
problem structure, a single-threaded solver with a fixed factorisation.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import clarabel
import numpy as np
from scipy import sparse

from services.settings import Scenario
from services.types import Command, Observation, Obstacle

# A command that differs from the nominal by less than this (in m/s and rad/s) counts as
# the nominal: the interior-point solution of an inactive QP is only accurate to ~1e-9.
INTERVENTION_TOLERANCE = 1e-6

# Statuses of Clarabel whose solution we accept (the filter clips it into the input box
# afterwards, so a few 1e-9 of solver tolerance cannot break a bound).
_ACCEPTED_STATUSES = ("Solved", "AlmostSolved")

# Candidate first commands: a GRID_POINTS x GRID_POINTS grid over the admissible box, and
# SEGMENT_POINTS points on the segment from the nominal to the best safe candidate.
GRID_POINTS = 9
SEGMENT_POINTS = 16

# Inside the inflated disc (obstacle noise pushed it there) the predicted depth must shrink
# by this fraction per second, or noise would walk a standing obstacle into a waiting robot.
RECOVERY_RATE = 1.0
#: Kept in the rollout within this much of the reach bound of can_come_near (rounding).
PRUNE_SLACK_M = 1e-6


def _toward(value: float, target: float, max_step: float) -> float:
    return value + max(-max_step, min(max_step, target - value))


@dataclass(frozen=True)
class SafetyOutput:
    command: Command      # filtered (v_mps, omega_radps); rate_Mbps passes through unchanged
    intervened: bool      # True when the command differs from the nominal beyond a tolerance
    min_barrier: float    # min over obstacles of h = |p - p_o|^2 - r_safe^2 (m^2); +inf if none
    qp_ms: float          # wall-clock time of the candidate search, QP included (0: nominal kept)
    status: str           # solver status, or "bypassed", "no_obstacles", "nominal_safe", ...
    feasible: bool        # False: no safe candidate (ranked fallback (4)), or already inside


@dataclass(frozen=True)
class InputBox:
    """Admissible commands for this step: bounds intersected with the rate limits."""
    v_lo: float
    v_hi: float
    omega_lo: float
    omega_hi: float

    def contains(self, v: float, omega: float) -> bool:
        return self.v_lo <= v <= self.v_hi and self.omega_lo <= omega <= self.omega_hi

    def clip(self, v: float, omega: float) -> tuple[float, float]:
        return min(max(v, self.v_lo), self.v_hi), min(max(omega, self.omega_lo), self.omega_hi)


def _interval(bound_lo: float, bound_hi: float, prev: float, step: float) -> tuple[float, float]:
    """[bound_lo, bound_hi] intersected with [prev - step, prev + step].

    If the previous input lies so far outside the bounds that the two do not meet (only
    with inconsistent inputs), the hard bound wins: the single admissible value is the
    bound nearest to the previous input.
    """
    lo, hi = max(bound_lo, prev - step), min(bound_hi, prev + step)
    if lo > hi:
        nearest = min(max(prev, bound_lo), bound_hi)
        return nearest, nearest
    return lo, hi


def input_box(scenario: Scenario, last: Command) -> InputBox:
    robot, dt = scenario.robot, scenario.dt_s
    v_prev = last.v_mps if math.isfinite(last.v_mps) else 0.0
    omega_prev = last.omega_radps if math.isfinite(last.omega_radps) else 0.0
    v_lo, v_hi = _interval(robot.v_min_mps, robot.v_max_mps, v_prev, robot.accel_max_mps2 * dt)
    omega_lo, omega_hi = _interval(-robot.omega_max_radps, robot.omega_max_radps, omega_prev,
                                   robot.alpha_max_radps2 * dt)
    return InputBox(v_lo, v_hi, omega_lo, omega_hi)


def barrier(x: float, y: float, obstacle: Obstacle, radius_m: float) -> float:
    """h = |p - p^o|^2 - r^2."""
    dx, dy = x - obstacle.x_m, y - obstacle.y_m
    return dx * dx + dy * dy - radius_m * radius_m


@dataclass(frozen=True)
class Conditions:
    """The CBF conditions as G u + c >= 0 in u = [a, omega]: rows of (1), then rows of (2)."""
    G: np.ndarray   # (2 n_obstacles, 2); the omega column of the rows of (2) is zero
    c: np.ndarray   # (2 n_obstacles,)


class CbfFilter:
    """Minimally modifies the planner's command so that the robot stays out of every
    obstacle's safety disc (module docstring for the equations)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        safety = scenario.safety
        self.dt = scenario.dt_s
        self.r_safe = safety.r_safe_m
        self.r_cbf = safety.r_safe_m + safety.margin_m
        self.alpha1 = safety.alpha1
        self.alpha2 = safety.alpha2
        self.weights = np.array([safety.accel_weight, safety.omega_weight])
        self.r_horizon = safety.r_safe_m + safety.margin_m
        self.horizon_steps = max(1, int(round(safety.horizon_s / self.dt)))
        robot = scenario.robot
        speeds = (robot.v_min_mps, 0.0, robot.v_max_mps / 3.0, robot.v_max_mps)
        turns = (-robot.omega_max_radps, 0.0, robot.omega_max_radps)
        self._backup_v = np.array([s for s in speeds for _ in turns])
        self._backup_w = np.array([t for _ in speeds for t in turns])
        self._n_backups = len(self._backup_v) + 1          # the last one holds the command
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        # One thread and a fixed factorisation: bit-identical results run after run.
        settings.max_threads = 1
        settings.direct_solve_method = "qdldl"
        self._solver_settings = settings

    # ------------------------------------------------------------------ conditions
    def conditions(self, obs: Observation) -> Conditions:
        """Rows of (1) and (2) for every obstacle, at the current state."""
        pose, dt = obs.pose, self.dt
        v = obs.last_command.v_mps
        cos_t, sin_t = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
        n = len(obs.obstacles)
        G, c = np.zeros((2 * n, 2)), np.zeros(2 * n)
        a1, a2 = self.alpha1, self.alpha2
        for i, o in enumerate(obs.obstacles):
            dx, dy = pose.x_m - o.x_m, pose.y_m - o.y_m
            d_along = dx * cos_t + dy * sin_t          # d . e
            d_across = -dx * sin_t + dy * cos_t        # d . e_perp
            rel_vx, rel_vy = v * cos_t - o.vx_mps, v * sin_t - o.vy_mps
            h = dx * dx + dy * dy - self.r_cbf * self.r_cbf
            dh = 2.0 * (dx * rel_vx + dy * rel_vy)
            drift = 2.0 * (rel_vx * rel_vx + rel_vy * rel_vy)
            # (1): drift + 2 (d.e) a + 2 v (d.e_perp) omega + (a1 + a2) dh + a1 a2 h >= 0
            G[i] = (2.0 * d_along, 2.0 * v * d_across)
            c[i] = drift + (a1 + a2) * dh + a1 * a2 * h
            # (2): |w|^2 + 2 (v_prev + a dt) dt (w.e) - r_safe^2 - min(0, h_k) >= 0
            wx, wy = dx - o.vx_mps * dt, dy - o.vy_mps * dt
            w_along = wx * cos_t + wy * sin_t
            h_now = dx * dx + dy * dy - self.r_safe * self.r_safe
            G[n + i] = (2.0 * dt * dt * w_along, 0.0)
            c[n + i] = (wx * wx + wy * wy + 2.0 * v * dt * w_along - self.r_safe * self.r_safe
                        - min(0.0, h_now))
        return Conditions(G, c)

    # ------------------------------------------------------------------ rollouts
    def rollout(self, obs: Observation, cand_v: np.ndarray, cand_w: np.ndarray,
                with_clearance: bool = False):
        """Predicted barrier of every candidate first command followed by every backup.

        Returns (values, first_violation): values[c, b, t] = min over obstacles of
        s_o(t+1) - r_hor - tau_o, the signed gap (m) at step t+1 of candidate c followed by
        backup b (module docstring, (3)); first_violation[c, b] is the first t with a
        negative value, H if there is none. ``with_clearance``: also clearance[c, b, t] =
        min over obstacles of s_o(t+1) - r_safe, the predicted distance to the true disc
        (no margin, no tau), for the ranking (4).
        """
        dt, H = self.dt, self.horizon_steps
        robot = self.scenario.robot
        pose = obs.pose
        C = len(cand_v)
        near = self.can_come_near(obs)
        if not near.any():   # every gap stays positive: safe, whatever the candidate
            values = np.full((C, self._n_backups, H), np.inf)
            first = np.full((C, self._n_backups), H)
            return (values, first, values) if with_clearance else (values, first)
        obstacles = [o for o, keep in zip(obs.obstacles, near) if keep]
        ox0 = np.array([o.x_m for o in obstacles])
        oy0 = np.array([o.y_m for o in obstacles])
        ovx = np.array([o.vx_mps for o in obstacles])
        ovy = np.array([o.vy_mps for o in obstacles])
        r = self.r_horizon
        tau = np.minimum(0.0, np.hypot(pose.x_m - ox0, pose.y_m - oy0) - r)   # (N,)
        # inside the inflated disc: the allowed depth shrinks by RECOVERY_RATE per second
        shrink = (1.0 - min(1.0, RECOVERY_RATE * dt)) ** np.arange(1, H + 1)
        target_v = np.empty((C, self._n_backups))
        target_w = np.empty((C, self._n_backups))
        target_v[:, :-1], target_w[:, :-1] = self._backup_v, self._backup_w
        target_v[:, -1], target_w[:, -1] = cand_v, cand_w                        # hold
        v = np.repeat(np.asarray(cand_v, float)[:, None], self._n_backups, axis=1)
        w = np.repeat(np.asarray(cand_w, float)[:, None], self._n_backups, axis=1)
        x = np.full_like(v, pose.x_m)
        y = np.full_like(v, pose.y_m)
        th = np.full_like(v, pose.theta_rad)
        dv, dw = robot.accel_max_mps2 * dt, robot.alpha_max_radps2 * dt
        values = np.empty((C, self._n_backups, H))
        clearance = np.empty((C, self._n_backups, H)) if with_clearance else None
        for t in range(H):
            x = x + v * np.cos(th) * dt
            y = y + v * np.sin(th) * dt
            th = th + w * dt
            ox, oy = ox0 + ovx * ((t + 1) * dt), oy0 + ovy * ((t + 1) * dt)
            distance = np.hypot(x[..., None] - ox, y[..., None] - oy)
            values[:, :, t] = (distance - r - tau * shrink[t]).min(axis=2)
            if with_clearance:
                clearance[:, :, t] = distance.min(axis=2) - self.r_safe
            v = np.clip(v + np.clip(target_v - v, -dv, dv), robot.v_min_mps, robot.v_max_mps)
            w = np.clip(w + np.clip(target_w - w, -dw, dw), -robot.omega_max_radps,
                        robot.omega_max_radps)
        negative = values < 0.0
        first = np.where(negative.any(axis=2), negative.argmax(axis=2), H)
        return (values, first, clearance) if with_clearance else (values, first)

    def can_come_near(self, obs: Observation) -> np.ndarray:
        """Per obstacle, whether any candidate and backup can bring a gap of (3) to zero
        within the horizon. Every speed of the rollout lies in [v_min, v_max], so the robot
        moves at most v_reach dt per step (v_reach = max(v_max, |v_min|)) and the obstacle
        |v^o| dt; with tau_o <= 0, every gap of an obstacle with

            |p_k - p^o_k| - (v_reach + |v^o|) H dt - r > 0

        stays positive at every step (and so does its distance to the true disc, r_safe <
        r). Such an obstacle changes no safe/unsafe verdict, no first violation and no D
        or P of (4), which take only negative values (another obstacle's): leaving it out
        of the rollout changes no output, and the cost of a crowd grows with the people
        near the robot (tests/test_cbf.py checks both)."""
        robot, pose = self.scenario.robot, obs.pose
        v_reach = max(robot.v_max_mps, abs(robot.v_min_mps))
        travel = self.horizon_steps * self.dt
        return np.array([math.hypot(pose.x_m - o.x_m, pose.y_m - o.y_m)
                         - (v_reach + math.hypot(o.vx_mps, o.vy_mps)) * travel - self.r_horizon
                         <= PRUNE_SLACK_M for o in obs.obstacles], dtype=bool)

    def safe(self, obs: Observation, cand_v: np.ndarray, cand_w: np.ndarray) -> np.ndarray:
        """(3): some backup keeps every predicted gap >= 0 over the horizon."""
        _, first = self.rollout(obs, cand_v, cand_w)
        return (first >= self.horizon_steps).any(axis=1)

    # ------------------------------------------------------------------ step
    def make_step(self, obs: Observation, nominal: Command) -> SafetyOutput:
        pose = obs.pose
        min_barrier = min((barrier(pose.x_m, pose.y_m, o, self.r_safe) for o in obs.obstacles),
                          default=math.inf)
        if not self.scenario.safety.enabled:
            return SafetyOutput(nominal, False, min_barrier, 0.0, "bypassed", True)

        box = input_box(self.scenario, obs.last_command)
        if not _finite_inputs(obs, nominal):
            v, omega = box.clip(0.0, 0.0)
            return self._output(nominal, box, v, omega, min_barrier, 0.0, "invalid_input", False)

        if not obs.obstacles:
            v, omega = box.clip(nominal.v_mps, nominal.omega_radps)
            return self._output(nominal, box, v, omega, min_barrier, 0.0, "no_obstacles", True)

        # The nominal itself is admissible and safe over the horizon: returned bit-exact.
        nominal_ok = box.contains(nominal.v_mps, nominal.omega_radps)
        if nominal_ok and self.safe(obs, np.array([nominal.v_mps]),
                                    np.array([nominal.omega_radps]))[0]:
            return SafetyOutput(nominal, False, min_barrier, 0.0, "nominal_safe", True)

        start = time.perf_counter()
        cand = self._candidates(obs, box, nominal)
        choice, status, feasible = self._select(obs, cand, self._cost(cand, nominal), min_barrier)
        qp_ms = (time.perf_counter() - start) * 1e3
        v, omega = box.clip(float(choice[0]), float(choice[1]))
        return self._output(nominal, box, v, omega, min_barrier, qp_ms, status, feasible)

    def _candidates(self, obs: Observation, box: InputBox, nominal: Command) -> np.ndarray:
        """Candidate first commands (C x 2 of [v, omega]), the clipped nominal first: the
        HOCBF-QP's answer (1)-(2) when it has one, the first step of every backup
        manoeuvre from the current command (recursive feasibility), a grid over the box."""
        v_prev, w_prev = obs.last_command.v_mps, obs.last_command.omega_radps
        cands = [box.clip(nominal.v_mps, nominal.omega_radps)]
        cond = self.conditions(obs)
        u_nom = np.array([(nominal.v_mps - v_prev) / self.dt, nominal.omega_radps])
        qp_status, u = self._solve(cond, box, v_prev, u_nom)
        if qp_status in _ACCEPTED_STATUSES:
            cands.append(box.clip(v_prev + float(u[0]) * self.dt, float(u[1])))
        robot, dt = self.scenario.robot, self.dt
        for tv, tw in zip(self._backup_v, self._backup_w):
            cands.append(box.clip(_toward(v_prev, tv, robot.accel_max_mps2 * dt),
                                  _toward(w_prev, tw, robot.alpha_max_radps2 * dt)))
        gv = np.linspace(box.v_lo, box.v_hi, GRID_POINTS)
        gw = np.linspace(box.omega_lo, box.omega_hi, GRID_POINTS)
        cands += [(a, b) for a in gv for b in gw]
        return np.array(cands)

    def _select(self, obs: Observation, cand: np.ndarray, cost: np.ndarray,
                min_barrier: float) -> tuple[np.ndarray, str, bool]:
        """(choice, status, feasible): the cheapest candidate that is safe over the horizon,
        moved to the closest safe point on the segment from the nominal (cand[0]) to it;
        with none safe, the ranked fallback (4)."""
        values, first, clearance = self.rollout(obs, cand[:, 0], cand[:, 1],
                                                with_clearance=True)
        ok = (first >= self.horizon_steps).any(axis=1)
        if ok.any():
            # inside a true disc already (h < 0): recovering, but reported as infeasible
            feasible = min_barrier >= 0.0
            status = "filtered" if feasible else "recovering"
            idx = np.flatnonzero(ok)
            best = cand[idx[np.argmin(cost[idx])]]
            nominal = cand[0]
            lam = np.linspace(0.0, 1.0, SEGMENT_POINTS + 1)[1:]
            seg = nominal + lam[:, None] * (best - nominal)
            seg_ok = self.safe(obs, seg[:, 0], seg[:, 1])
            return (seg[np.argmax(seg_ok)] if seg_ok.any() else best), status, feasible
        # (4): the least intrusion into a true disc (to 1 mm), then the least total predicted
        # penetration of (3) over the horizon (to 1 mm), then the latest first violation,
        # then the cost
        t_best = first.max(axis=1)                                            # (C,)
        intrusion = np.minimum(clearance.min(axis=2), 0.0).max(axis=1)        # D, (C,)
        penetration = np.minimum(values, 0.0).sum(axis=2).max(axis=1)         # P, (C,)
        order = np.lexsort((cost, -t_best, -np.round(penetration, 3), -np.round(intrusion, 3)))
        return cand[order[0]], "infeasible", False

    def _cost(self, cand: np.ndarray, nominal: Command) -> np.ndarray:
        """w_a (a - a_nom)^2 + w_omega (omega - omega_nom)^2, a = (v - v_prev)/dt."""
        da = (cand[:, 0] - nominal.v_mps) / self.dt
        dw = cand[:, 1] - nominal.omega_radps
        return self.weights[0] * da * da + self.weights[1] * dw * dw

    # ------------------------------------------------------------------ internals
    def _solve(self, cond: Conditions, box: InputBox, v_prev: float,
               u_nom: np.ndarray) -> tuple[str, np.ndarray]:
        """The hard QP of the module docstring in u = [a, omega], with Clarabel
        (min 1/2 u'Pu + q'u s.t. A u + s = b, s >= 0, i.e. A u <= b).
        Returns (status, u) with u finite or a NaN pair."""
        dt = self.dt
        G, c = cond.G, cond.c
        P = sparse.diags(2.0 * self.weights, format="csc")
        q = -2.0 * self.weights * u_nom
        rows = [-G]                                    # G u + c >= 0  <=>  -G u <= c
        rhs = [c]
        box_rows = np.zeros((4, 2))
        box_rows[0, 0], box_rows[1, 0], box_rows[2, 1], box_rows[3, 1] = 1.0, -1.0, 1.0, -1.0
        rows.append(box_rows)
        rhs.append(np.array([(box.v_hi - v_prev) / dt, -(box.v_lo - v_prev) / dt,
                             box.omega_hi, -box.omega_lo]))
        A = sparse.csc_matrix(np.vstack(rows))
        b = np.concatenate(rhs)
        solver = clarabel.DefaultSolver(P, q, A, b, [clarabel.NonnegativeConeT(len(b))],
                                        self._solver_settings)
        solution = solver.solve()
        u = np.array(solution.x[:2], dtype=float)
        status = str(solution.status)
        if not np.all(np.isfinite(u)):
            return "NonFiniteSolution", u
        return status, u

    @staticmethod
    def _output(nominal: Command, box: InputBox, v: float, omega: float, min_barrier: float,
                qp_ms: float, status: str, feasible: bool) -> SafetyOutput:
        intervened = (abs(v - nominal.v_mps) > INTERVENTION_TOLERANCE
                      or abs(omega - nominal.omega_radps) > INTERVENTION_TOLERANCE)
        # Within the tolerance the nominal is returned as is, but only if it is admissible.
        if not intervened and box.contains(nominal.v_mps, nominal.omega_radps):
            command = nominal
        else:
            command = Command(v, omega, nominal.rate_Mbps)
        return SafetyOutput(command, intervened, min_barrier, qp_ms, status, feasible)


def _finite_inputs(obs: Observation, nominal: Command) -> bool:
    values = [obs.pose.x_m, obs.pose.y_m, obs.pose.theta_rad, obs.last_command.v_mps,
              obs.last_command.omega_radps, nominal.v_mps, nominal.omega_radps]
    for o in obs.obstacles:
        values += [o.x_m, o.y_m, o.vx_mps, o.vy_mps]
    return all(math.isfinite(value) for value in values)
