"""CBF-QP safety filter (paper Sec. IV-C): the pure core (no bus, no serialisation).

Equations first, in the paper's symbols.

Model (decision, MODEL.md "CBF safety filter"). For the kinematic unicycle with inputs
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

QP, one per step, in u = [a, omega] (the nominal is converted the same way,
a_nom = (v_nom - v_prev)/dt):

    min_u  w_a (a - a_nom)^2 + w_omega (omega - omega_nom)^2
    s.t.   (1) for every obstacle                                         (HOCBF)
           (2) for every obstacle                                         (one-step guard)
           v_min <= v_prev + a dt <= v_max,  |a| <= a_max
           |omega| <= omega_max,             |omega - omega_prev| <= alpha_max dt

with w_a = w_omega = 1 by default, i.e. the paper's ||u - u_nom||^2 in this model's u
(measured in a rather than v, a change of v costs 1/dt^2 more, so the filter steers where
steering helps instead of braking at once).

Discrete time (decision). The world holds the command for dt and integrates
p_{k+1} = p_k + v_k dt e(theta_k), which (1), a continuous-time condition imposed only at
the samples, does not match exactly (per step about a dt^2/2 + v omega dt^2/2, ~1 cm). Two
measures make h >= 0 hold at the samples:

  * (1) uses an inflated radius r = r_safe + margin_m, so the continuous-time condition
    keeps the robot margin_m outside the true disc and the sampling error stays inside
    that ring;
  * (2) is a discrete-time CBF on the exact sampled dynamics: with the obstacle advanced
    by v^o dt, w = d - v^o dt and v = v_prev + a dt,

        h_{k+1} = |w + v dt e|^2 - r_safe^2 = |w|^2 + 2 v dt (w . e) + v^2 dt^2 - r_safe^2
                >= |w|^2 + 2 v dt (w . e) - r_safe^2    >=  min(0, h_k),              (2)

    The middle expression drops v^2 dt^2 >= 0, so (2) is linear in a and an inner
    (conservative) approximation of the exact condition: whenever the QP is feasible and
    the obstacle follows its constant-velocity prediction, h_{k+1} >= 0 with the true
    r_safe (or, already inside the disc, the robot does not go deeper). (1) gives the
    anticipation (braking distance, steering) that keeps (2) feasible.

Infeasible QP (decision). When no admissible input satisfies all conditions (the robot
is too close and too fast, boxed in, or already deep inside a disc), the filter returns
the least-violating admissible input: a second QP over the same input box,

    min_u  w_a (a - a_nom)^2 + w_omega (omega - omega_nom)^2 + rho sum_i sigma_i
    s.t.   (G_i u + c_i) / |G_i| + sigma_i >= 0,  sigma_i >= 0,  u admissible,

where G_i u + c_i >= 0 is row i of (1)-(2) scaled to unit gradient, so sigma_i is a
distance in input space, and rho = RELAXATION_WEIGHT is large enough for the L1 penalty to
be exact (least total violation first, closeness to the nominal second). In the typical
infeasible case (closing in too fast) this is a full brake, a = -accel_max, with the
steering that helps most; unlike a fixed "brake to 0" it keeps reversing away from an
obstacle that is chasing the robot. feasible is False; status is the hard QP's status.
Only if that QP fails as well, the command is: v toward 0 within the acceleration limit,
omega held (as close to the previous one as the limits allow). Non-finite inputs (NaN
pose, obstacle or command) skip the QP: v and omega toward 0 within the limits,
status "invalid_input". The filter never raises on the values it is given.

Gains (decision, defaults in SafetySettings): alpha_1 = 1 /s, alpha_2 = 2 /s and
margin_m = 0.1 m. In closed loop at 10 Hz with the unicycle limits of the paper, larger
gains react later and turn more steps infeasible (the robot can only brake at 1 m/s^2);
smaller ones are safe but slow. The margin has to cover the sampling error and the
obstacle position noise (0.01 m per step) until the robot has reacted: 0.05 m let noisy
runs enter the true disc, 0.1 m did not, except in the limiting case below.

Known limitation. h is a distance, so when the robot heads straight at an obstacle
(d . e_perp ~ 0) steering has almost no effect on (1): the filter brakes and reverses
rather than turning, and an obstacle coming head-on faster than |v_min| (0.5 m/s) cannot
be escaped. Going around obstacles is the planner's job; the filter only keeps h >= 0.

Statuses: "bypassed" (safety.enabled = false: the nominal is returned untouched),
"no_obstacles", "nominal_safe" (the nominal is admissible and satisfies (1)-(2): returned
bit-exact, no QP solved), otherwise Clarabel's status of the hard QP ("Solved", ...).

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

# Penalty per unit of violation (a signed distance in input space, m/s^2 and rad/s) in the
# relaxed QP. It only has to exceed the multipliers of the quadratic cost (of order the
# input ranges, a few units) for the L1 penalty to be exact: violation first, then nominal.
RELAXATION_WEIGHT = 1e3

# Rows with a smaller gradient norm are left out of the relaxed QP: no admissible input
# changes them (e.g. v = 0 and the obstacle abeam), and dividing by ~0 would wreck scaling.
_MIN_ROW_NORM = 1e-9


@dataclass(frozen=True)
class SafetyOutput:
    command: Command      # filtered (v_mps, omega_radps); rate_Mbps passes through unchanged
    intervened: bool      # True when the command differs from the nominal beyond a tolerance
    min_barrier: float    # min over obstacles of h = |p - p_o|^2 - r_safe^2 (m^2); +inf if none
    qp_ms: float          # wall-clock time of the QP solve (0 when no QP was solved)
    status: str           # solver status, or "bypassed", "no_obstacles", "nominal_safe", ...
    feasible: bool        # False when the QP was infeasible (least-violating fallback used)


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

    def satisfied(self, a: float, omega: float) -> bool:
        return bool(np.all(self.G @ np.array([a, omega]) + self.c >= 0.0))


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

        cond = self.conditions(obs)
        v_prev = obs.last_command.v_mps
        u_nom = np.array([(nominal.v_mps - v_prev) / self.dt, nominal.omega_radps])
        # The nominal itself is admissible and safe: return it as is (bit-exact, no solve).
        if box.contains(nominal.v_mps, nominal.omega_radps) and cond.satisfied(*u_nom):
            return SafetyOutput(nominal, False, min_barrier, 0.0, "nominal_safe", True)

        start = time.perf_counter()
        status, u = self._solve(cond, box, v_prev, u_nom, relaxed=False)
        feasible = status in _ACCEPTED_STATUSES
        if not feasible:
            relaxed_status, u = self._solve(cond, box, v_prev, u_nom, relaxed=True)
            if relaxed_status not in _ACCEPTED_STATUSES:
                status = f"{status}; relaxed {relaxed_status}; braking"
                u = np.array([(box.clip(0.0, 0.0)[0] - v_prev) / self.dt,
                              obs.last_command.omega_radps])
        qp_ms = (time.perf_counter() - start) * 1e3
        v, omega = box.clip(v_prev + float(u[0]) * self.dt, float(u[1]))
        return self._output(nominal, box, v, omega, min_barrier, qp_ms, status, feasible)

    # ------------------------------------------------------------------ internals
    def _solve(self, cond: Conditions, box: InputBox, v_prev: float, u_nom: np.ndarray,
               relaxed: bool) -> tuple[str, np.ndarray]:
        """The QP in u = [a, omega] with Clarabel (min 1/2 x'Px + q'x s.t. A x + s = b,
        s >= 0, i.e. A x <= b).

        relaxed=False: the hard QP of the module docstring.
        relaxed=True: the least-violating admissible input. Each condition row is scaled
        to unit gradient (its value becomes a signed distance in input space) and gets a
        slack sigma_i >= 0 with the exact L1 penalty RELAXATION_WEIGHT sigma_i; rows no
        input can change are left out. Returns (status, u) with u finite or a NaN pair.
        """
        dt = self.dt
        G, c = cond.G, cond.c
        if relaxed:
            norms = np.hypot(G[:, 0], G[:, 1])
            keep = norms > _MIN_ROW_NORM
            G, c = G[keep] / norms[keep, None], c[keep] / norms[keep]
        n_slack = len(c) if relaxed else 0
        n_var = 2 + n_slack
        P = sparse.diags(np.concatenate([2.0 * self.weights, np.zeros(n_slack)]), format="csc")
        q = np.concatenate([-2.0 * self.weights * u_nom, np.full(n_slack, RELAXATION_WEIGHT)])
        # G u + c >= 0  <=>  -G u (- sigma) <= c
        rows = [np.hstack([-G, -np.eye(n_slack)]) if relaxed else -G]
        rhs = [c]
        if relaxed:                                    # sigma >= 0
            rows.append(np.hstack([np.zeros((n_slack, 2)), -np.eye(n_slack)]))
            rhs.append(np.zeros(n_slack))
        box_rows = np.zeros((4, n_var))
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
