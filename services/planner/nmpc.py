"""NMPC planner of Sec. IV-A/IV-B: motion and offloading rate over a receding horizon.

Pure core: no bus, no serialisation. One ``NmpcPlanner`` builds its CasADi NLP once, and
``make_step`` solves it for one 100 ms decision.

Problem solved at step k (paper's symbols; j indexes the prediction, z_0 = z_k)
--------------------------------------------------------------------------------
    z_j = [x_j, y_j, theta_j, L_j],   u_j = [v_j, omega_j, R_j]

    min  sum_{j=0}^{N-2} l_a,j + sum_{j=0}^{N-1} (l_u,j + l_z,j + l_g,j + delta P_T,j)
         + l_z,N + l_g,N + w_P sum s_P + w_L sum s_L + w_c sum s_c
    s.t. z_{j+1} = f(z_j, u_j):  x+ = x + v cos(theta) dt,  y+ = y + v sin(theta) dt,
                                 theta+ = theta + omega dt,  L+ = L + (psi - R) dt
         u_min <= u_j <= u_max                       (v, omega; R in [0, R_max_HW])
         a_min dt <= u_j - u_{j-1} <= a_max dt,  j = 0..N-1, u_{-1} = u_prev (last command)
         R_j <= R_max_P(E[gamma_j]) + s_P,j,  j = 0..N-1                 (soft)
         -s_L,j <= L_j <= L_max - m_L + s_L,j,  j = 1..N                 (soft)
         |p_j - c_o,j|^2 >= (r_safe + m_c)^2 - s_c,j,  j = 1..N, all o   (soft)
         x_min <= x_j <= x_max,  y_min <= y_j <= y_max,  j = 1..N        (hard)
         s >= 0

    l_a,j = (u_{j+1} - u_j)' W_a (u_{j+1} - u_j),   l_u,j = u_j' W u_j
    l_z,j = (p_j - p_j^ref)' Q (p_j - p_j^ref),     l_z,N with Q_N
    l_g,j = (p_j - p_f)' Q_g (p_j - p_f),           l_g,N with Q_g,N      (p = [x, y])

Channel prediction (Sec. IV-B, docs/model.md)
    E[H]_dB = C_PL - 10 eta log10(d),  d = max(|p_j - p_BS|, d_min)   (fading averages to 1)
    gamma_dB = H_dB - sigma2_dBm                       (docs/model.md CNR decision)
    gamma_dB,j = gamma_dB^NLOS + V_j (gamma_dB^LOS - gamma_dB^NLOS),   (blend in dB)
    V_j = prod_o (1 - sigma(k_los (r_o + m - dist(c_o,j, segment[p_BS, p_j]))))
    with sigma the logistic function, k_los = planner.los_sharpness_per_m, r_o the
    obstacle's radius and m = planner.blocking_margin_m (plus
    planner.rti_extra_blocking_margin_m in solver 'sqp_rti', below). At stage 0 the
    product is multiplied by b_0 = 1 if the segment [p_BS, p_0] misses every observed
    disc (radius r_o, no margin: the link the channel computes now), else 0
    (planner.blocked_now_is_nlos; off: b_0 = 1). Obstacles are predicted at constant
    velocity: c_o,j = c_o + v_o j dt.
    P_T,j = (2^(R_j/B) - 1) ln(5 p_BER) / (-1.5 gamma_j)                     [W]
    R_max_P(gamma) = B log2(1 + (-1.5 gamma P_max) / ln(5 p_BER))

Methods (Sec. V)
    proposed:        R_j free, everything above.
    comm_baseline:   R_j = psi fixed; delta P_T cost and the soft R_max_P constraint kept
                     (the slack is what makes it feasible inside a shadow); the buffer is
                     constant, so its constraints are left out.
    motion_baseline: R_j = psi fixed; no communication cost and no communication or
                     buffer constraints (the channel is not even evaluated).

Interpretation decisions (besides those of docs/model.md)
- The plan keeps the buffer m_L = planner.buffer_margin_Mb below L_max: rates under the
  deadband are sent as 0, which leaves a little more in the real buffer than planned.
- Reference path: the straight segment start -> goal, p_j^ref = start + s_j unit(goal - start)
  with s_j clipped to [0, |goal - start|]. planner.reference_indexing = 'clock': s_j =
  v_ref (t_k + j dt), t_k = obs.t_s, so the reference keeps moving when the robot lags (a
  detour or a wait); 'progress': s_j = s_0 + v_ref j dt from the robot's projection s_0
  on the path, so the reference waits with the robot.
- l_a follows the paper's index range (j = 0..N-2: no cost on u_0 - u_prev); the rate
  limit on u_0 - u_prev is a hard constraint.
- The obstacle, buffer and workspace constraints apply from j = 1: z_0 is measured and
  cannot be changed. R_max_P applies from j = 0 (u_0 is sent from z_0).
- A link blocked now is NLOS in the plan (b_0): u_0's rate is sent from the measured z_0
  with the people where they are observed now, which is the link the channel service
  computes for this step, and nothing at stage 0 is a decision, so no gradient is lost.
  With the smooth V_0 alone the planner saw a shadow's first and last step as partly lit
  (V_0 ~ 0.1-0.9 within ~0.1 m of the edge) and sent a small rate on them. A lit link
  keeps the smooth V_0 (< 1 just outside a shadow): replacing it by 1 there too made the
  last lit step look cheap, and the rate, which falls by at most 100 Mbps per step, was
  still 100 Mbps at the first blocked step (6.6 W; docs/results.md, "The paper's
  behaviours").
- Soft constraints: one slack per stage and kind (shared by a stage's obstacles), L1
  penalties (exact: zero unless the constraint cannot be met) with separate weights:
  w_P = planner.power_slack_weight per Gbps, w_L = planner.slack_weight per Mb,
  w_c = planner.collision_slack_weight per m^2. The R_max_P constraint is soft for the
  proposed method too: entering a predicted shadow with R at psi, the 1 Gb/s^2 rate
  limit cannot bring R under R_max_P in one step.
- m_c = planner.collision_margin_m: the safety filter's HOCBF uses r_safe + its own
  margin; a plan touching r_safe would be corrected at every step.
- A planned rate below planner.rate_deadband_Mbps is sent as 0: the interior point
  returns ~1e-5 Mbps for "send nothing", which the world would count as sending. The
  zero wins over the rate limit: |dR| may exceed dR_max dt by less than the deadband.
- The workspace bound is widened only when the measured position is already outside
  it (then the hard bound would make the problem infeasible by itself).
- Obstacle slots: one per scenario obstacle; observed obstacles beyond that number are
  dropped farthest first, missing ones are switched off (active flag 0).

Numerics (the settings' figures: benchmarks/NOTES.md "Planner solver settings")
- Scaled units inside the NLP: R in Gbps, buffer in Mb, power in W, slacks in the units of
  their constraint (Gbps, Mb, m^2). Ipopt's own gradient-based scaling is off: the slack
  penalties' large gradients would shrink the objective until the motion terms fall below
  the tolerance.
- Power in the log domain: 1/gamma = exp(-gamma_dB ln10/10), 2^(R/B) - 1 = expm1(R ln2/B),
  and R_max_P = (B/ln 2) softplus(gamma_dB ln10/10 + ln(P_max / c)) with
  c = ln(5 p_BER)/(-1.5): no log of (2^(R/B) - 1), no overflow across 1e0..1e7 of CNR.
- The logistic is written 0.5 (1 + tanh(x/2)): exp(-x) overflows for obstacles far from
  the segment and would give NaN derivatives.
- Ipopt, exact Hessian, single-threaded MUMPS; no time limit (a wall-clock limit would
  make the output depend on the machine's load). Step 0 is a cold solve from a
  reference-tracking rollout (up to planner.cold_max_iterations). Every later step is a
  primal-dual warm start from the previous solution shifted by one stage
  (warm_start_init_point, mu_init = planner.warm_start_mu_init), adaptive barrier update,
  'acceptable' exit after planner.acceptable_iterations iterations below 1e-2; MUMPS
  without permuting or numerical scaling and no residual check per linear solve
  (fast_step_computation). Decision vector and constraint rows are laid out stage by
  stage (OCP form: w = [x_0, c_0, ..., x_N], x_j = [z_j, u_{j-1}], c_j = [du_j, slacks],
  u_j = u_{j-1} + du_j, x_0 fixed by equality rows), so the shift is a block copy, and
  the rate limits and input bounds are variable bounds, not constraint rows.
- fatrop is not offered: CasADi 3.8's fatrop interface passes no dual start (only x and
  u) and rebuilds the solver on every call, so it cannot be warm-started the way the
  speed depends on (measured: benchmarks/NOTES.md "Tried and dropped").

Solver modes (planner.solver; services/planner/solvers.py; measured:
benchmarks/NOTES.md "Real-time iteration (sqp_rti)")
- 'ipopt' (default): the converged interior-point solve above.
- 'sqp_rti': real-time iteration. Step 0 (and after reset()) is the converged cold Ipopt
  solve; every later step is planner.rti_iterations Gauss-Newton SQP steps from the
  shifted previous solution, each one QP solved by HPIPM (OCP structure detected from
  the layout). Gauss-Newton Hessian: the quadratic costs exactly, delta P_T through its
  convex outer function (P_T ~ c exp(R ln2/B - gamma_dB ln10/10)), no constraint
  curvature, 1e-6 on the diagonal. HPIPM in 'speed' mode, absolute formulation, with
  mu0 = 1e5 and an exit at 1e-4 (a loose QP for one SQP step), at most 50 iterations.
  A QP that does not finish is retried from mu0 = 1e4 (status 'rti_retry'); if that
  fails too, it is replaced by a warm Ipopt solve in the same step (status
  'rti_qp_failed:ipopt:...').
  Full steps, no line search; a lower QP iteration limit truncates HPIPM's steps and
  derails the plan.
  energy_nmpc's cost is not a sum of squares, so its steps use the exact Lagrangian
  Hessian instead, each stage block made positive definite (eigenvalues to
  max(|lambda|, 1e-4)), and a backtracking line search on the cost plus 100 x the row
  violations; a step that lowers that merit at no length is replaced by a warm Ipopt
  solve (status 'rti_no_descent:ipopt:...'). solvers.ConvexifiedSqpStep; docs/model.md
  "energy_nmpc".
  The real-time mode predicts shadows with a wider margin (planner.
  rti_extra_blocking_margin_m on top of blocking_margin_m): with the same margin as
  'ipopt' its Gauss-Newton steps, which track the first converged plan, meet the shadows'
  edges at higher rates and exceed P_max in NLOS more often.
- planner.jit: the solver's functions as C, compiled once per problem with gcc at
  construction and cached by the hash of the code (solvers.cache_dir()).
- A failed solve (iteration limit, NaN) returns the fallback command, but the next step
  still warm-starts from the returned iterate: it is usually close, and continuing from it
  converges over the next steps where a cold restart would need hundreds of iterations.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from collections import OrderedDict
from dataclasses import dataclass

import casadi as ca
import numpy as np

from services import threads
from services.channel import physics
from services.channel.physics import line_of_sight
from services.planner import solvers
from services.planner.layout import NZ, DecisionLayout, ParameterLayout, RowLayout
from services.settings import Scenario
from services.types import Command, Observation, PlannerOutput

_LN2 = math.log(2.0)
_LN10_OVER_10 = math.log(10.0) / 10.0
_SEGMENT_EPS_M = 1e-4   # keeps sqrt differentiable when an obstacle centre is on the segment
#: The built problems of this process, by problem (_problem_key): a service pool's planner
#: serves one run after another (orchestrator/pool.py), and a batch's runs of one method
#: differ in the seed only, which the NLP does not contain. Building costs 0.1-0.4 s.
_BUILT: "OrderedDict[str, dict]" = OrderedDict()
_BUILT_MAX = 8   # problems kept (~20 MB each at N = 40; a batch runs one problem per block of seeds)
_BUILT_ATTRS = ("_lbg", "_ubg", "_cnr_fun", "_objective_fun", "_solver_cold", "_solver_warm",
                "_rti_attempts")


def _problem_key(scenario: Scenario) -> str:
    """What the NLP is built from: the whole resolved scenario but its seed and name."""
    data = {k: v for k, v in scenario.to_dict().items() if k not in ("seed", "name")}
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


#: energy_nmpc's real-time iteration (solvers.ConvexifiedSqpStep): the least eigenvalue of
#: a convexified Hessian block, and the merit function's price of a row violation (the
#: soft rows are met by their slacks, so what a step violates is mostly the dynamics it
#: linearised; 100 and 1e4 spend within 1 % of each other, 100 less in 3 of 4 runs:
#: benchmarks/NOTES.md, "energy_nmpc's real-time iteration").
_SQP_HESSIAN_MARGIN = 1e-4
_SQP_MERIT_WEIGHT = 100.0
_RTI_REGULARISATION = 1e-6   # added to the diagonal of the Gauss-Newton Hessian
#: A command slower than this reverses (m/s): Ipopt's relaxed bounds give -1e-8.
REVERSE_BELOW_MPS = -1e-3
#: planner.slow_check: below this speed, farther than this from start and goal, the robot
#: is slow mid-course (the same limits as orchestrator/metrics.py's slow_away_s).
SLOW_FLOOR_MPS = 0.1
SLOW_NEAR_ENDPOINT_M = 0.5
#: Forward-only starts of a reverse check besides the chosen plan with its speeds clipped
#: at 0 and the cold start: (name, v [m/s], omega [rad/s]) held over the horizon.
FORWARD_STARTS = (("stand still", 0.0, 0.0), ("creep", 0.3, 0.0), ("straight", 1.0, 0.0),
                  ("arc left", 0.3, 0.5), ("arc right", 0.3, -0.5))
#: energy_nmpc: smoothing widths of the motion power's kinks, as the error bounds they
#: give (docs/model.md, "energy_nmpc"): pos(x) ~ (x + sqrt(x^2 + e^2)) / 2 over-estimates
#: by at most e / 2; |x| ~ sqrt(x^2 + e^2) by at most e; max(a, b) ~ (a + b +
#: sqrt((a - b)^2 + e^2)) / 2 by at most e / 2.
SMOOTH_POWER_M2PS3 = 0.005   # v a and omega beta (m^2/s^3, rad^2/s^3)
SMOOTH_SPEED_MPS = 0.002     # |v|, |b omega| and their max (m/s)


@dataclass(frozen=True)
class MovingPlan:
    """NmpcPlanner.best_moving_plan: the cheapest plan that keeps moving, from which start,
    and how many of the starts' solves succeeded."""
    J: float
    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    start: str
    solved: int


@dataclass(frozen=True)
class _Problem:
    cost: object              # CasADi SX expressions in (w, p)
    quad_cost: object         # the convex quadratic part (its Gauss-Newton Hessian is exact)
    power_cost: object        # delta sum_j P_T,j (part of cost; 0 without communication terms)
    g: object                 # constraint rows (services/planner/layout.py RowLayout)
    gn_residuals: list        # r_j with delta P_T,j ~ delta c exp(r_j)
    gn_weights: list


def _predicted_obstacles(obstacles, j: int, dt: float):
    """Centres at stage j (constant velocity) and (blocking radius, active) of each slot."""
    centres = [(ob[0] + ob[2] * j * dt, ob[1] + ob[3] * j * dt) for ob in obstacles]
    params = [(ob[4], ob[5]) for ob in obstacles]
    return centres, params


def ipopt_options(pl) -> tuple[dict, dict]:
    if pl.method == "energy_nmpc":
        pl = dataclasses.replace(pl, max_iterations=pl.energy_max_iterations)
    return _ipopt_options(pl)


def _ipopt_options(pl) -> tuple[dict, dict]:
    """Ipopt's options for the cold (first) and the warm-started solves of the NLP; the
    values and why: benchmarks/NOTES.md "Planner solver settings"."""
    ipopt_base = {
        "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
        "ipopt.tol": pl.solver_tolerance, "ipopt.max_iter": pl.cold_max_iterations,
        "ipopt.hessian_approximation": "exact", "ipopt.linear_solver": "mumps",
        # The NLP is scaled by hand (Gbps, Mb, W); Ipopt's gradient-based scaling would
        # let the slack penalties' gradients push the motion terms below the tolerance.
        "ipopt.nlp_scaling_method": "none",
        # Adaptive barrier update and an 'acceptable' exit: the warm start shifts the
        # active set (a new stage at the end, an intervention of the safety filter), and
        # with the monotone update and a tiny mu Ipopt crawls along the bounds (the tail
        # of the iteration counts: benchmarks/NOTES.md "Planner solver settings").
        "ipopt.mu_strategy": "adaptive",
        "ipopt.acceptable_tol": 1e-2, "ipopt.acceptable_iter": pl.acceptable_iterations,
        # MUMPS without its permuting and numerical scaling, and no residual check of
        # each linear solve: the KKT system is small and scaled by hand (faster at the
        # same energy: benchmarks/NOTES.md "Planner solver settings").
        "ipopt.mumps_permuting_scaling": 0, "ipopt.mumps_scaling": 0,
        "ipopt.fast_step_computation": "yes",
        # The multipliers of the parameters are not used: CasADi would spend a
        # Jacobian evaluation on them after every solve (benchmarks/NOTES.md "Planner
        # solver settings").
        "calc_lam_p": False,
        "error_on_fail": False,
    }
    ipopt_warm = dict(ipopt_base)
    ipopt_warm.update({
        "ipopt.max_iter": pl.max_iterations,
        "ipopt.warm_start_init_point": "yes",
        "ipopt.mu_init": pl.warm_start_mu_init,
        "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_bound_frac": 1e-6,
        "ipopt.warm_start_slack_bound_push": 1e-6,
        "ipopt.warm_start_slack_bound_frac": 1e-6,
        "ipopt.warm_start_mult_bound_push": 1e-6,
        # No floor under the adaptive barrier (Ipopt's mu_min stays 1e-11): a floor is
        # faster but leads to worse paths at high psi and keeps weakly active bounds off
        # (benchmarks/NOTES.md "Tried and dropped").
    })
    # The user's planner.solver_options last: they override ours (do-mpc's nlpsol_opts).
    user = {k: v for k, v in pl.solver_options.items() if k.startswith("ipopt.")}
    return {**ipopt_base, **user}, {**ipopt_warm, **user}


def hpipm_options(pl) -> dict:
    """HPIPM's options for the real-time iteration's QP (benchmarks/NOTES.md), then the
    user's 'hpipm.<name>' entries of planner.solver_options."""
    ours = {"mode": "speed", "iter_max": 50, "mu0": 1e5, "res_g_max": 1e-4,
            "res_b_max": 1e-4, "res_d_max": 1e-4, "res_m_max": 1e-4,
            "warm_start": False, "abs_form": 1}
    user = {k.removeprefix("hpipm."): v for k, v in pl.solver_options.items()
            if k.startswith("hpipm.")}
    return {**ours, **user}


class NmpcPlanner:
    """Receding-horizon planner for one scenario and one method (planner.method)."""

    def __init__(self, scenario: Scenario):
        threads.use_one_thread()   # before the first nlpsol loads Ipopt's BLAS (services/threads.py)
        self.scenario = scenario
        pl = scenario.planner
        self.method = pl.method
        self.N = pl.horizon
        self.dt = scenario.dt_s
        # Which parts of the problem exist for this method.
        self.is_energy = self.method == "energy_nmpc"
        self.rate_is_free = self.method in ("proposed", "energy_nmpc")
        self.has_comm = self.method in ("proposed", "comm_baseline", "energy_nmpc")
        self.has_buffer_constraints = self.method in ("proposed", "energy_nmpc")
        self.n_obs = len(scenario.obstacles)
        self.nu = 3 if self.rate_is_free else 2
        self.solver_kind = pl.solver
        # Slacks of one stage: power (on u_j), buffer (on L_{j+1}), collision (on p_{j+1}).
        slacks = (("power",) * self.has_comm + ("buffer",) * self.has_buffer_constraints
                  + ("collision",) * (self.n_obs > 0))
        self.layout = DecisionLayout(N=self.N, nu=self.nu, slacks=slacks)
        self.params = ParameterLayout(N=self.N, n_obs=self.n_obs, n_price=int(self.is_energy))
        # Rows of one stage: gap (n_x), R_max_P, buffer (2), obstacles (the rate limits are
        # bounds on du_j, the input bounds are bounds on the state's copy of u_j).
        self.rows = RowLayout(N=self.N, nx=self.layout.nx,
                              n_block=(self.layout.nx + int(self.has_comm)
                                       + 2 * int(self.has_buffer_constraints) + self.n_obs))
        self.n_w, self.n_g = self.layout.n_w, self.rows.n_g
        # Plan below the capacity: a rate zeroed by the deadband leaves up to
        # rate_deadband_Mbps * dt more in the buffer than planned, every step.
        self._buffer_cap_Mb = max(scenario.buffer.max_Mb - pl.buffer_margin_Mb, 0.0)

        ch, rb, buf = scenario.channel, scenario.robot, scenario.buffer
        self.psi_Gbps = buf.psi_Mbps / 1000.0
        self.rate_max_Gbps = ch.rate_max_Mbps / 1000.0
        self.input_lo = np.array([rb.v_min_mps, -rb.omega_max_radps, 0.0])
        self.input_hi = np.array([rb.v_max_mps, rb.omega_max_radps, self.rate_max_Gbps])
        self.input_step = np.array([rb.accel_max_mps2, rb.alpha_max_radps2,
                                    ch.rate_accel_max_Mbps2 / 1000.0]) * self.dt

        start = np.array(rb.start[:2], dtype=float)
        goal = np.array(rb.goal, dtype=float)
        self._ref_start = start
        self._goal = goal
        path = goal - start
        self._path_length_m = float(np.hypot(*path))
        self._path_unit = path / self._path_length_m if self._path_length_m > 0 else np.zeros(2)

        if self.is_energy and pl.energy_time_knob == "arrival" and pl.energy_arrival_s <= 0.0:
            raise ValueError("energy_nmpc with the time knob 'arrival' needs planner."
                             "energy_arrival_s > 0 (a run sets it from the proposed method's "
                             "run; orchestrator/offline_targets.py)")
        self._build_nlp()
        self.reset()

    # ------------------------------------------------------------------ public API
    def reset(self) -> None:
        """Forget the warm start (the next solve is cold)."""
        # Primal-dual start (w, lam_x, lam_g) for the next solve, already shifted one stage.
        self._guess: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        # The not yet applied inputs of the last successful plan (the fallback).
        self._fallback_inputs: np.ndarray | None = None
        # The decision vector w of the last solve (analysis: experiments/retreat.py).
        self.last_solution: np.ndarray | None = None
        # Full predicted input sequence [v, omega, R_Mbps] (N x 3) of the last solve.

    def make_step(self, obs: Observation, motion: tuple | None = None) -> PlannerOutput:
        """Solve the NMPC at the observed state and return u_0 and the plan.

        ``motion = (v_j, omega_j)`` for j = 0..N-1 pins the motion (method 'rate_only':
        only the rates are optimised along a given motion plan); the pins are brought
        within the input bounds and rate limits from the last command first."""
        params = self._parameters(obs)
        lbx, ubx = self._variable_bounds(obs)
        if motion is not None:
            self._pin_motion(lbx, ubx, obs, motion)
        cold = self._guess is None
        if not cold:
            x0, lam_x0, lam_g0 = self._guess
        else:
            x0 = self._cold_guess(obs)
            lam_x0 = np.zeros(self.n_w)
            lam_g0 = np.zeros(self.n_g)
        x0 = np.clip(x0, lbx, ubx)

        if cold or self.solver_kind == "ipopt":
            solver = self._solver_cold if cold else self._solver_warm
            t_start = time.perf_counter()
            w, lam_x, lam_g, success, status, iterations = self._nlp_solve(
                solver, x0, lam_x0, lam_g0, lbx, ubx, params)
            solve_ms = (time.perf_counter() - t_start) * 1000.0
        else:
            t_start = time.perf_counter()
            w, lam_x, lam_g, success, status, iterations = self._rti_solve(
                x0, lam_x0, lam_g0, lbx, ubx, params)
            solve_ms = (time.perf_counter() - t_start) * 1000.0

        finite = bool(np.all(np.isfinite(w)) and np.all(np.isfinite(lam_x))
                      and np.all(np.isfinite(lam_g)))
        success = success and finite
        floor = self._moving_floor(obs, w) if success else None
        if floor is not None:
            t_check = time.perf_counter()
            better = self._forward_alternative(obs, np.asarray(w, dtype=float).ravel(), floor)
            solve_ms += (time.perf_counter() - t_check) * 1000.0
            if better is not None:
                w, lam_x, lam_g, name = better
                status = f"{'forward' if floor == 0.0 else 'moving'}:{name}"
        self.last_solution = np.asarray(w, dtype=float).ravel().copy()
        inputs, states = self.layout.trajectory(w)
        z0 = self._initial_state(obs)
        xy = np.vstack([z0[None, :2], states[:, :2]])
        buffer_Mb = np.concatenate([[z0[3]], states[:, 3]])
        # Ipopt relaxes bounds by ~1e-8 (bound_relax_factor): clip the reported rates so
        # that a plan never shows e.g. -1e-5 Mbps.
        rates_Mbps = (np.clip(inputs[:, 2], 0.0, self.rate_max_Gbps) * 1000.0
                      if self.rate_is_free else np.full(self.N, self.scenario.buffer.psi_Mbps))

        if success:
            u0 = inputs[0]
            self._fallback_inputs = inputs[1:].copy()
        elif self._fallback_inputs is not None and len(self._fallback_inputs) > 0:
            # The last good plan's next input (clipped to the rate limits below).
            u0 = self._fallback_inputs[0].copy()
            self._fallback_inputs = self._fallback_inputs[1:]
        else:
            u0 = self._braking_input(obs)
        if finite and (success or status == "Maximum_Iterations_Exceeded"
                       or self._guess is None):
            # Also after hitting the iteration limit: the iterate is usually close, and
            # continuing from it converges over the next steps; a cold restart would
            # need hundreds of iterations.
            self._guess = self._shifted_guess(w, lam_x, lam_g)
        elif self._guess is not None:
            # Other failures (restoration failed, NaN): the iterate may be anywhere; keep
            # shifting the previous start instead.
            self._guess = self._shifted_guess(*self._guess)

        command = self._clipped_command(u0, obs)
        return PlannerOutput(
            command=command,
            plan_xy=tuple((float(x), float(y)) for x, y in xy),
            plan_buffer_Mb=tuple(float(v) for v in buffer_Mb),
            plan_rate_Mbps=tuple(float(v) for v in rates_Mbps),
            plan_v_mps=tuple(float(v) for v in inputs[:, 0]),
            plan_omega_radps=tuple(float(w) for w in inputs[:, 1]),
            solve_ms=solve_ms,
            iterations=iterations,
            status=status,
            success=success,
        )

    # ------------------------------------------------------------------ analysis
    # The horizon problem of one observation, evaluated and re-solved from other starts,
    # without touching the planner's warm start (experiments/retreat.py asks whether a
    # plan the planner chose is the cheapest one of its own problem).
    def objective(self, obs: Observation, w: np.ndarray) -> tuple[float, float, float]:
        """(J, its tracking and input terms, delta sum_j P_T,j) of the decision vector
        ``w`` in the problem at ``obs``; the rest of J is the slacks' penalties."""
        total, quad, power = self._objective_fun(np.asarray(w, dtype=float), self._parameters(obs))
        return float(total), float(quad), float(power)

    def forward_starts(self, obs: Observation, w: np.ndarray,
                       v_floor_mps: float = 0.0) -> list[tuple[str, np.ndarray]]:
        """Starts for a solve at ``obs`` with speeds of at least ``v_floor_mps``, given a
        plan ``w``: that plan with its speeds clipped at the floor, the cold start, and
        FORWARD_STARTS' held motions (the rates, if free, as in ``w``)."""
        inputs, _ = self.layout.trajectory(w)
        clipped = inputs.copy()
        clipped[:, 0] = np.maximum(clipped[:, 0], v_floor_mps)
        starts = [("chosen, clipped", self.start_from_inputs(obs, clipped)),
                  ("cold start", self.cold_start(obs))]
        for name, v, omega in FORWARD_STARTS:
            held = inputs.copy()
            held[:, 0], held[:, 1] = v, omega
            starts.append((name, self.start_from_inputs(obs, held)))
        return starts

    def _moving_floor(self, obs: Observation, w) -> float | None:
        """planner.reverse_check: the speed floor of the search this decision triggers
        (0 at a reverse onset, SLOW_FLOOR_MPS at a slow onset mid-course with
        planner.slow_check), or None."""
        pl = self.scenario.planner
        if pl.reverse_check == "off":
            return None
        inputs, _ = self.layout.trajectory(np.asarray(w, dtype=float).ravel())
        v, v_last = inputs[0, 0], obs.last_command.v_mps
        if v < REVERSE_BELOW_MPS and (pl.reverse_check == "always" or v_last >= REVERSE_BELOW_MPS):
            return 0.0
        if pl.slow_check and REVERSE_BELOW_MPS <= v < SLOW_FLOOR_MPS <= abs(v_last):
            p = np.array([obs.pose.x_m, obs.pose.y_m])
            if min(np.hypot(*(p - self._ref_start)), np.hypot(*(p - self._goal))) > SLOW_NEAR_ENDPOINT_M:
                return SLOW_FLOOR_MPS
        return None

    def best_moving_plan(self, obs: Observation, w: np.ndarray,
                         floor_mps: float) -> "MovingPlan | None":
        """The cheapest plan, by the objective J, of cold solves from forward_starts with
        every speed at least ``floor_mps`` (None if no solve succeeded)."""
        best, solved = None, 0
        for name, start in self.forward_starts(obs, w, v_floor_mps=floor_mps):
            w_f, lam_x, lam_g, success, _status = self._resolve(obs, start, floor_mps)
            if not success:
                continue
            solved += 1
            J = self.objective(obs, w_f)[0]
            if best is None or J < best.J:
                best = MovingPlan(J, w_f, lam_x, lam_g, name, 0)
        return dataclasses.replace(best, solved=solved) if best is not None else None

    def _forward_alternative(self, obs: Observation, w: np.ndarray, floor_mps: float):
        """planner.reverse_check: best_moving_plan if its objective is below that of
        ``w``: (w, lam_x, lam_g, start name), else None."""
        best = self.best_moving_plan(obs, w, floor_mps)
        if best is None or not best.J < self.objective(obs, w)[0]:
            return None
        return best.w, best.lam_x, best.lam_g, best.start

    def start_from_inputs(self, obs: Observation, inputs: np.ndarray) -> np.ndarray:
        """A decision vector from inputs u_0..u_{N-1} (N x nu, R in Gbps if free), the
        states rolled out from the observed state, the slacks 0."""
        inputs = np.asarray(inputs, dtype=float).reshape(self.N, self.nu)
        z0 = self._initial_state(obs)
        return self.layout.stack(z0, self._previous_input(obs)[:self.nu], inputs,
                                 self._rollout(z0, inputs))

    def cold_start(self, obs: Observation) -> np.ndarray:
        """The decision vector a cold solve at ``obs`` starts from (_cold_guess)."""
        return self._cold_guess(obs)

    def resolve(self, obs: Observation, start: np.ndarray,
                v_min_mps: float | None = None) -> tuple[np.ndarray, bool, str]:
        """The problem at ``obs`` solved cold (Ipopt, the cold options) from ``start``;
        with ``v_min_mps``, every stage's speed is also bounded below by it. Returns
        (w, success, status)."""
        w, _lam_x, _lam_g, success, status = self._resolve(obs, start, v_min_mps)
        return w, success, status

    def _resolve(self, obs, start, v_min_mps):
        params = self._parameters(obs)
        lbx, ubx = self._variable_bounds(obs)
        if v_min_mps is not None:
            for j in range(self.N):
                i = self.layout.input_copy_index(j, 0)
                lbx[i] = max(lbx[i], v_min_mps)
        w, lam_x, lam_g, success, status, _its = self._nlp_solve(
            self._solver_cold, np.clip(start, lbx, ubx), np.zeros(self.n_w),
            np.zeros(self.n_g), lbx, ubx, params)
        finite = bool(np.all(np.isfinite(w)))
        return np.asarray(w, dtype=float).ravel(), lam_x, lam_g, success and finite, status

    # ------------------------------------------------------------------ solver calls
    def _nlp_solve(self, solver, x0, lam_x0, lam_g0, lbx, ubx, params):
        result = solver.call(x0=x0, lam_x0=lam_x0, lam_g0=lam_g0, lbx=lbx, ubx=ubx,
                             lbg=self._lbg, ubg=self._ubg, p=params)
        stats = solver.stats()
        success = bool(stats.get("success", False))
        status = str(stats.get("return_status", "unknown"))
        iterations = int(stats.get("iter_count", -1))
        return result["x"], result["lam_x"], result["lam_g"], success, status, iterations

    def _rti_solve(self, x0, lam_x0, lam_g0, lbx, ubx, params):
        """planner.rti_iterations SQP steps (HPIPM) from the shifted guess: Gauss-Newton
        steps, or for energy_nmpc convexified exact-Hessian steps with a line search.

        A QP that HPIPM does not finish is retried from a smaller barrier (status
        'rti_retry'); if that fails too, the step is a warm-started Ipopt solve from the
        same guess (status 'rti_qp_failed:ipopt:...'), so the plan stays a converged one.
        A step that decreases energy_nmpc's merit at no step length is not retried: Ipopt
        solves that decision (status 'rti_no_descent:ipopt:...').
        """
        w, lam_x, lam_g = x0, lam_x0, lam_g0
        qp_iterations = 0
        status = "rti"
        for _ in range(self.scenario.planner.rti_iterations):
            for attempt, rti in enumerate(self._rti_attempts):
                w_new, lam_x_new, lam_g_new, ok, qp_status, its = rti.solve(
                    w, params, lbx, ubx, self._lbg, self._ubg, lam_g=lam_g)
                qp_iterations += max(its, 0)
                if ok:                       # HPIPM's success and a finite (descent) step
                    status = "rti_retry" if attempt > 0 else status
                    lam_x, lam_g = lam_x_new, lam_g_new
                    break
                if qp_status == "no_descent":
                    break                   # a smaller barrier gives the same QP step
            if not ok:
                w, lam_x, lam_g, success, status, iterations = self._nlp_solve(
                    self._solver_warm, x0, lam_x0, lam_g0, lbx, ubx, params)
                kind = "rti_no_descent" if qp_status == "no_descent" else "rti_qp_failed"
                return (w, lam_x, lam_g, success, f"{kind}:ipopt:{status}",
                        qp_iterations + iterations)
            w_new = np.clip(w_new, lbx, ubx)
            tolerance = self.scenario.planner.rti_step_tolerance_m
            converged = tolerance > 0 and float(np.max(np.abs(
                self.layout.trajectory(w_new)[1][:, :2] - self.layout.trajectory(w)[1][:, :2]))) <= tolerance
            w = w_new
            if converged:
                status = "rti_converged" if status == "rti" else status
                break
        return w, lam_x, lam_g, True, status, qp_iterations

    # ------------------------------------------------------------------ reference
    def reference_positions(self, obs: Observation) -> np.ndarray:
        """Waypoints p_j^ref, j = 0..N (N+1 x 2), at arc length s_j along the path:

        clock:     s_j = v_ref (t_k + j dt)
        progress:  s_j = s_0 + v_ref j dt, s_0 = <p_k - start, unit(goal - start)>
        both clipped to [0, |goal - start|]."""
        pl = self.scenario.planner
        ahead = pl.reference_speed_mps * self.dt * np.arange(self.N + 1)
        if pl.reference_indexing == "progress":
            offset = np.array([obs.pose.x_m, obs.pose.y_m]) - self._ref_start
            s0 = float(np.clip(offset @ self._path_unit, 0.0, self._path_length_m))
        else:
            s0 = pl.reference_speed_mps * obs.t_s
        s = np.clip(s0 + ahead, 0.0, self._path_length_m)
        return self._ref_start[None, :] + s[:, None] * self._path_unit[None, :]

    def expected_cnr_dB(self, obs: Observation, x_m: float, y_m: float) -> float:
        """The prediction model's E[gamma] (dB) at (x, y) for the obstacles of ``obs``."""
        return float(self._cnr_fun(x_m, y_m, self._parameters(obs)))

    # ------------------------------------------------------------------ channel model
    def _expected_cnr_dB(self, x, y, obstacle_centres, obstacle_params, lit=None):
        """E[gamma] in dB at (x, y): path loss blended LOS/NLOS by the smooth visibility
        of the obstacles, times ``lit`` (b_0) if given."""
        los_dB, nlos_dB, visibility = self._cnr_parts_dB(x, y, obstacle_centres, obstacle_params, lit)
        return nlos_dB + visibility * (los_dB - nlos_dB)

    def _cnr_parts_dB(self, x, y, obstacle_centres, obstacle_params, lit=None):
        """(LOS CNR, NLOS CNR, smooth visibility in [0, 1]) at (x, y), expected gain
        (services/channel/physics.py)."""
        ch = self.scenario.channel
        bs_x, bs_y = self.scenario.base_station.position
        ex, ey = x - bs_x, y - bs_y
        d2 = ca.fmax(ex * ex + ey * ey, ch.min_distance_m ** 2)
        los_dB, nlos_dB = physics.cnr_dB_of_log10_distance(0.5 * ca.log10(d2), ch)
        visibility = 1.0 if lit is None else lit
        sharpness = self.scenario.planner.los_sharpness_per_m
        for (cx, cy), (radius, active) in zip(obstacle_centres, obstacle_params):
            # The distance from the obstacle centre to the segment BS -> robot (not the
            # line: an obstacle behind the robot or behind the BS does not block).
            blocked = physics.smooth_blocking(ex, ey, d2, cx - bs_x, cy - bs_y, radius,
                                              sharpness, _SEGMENT_EPS_M)
            visibility = visibility * (1.0 - active * blocked)
        return los_dB, nlos_dB, visibility

    def _power_constants(self):
        ch = self.scenario.channel
        # c > 0 of P_T = (2^(R/B) - 1) c / gamma, and B in GHz (the NLP's rates are Gbps).
        return physics.mqam_constant(ch), ch.bandwidth_MHz / 1000.0

    def _tx_power_W(self, rate_Gbps, cnr_dB):
        return physics.tx_power_W_expr(rate_Gbps, cnr_dB, self.scenario.channel)

    def _rate_max_power_Gbps(self, cnr_dB):
        return physics.rate_max_power_Gbps_expr(cnr_dB, self.scenario.channel)

    # ------------------------------------------------------------------ NLP
    def _build_nlp(self) -> None:
        """The problem, its row bounds and the solvers for it, once per problem and process
        (_BUILT): a later planner of the same problem takes the built solvers, with their
        buffered inputs cleared, so that it starts exactly as a new one would."""
        key = _problem_key(self.scenario)
        built = _BUILT.get(key)
        if built is None:
            self._build_nlp_now()
            built = _BUILT[key] = {name: getattr(self, name) for name in _BUILT_ATTRS
                                   if hasattr(self, name)}
            while len(_BUILT) > _BUILT_MAX:
                _BUILT.popitem(last=False)
            return
        _BUILT.move_to_end(key)
        for name, value in built.items():
            setattr(self, name, value)
        for call in (self._solver_cold, self._solver_warm,
                     *(c for attempt in getattr(self, "_rti_attempts", ()) for c in attempt.calls())):
            call.reset()

    def _build_nlp_now(self) -> None:
        w = ca.SX.sym("w", self.layout.n_w)
        p = ca.SX.sym("p", self.params.n_p)
        problem = self._problem(w, p)
        self._lbg, self._ubg = self.rows.bounds(*self._row_bounds())
        nlp = {"x": w, "p": p, "f": problem.cost, "g": problem.g}
        # E[gamma] in dB at a point for the obstacles of p at j = 0 (diagnostics, tests).
        px, py = ca.SX.sym("x"), ca.SX.sym("y")
        obstacles = [self.params.obstacle(p, o) for o in range(self.n_obs)]
        centres, params_o = _predicted_obstacles(obstacles, 0, self.dt)
        self._cnr_fun = ca.Function("expected_cnr_dB", [px, py, p],
                                    [self._expected_cnr_dB(px, py, centres, params_o)])
        # J(w, p), its quadratic and its power part (analysis: objective(),
        # experiments/retreat.py).
        self._objective_fun = ca.Function("nmpc_objective", [w, p], [
            problem.cost, problem.quad_cost, problem.power_cost])
        self._build_solvers(nlp, problem, w, p)

    def _build_solvers(self, nlp: dict, problem: "_Problem", w, p) -> None:
        """Ipopt (cold and warm) for the NLP; for 'sqp_rti' also the Gauss-Newton QP step."""
        pl = self.scenario.planner
        jit = pl.jit
        ipopt_base, ipopt_warm = ipopt_options(pl)
        cost, quad_cost, g = problem.cost, problem.quad_cost, problem.g
        gn_residuals, gn_weights = problem.gn_residuals, problem.gn_weights
        if jit:
            # The oracle's derivative functions (nlp_f, nlp_g, nlp_grad_f, nlp_jac_g,
            # nlp_hess_l) as C, compiled once per problem (cached by the hash of the code).
            probe = ca.nlpsol("nmpc_probe", "ipopt", nlp, ipopt_base)
            source = probe.generate_dependencies("nmpc_nlp.c", {"with_header": False})
            nlp_src = open(source).read() if os.path.exists(source) else None
            if os.path.exists(source):
                os.remove(source)
            nlp_input = solvers.compiled_library_from_source("nmpc_nlp", nlp_src)
        else:
            nlp_input = nlp
        self._solver_cold = solvers.BufferedCall(ca.nlpsol("nmpc_cold", "ipopt", nlp_input,
                                                           ipopt_base))
        self._solver_warm = solvers.BufferedCall(ca.nlpsol("nmpc_warm", "ipopt", nlp_input,
                                                           ipopt_warm))
        if self.solver_kind == "sqp_rti" and self.is_energy:
            self._rti_attempts = self._convexified_sqp_steps(problem, w, p, jit)
        elif self.solver_kind == "sqp_rti":
            # Gauss-Newton Hessian: the quadratic cost exactly, delta P_T through its convex
            # outer exp(r_j) (r_j = R_j ln2 / B - gamma_dB,j ln10/10: J' e^r J >= 0), no
            # constraint curvature; plus a small diagonal so HPIPM's Riccati stays regular.
            H = ca.hessian(quad_cost, w)[0]
            if gn_residuals:
                r = ca.vertcat(*gn_residuals)
                Jr = ca.jacobian(r, w)
                wts = ca.DM(gn_weights) * ca.exp(r)
                H = H + ca.mtimes(Jr.T, ca.mtimes(ca.diag(wts), Jr))
            H = H + _RTI_REGULARISATION * ca.SX.eye(self.n_w)
            qp_data = ca.Function("nmpc_rti_data", [w, p],
                                  [H, ca.gradient(cost, w), g, ca.jacobian(g, w)])
            if jit:
                lib = solvers.compiled_library("nmpc_rti", [qp_data])
                qp_data = ca.external("nmpc_rti_data", lib)
            # HPIPM started at mu0 = 1e5 and stopped at residuals of 1e-4 (its 'speed'
            # defaults: mu0 = 10, 1e-6 / 1e-8): the QP is the local model of one SQP step,
            # so it need not be solved more exactly than the NLP (planner.solver_tolerance),
            # and with the loose exit a large mu0 (the fake bounds at +-inf = 1e4 put the
            # complementarity at that scale) lets HPIPM centre in a few steps.
            # abs_form: HPIPM's absolute formulation (its 'speed_abs' mode has it), which
            # solves for the next iterate instead of the step and checks only the
            # complementarity at exit, with the residual limits above otherwise unused:
            # fewer QP iterations, and u_0 within what the NLP tolerance allows anyway.
            # (Measured: benchmarks/NOTES.md "Real-time iteration (sqp_rti)".)
            hpipm = hpipm_options(pl)
            # A QP that HPIPM cannot finish is retried from mu0 = 1e4 before the step falls
            # back to Ipopt: the retry costs milliseconds, the Ipopt fallback from the poor
            # warm start the QP failed from can take more than a cycle (benchmarks/NOTES.md
            # "Real-time iteration (sqp_rti)").
            self._rti_attempts = (solvers.RtiStep(qp_data, hpipm, inf=1e4),
                                  solvers.RtiStep(qp_data, {**hpipm, "mu0": 1e4}, inf=1e4))


    def _convexified_sqp_steps(self, problem: "_Problem", w, p, jit: bool):
        """energy_nmpc's real-time iteration: exact-Hessian SQP steps with the Lagrangian's
        stage blocks made positive definite and a merit line search
        (solvers.ConvexifiedSqpStep), and its retry from a smaller barrier."""
        lam_g = ca.SX.sym("lam_g", self.n_g)
        H = ca.hessian(problem.cost + ca.dot(lam_g, problem.g), w)[0]
        n_stage = self.layout.n_stage
        blocks = [(j * n_stage, (j + 1) * n_stage) for j in range(self.N)]
        blocks.append((self.N * n_stage, self.n_w))
        entries = ca.vertcat(*[ca.vec(ca.densify(H[a:b, a:b])) for a, b in blocks])
        hessian = ca.Function("nmpc_sqp_hessian", [w, p, lam_g], [entries],
                              ["w", "p", "lam_g"], ["h"])
        qp_data = ca.Function("nmpc_sqp_data", [w, p], [ca.gradient(problem.cost, w), problem.g,
                                                       ca.jacobian(problem.g, w)])
        lbg, ubg = ca.SX.sym("lbg", self.n_g), ca.SX.sym("ubg", self.n_g)
        violation = ca.sum1(ca.fmax(lbg - problem.g, 0) + ca.fmax(problem.g - ubg, 0))
        merit = ca.Function("nmpc_sqp_merit", [w, p, lbg, ubg],
                            [problem.cost + _SQP_MERIT_WEIGHT * violation],
                            ["w", "p", "lbg", "ubg"], ["phi"])
        if jit:
            lib = solvers.compiled_library("nmpc_sqp", [hessian, qp_data, merit])
            hessian, qp_data, merit = (ca.external(f.name(), lib)
                                       for f in (hessian, qp_data, merit))
        hpipm = hpipm_options(self.scenario.planner)
        step = solvers.ConvexifiedSqpStep(hessian, qp_data, merit, blocks, hpipm, 1e4,
                                          _SQP_HESSIAN_MARGIN)
        return step, step.variant(mu0=1e4)

    def _problem(self, w, p) -> "_Problem":
        """The NLP of the module docstring in the symbols w (decision) and p (parameters)."""
        sc, pl = self.scenario, self.scenario.planner
        N, nu, dt, n_obs = self.N, self.nu, self.dt, self.n_obs
        lay, par = self.layout, self.params
        # Stage-structured layout (services/planner/layout.py): decision vector
        # w = [x_0, c_0, x_1, c_1, ..., x_{N-1}, c_{N-1}, x_N] with the state
        # x_j = [z_j, u_{j-1}] (the previous input rides along) and the control
        # c_j = [du_j, slacks_j]: the input applied at stage j is u_j = u_{j-1} + du_j.
        # So the rate limits |u_j - u_{j-1}| <= a dt are bounds on du_j and the input
        # bounds are bounds on the copy of u_j in x_{j+1}: no constraint rows for either
        # (a smaller KKT system, the same optimum). x_0 is a variable fixed by equality
        # rows. Constraint rows: per stage [gap_j (nxa), con_j], with the rows
        # x_0 = (z_k, u_prev) appended to con_0;
        # gap_j = F(x_j, c_j) - x_{j+1}. The buffer and obstacle rows on z_{j+1} are
        # written through f(z_j, u_j), so every row of stage j depends on (x_j, c_j) only.
        # Parameter vector p: z_init, u_prev, reference (2 x N+1), goal, obstacles.
        z_init, u_prev = par.z_init(p), par.previous_input(p)
        ref, goal = par.reference(p, ca.reshape), par.goal(p)
        obstacles = [par.obstacle(p, o) for o in range(n_obs)]

        def state(j):
            return lay.state(w, j)

        def control(j):
            return lay.control(w, j)

        def full_input(u):  # R is a constant psi for the fixed-rate methods
            return u if self.rate_is_free else ca.vertcat(u, self.psi_Gbps)

        def obstacles_at(j):
            return _predicted_obstacles(obstacles, j, dt)

        W = np.array(pl.input_weights)[:nu]
        Wa = np.array(pl.input_rate_weights)[:nu]
        Q, QN = np.array(pl.reference_weights), np.array(pl.reference_terminal_weights)
        Qg, QgN = np.array(pl.goal_weights), np.array(pl.goal_terminal_weights)
        r_safe2 = (sc.safety.r_safe_m + pl.collision_margin_m) ** 2
        psi_Mbps = sc.buffer.psi_Mbps
        c_pow, bandwidth_GHz = self._power_constants()

        def position_cost(pos, j, q_ref, q_goal):
            e_ref = pos - ref[:, j]
            e_goal = pos - goal
            return (q_ref[0] * e_ref[0] ** 2 + q_ref[1] * e_ref[1] ** 2
                    + q_goal[0] * e_goal[0] ** 2 + q_goal[1] * e_goal[1] ** 2)

        quad_cost = 0          # the convex quadratic part (Gauss-Newton Hessian exact)
        other_cost = 0         # power and slack terms
        rb = sc.robot
        rolling_N = 2.0 * rb.friction_mu * rb.mass_kg * rb.gravity_mps2   # N: W per m/s
        time_price_W = par.time_price(p) if self.is_energy else 0.0
        power_cost = ca.SX(0)  # the power terms alone (reported by objective())
        gn_residuals = []      # r_j with delta P_T,j ~ delta c exp(r_j) (for the GN Hessian)
        gn_weights = []
        rows = []
        for j in range(N):
            x, uc = state(j), control(j)
            z, u_before = lay.z(x), lay.previous_input(x)
            du = lay.increment(uc)
            u = u_before + du
            v, omega = u[0], u[1]
            rate = full_input(u)[2]
            pos = z[0:2]

            if self.is_energy:
                # Stage cost: the energy the world counts (a regulariser on du only).
                quad_cost += pl.energy_regularisation * (du[0] ** 2 + du[1] ** 2)
            else:
                # Stage cost l_u + l_z + l_g (+ delta P_T) at j, l_a between u_{j-1} and u_j.
                quad_cost += ca.sum1(W * u ** 2) + position_cost(pos, j, Q, Qg)
                if j >= 1:
                    quad_cost += ca.sum1(Wa * du ** 2)

            # Dynamics f(z_j, u_j), and the gap row of the augmented state.
            f = ca.vertcat(z[0] + v * ca.cos(z[2]) * dt,
                           z[1] + v * ca.sin(z[2]) * dt,
                           z[2] + omega * dt,
                           z[3] + (psi_Mbps - 1000.0 * rate) * dt)
            rows.append(ca.vertcat(f, u) - state(j + 1))

            if self.has_comm:
                centres, params = obstacles_at(j)
                blocked_now = j == 0 and pl.blocked_now_is_nlos
                cnr_dB = self._expected_cnr_dB(pos[0], pos[1], centres, params,
                                               par.lit_now(p) if blocked_now else None)
                # energy_nmpc: the expected transmit energy itself (J); the paper's methods
                # weigh the power by delta.
                weight = dt if self.is_energy else pl.power_weight
                power_j = weight * self._tx_power_W(rate, cnr_dB)
                other_cost += power_j
                power_cost += power_j
                gn_residuals.append(_LN2 * rate / bandwidth_GHz - _LN10_OVER_10 * cnr_dB)
                gn_weights.append(weight * c_pow)
                s_pow = lay.slack(uc, "power")
                rows.append(rate - self._rate_max_power_Gbps(cnr_dB) - s_pow)   # <= 0
                other_cost += pl.power_slack_weight * s_pow
            if self.has_buffer_constraints:
                s_buf = lay.slack(uc, "buffer")
                rows.append(f[3] + s_buf)          # >= 0
                rows.append(f[3] - s_buf)          # <= L_max - m_L
                other_cost += pl.slack_weight * s_buf
            if n_obs > 0:
                s_col = lay.slack(uc, "collision")
                centres, _ = obstacles_at(j + 1)
                for (cx, cy), ob in zip(centres, obstacles):
                    # active = 0 (padding) turns the row into s_col >= 0.
                    d2 = (f[0] - cx) ** 2 + (f[1] - cy) ** 2
                    rows.append(ob[5] * (d2 - r_safe2) + s_col)   # >= 0
                other_cost += pl.collision_slack_weight * s_col
            if self.is_energy:
                other_cost += self._motion_power_W(u, u_before, rolling_N) * dt
                # The price of time, while the goal is not reached at stage j + 1.
                other_cost += time_price_W * dt * self._not_arrived(f[0:2], goal)
            if j == 0:
                rows.append(x - ca.vertcat(z_init, u_prev[:nu]))   # x_0 fixed
        if self.is_energy:
            x_N = state(N)
            pos_N, v_N = lay.z(x_N)[0:2], lay.previous_input(x_N)[0]
            d_N = self._remaining_m(pos_N, goal)
            other_cost += self._cost_to_go(d_N, v_N, rolling_N, time_price_W)
        else:
            quad_cost += position_cost(state(N)[0:2], N, QN, QgN)
        cost = quad_cost + other_cost

        g = ca.vertcat(*rows)
        assert g.shape[0] == self.rows.n_g
        return _Problem(cost=cost, quad_cost=quad_cost, power_cost=power_cost, g=g,
                        gn_residuals=gn_residuals, gn_weights=gn_weights)


    # ------------------------------------------------------------------ energy_nmpc
    #: Smoothing lengths of the cost-to-go (m): the distance to the goal region, and the
    #: goal-reached indicator of the price of time.
    _GOAL_SMOOTHING_M = 0.05

    def _motion_power_W(self, u, u_before, rolling_N):
        """The world's motion power (services/world/energy.py) of input u after u_before,
        its kinks smoothed (SMOOTH_*: an over-estimate by at most (m + I) e_p / 2 +
        3 N e_v / 2 W)."""
        rb, dt = self.scenario.robot, self.dt
        e_p, e_v = SMOOTH_POWER_M2PS3, SMOOTH_SPEED_MPS
        positive = lambda x: 0.5 * (x + ca.sqrt(x ** 2 + e_p ** 2))  # noqa: E731
        size = lambda x: ca.sqrt(x ** 2 + e_v ** 2)  # noqa: E731
        v, omega = u[0], u[1]
        kinetic = rb.mass_kg * positive(v * (v - u_before[0]) / dt)
        turning = rb.inertia_kgm2 * positive(omega * (omega - u_before[1]) / dt)
        a, b = size(v), size(rb.half_axle_m * omega)
        rolling = rolling_N * 0.5 * (a + b + ca.sqrt((a - b) ** 2 + e_v ** 2))
        return kinetic + turning + rolling

    def _remaining_m(self, pos, goal):
        """max(|p - goal| - goal_tolerance, 0), smoothed over _GOAL_SMOOTHING_M."""
        eps = self._GOAL_SMOOTHING_M
        d = ca.sqrt((pos[0] - goal[0]) ** 2 + (pos[1] - goal[1]) ** 2 + eps ** 2)
        excess = d - self.scenario.robot.goal_tolerance_m
        return 0.5 * (excess + ca.sqrt(excess ** 2 + eps ** 2))

    def _not_arrived(self, pos, goal):
        """~1 while p is outside the goal tolerance, ~0 inside (a logistic over 2 cm)."""
        eps = self._GOAL_SMOOTHING_M
        d = ca.sqrt((pos[0] - goal[0]) ** 2 + (pos[1] - goal[1]) ** 2 + eps ** 2)
        return 0.5 * (1.0 + ca.tanh((d - self.scenario.robot.goal_tolerance_m) / eps))

    def _cost_to_go(self, d, v, rolling_N, time_price_W):
        """V(d, v): the least energy from the horizon's end to the goal, d metres away at
        speed v, in open space and straight: rolling N d, plus, with the price of time P,
        the cruise v* = max(v, v_opt), v_opt = (P d / m)^(1/3), that minimises the kinetic
        energy of reaching it plus P d / v*:

            V = N d + P d / v                         v >= v_opt
            V = N d + 3/2 m v_opt^2 - 1/2 m v+^2      v <  v_opt   (v+ = max(v, 0))

        (continuous with its first derivative at v = v_opt). Braking recovers nothing,
        so a faster robot keeps its speed. With P = 0, V = N d."""
        m = self.scenario.robot.mass_kg
        # The cube root's slope is infinite at d = 0: its distance is kept eps away from 0.
        # (and the price above 0: the cube root is taken as exp(log(.) / 3))
        v_opt = ((time_price_W + 1e-6) * (d + self._GOAL_SMOOTHING_M) / m) ** (1.0 / 3.0)
        v_pos = 0.5 * (v + ca.sqrt(v ** 2 + 1e-6))
        # One smooth expression of both branches: the cruise speed c = max(v+, v_opt),
        # smoothed over 0.05 m/s, then V = N d + m (c^2 - v+^2) / 2 + P d / c.
        gap = v_pos - v_opt
        cruise = 0.5 * (v_pos + v_opt + ca.sqrt(gap ** 2 + 0.05 ** 2))
        return rolling_N * d + 0.5 * m * (cruise ** 2 - v_pos ** 2) + time_price_W * d / cruise

    def _row_bounds(self) -> tuple[list, list]:
        """Bounds of one stage's rows [gap (= 0), R - R_max_P - s_P <= 0, L + s_L >= 0,
        L - s_L <= L_max - m_L, collision rows >= 0]."""
        inf = np.inf
        lbg_block = [0.0] * self.layout.nx
        ubg_block = [0.0] * self.layout.nx
        if self.has_comm:
            lbg_block += [-inf]; ubg_block += [0.0]
        if self.has_buffer_constraints:
            lbg_block += [0.0, -inf]; ubg_block += [inf, self._buffer_cap_Mb]
        lbg_block += [0.0] * self.n_obs; ubg_block += [inf] * self.n_obs
        return lbg_block, ubg_block

    # ------------------------------------------------------------------ numeric inputs
    def _initial_state(self, obs: Observation) -> np.ndarray:
        return np.array([obs.pose.x_m, obs.pose.y_m, obs.pose.theta_rad, obs.buffer_Mb])

    def _previous_input(self, obs: Observation) -> np.ndarray:
        lc = obs.last_command
        return np.array([lc.v_mps, lc.omega_radps, lc.rate_Mbps / 1000.0])

    def _parameters(self, obs: Observation) -> np.ndarray:
        pl = self.scenario.planner
        # The wider shadow margin compensates the Gauss-Newton steps only (energy_nmpc's
        # exact-Hessian steps did worse with it: benchmarks/NOTES.md).
        gauss_newton = self.solver_kind == "sqp_rti" and not self.is_energy
        margin = pl.blocking_margin_m + (pl.rti_extra_blocking_margin_m if gauss_newton else 0.0)
        obstacles = sorted(obs.obstacles, key=lambda o: (
            (o.x_m - obs.pose.x_m) ** 2 + (o.y_m - obs.pose.y_m) ** 2, o.id))
        # The NLP has one slot per scenario obstacle: keep the nearest, fill the rest
        # with inactive slots (active = 0 switches their rows and their shadow off; the
        # position, 1 km away, only keeps the arithmetic tame).
        obstacle_rows = []
        for o in range(self.n_obs):
            if o < len(obstacles):
                ob = obstacles[o]
                obstacle_rows.append([ob.x_m, ob.y_m, ob.vx_mps, ob.vy_mps,
                                      ob.radius_m + margin, 1.0])
            else:
                obstacle_rows.append([obs.pose.x_m + 1e3, obs.pose.y_m, 0.0, 0.0, 0.0, 0.0])
        # b_0 from every observed person, not only the n_obs nearest slots.
        los_now = line_of_sight(obs.pose.x_m, obs.pose.y_m, self.scenario.base_station.position,
                                obs.obstacles)
        return self.params.pack(self._initial_state(obs), self._previous_input(obs),
                                self.reference_positions(obs), self._goal, obstacle_rows,
                                1.0 if los_now else 0.0,
                                self.time_price_W(obs) if self.is_energy else None)

    def time_price_W(self, obs: Observation) -> float:
        """energy_nmpc's price of time for this decision: robot.idle_power_W plus
        planner.energy_time_price_W, plus, with an arrival target T* (planner.
        energy_arrival_s > 0), the price at which the cost-to-go's best cruise speed is the
        one that arrives on time: v_opt = (P d / m)^(1/3) = d / (T* - t) gives
        P = m d^2 / (T* - t)^3 (d: the distance left). Behind its schedule the price rises,
        ahead of it it falls."""
        sc, pl = self.scenario, self.scenario.planner
        price = sc.robot.idle_power_W + pl.energy_time_price_W
        if pl.energy_time_knob == "arrival":
            d = max(math.hypot(obs.pose.x_m - self._goal[0], obs.pose.y_m - self._goal[1])
                    - sc.robot.goal_tolerance_m, 0.0)
            left = max(pl.energy_arrival_s - obs.t_s, self.dt)
            price += sc.robot.mass_kg * d ** 2 / left ** 3
        return price

    def _pin_motion(self, lbx, ubx, obs: Observation, motion: tuple) -> None:
        v_prev, w_prev = obs.last_command.v_mps, obs.last_command.omega_radps
        for j, (v, w) in enumerate(zip(*motion)):
            v = min(max(v, v_prev - self.input_step[0], self.input_lo[0]),
                    v_prev + self.input_step[0], self.input_hi[0])
            w = min(max(w, w_prev - self.input_step[1], self.input_lo[1]),
                    w_prev + self.input_step[1], self.input_hi[1])
            for i, value in ((0, v), (1, w)):
                lbx[self.layout.input_copy_index(j, i)] = ubx[self.layout.input_copy_index(j, i)] = value
            v_prev, w_prev = v, w

    def _variable_bounds(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        x_min, x_max, y_min, y_max = self.scenario.workspace
        px, py = obs.pose.x_m, obs.pose.y_m
        outside = max(x_min - px, px - x_max, y_min - py, py - y_max, 0.0)
        if outside > 0.0:
            # Already outside (e.g. after a safety intervention): widen the box by how far
            # out it is plus the distance needed to stop, so the problem stays feasible.
            v_prev = abs(obs.last_command.v_mps)
            widen = outside + v_prev * self.dt + v_prev ** 2 / (2 * self.scenario.robot.accel_max_mps2)
            x_min, x_max, y_min, y_max = x_min - widen, x_max + widen, y_min - widen, y_max + widen
        inf, n_slack = np.inf, len(self.layout.slacks)
        # x_j = [z_j, u_{j-1}]: the workspace and the input bounds; c_j = [du_j, slacks_j]:
        # the rate limits and s >= 0.
        x_lo = [x_min, y_min, -inf, -inf] + list(self.input_lo[:self.nu])
        x_hi = [x_max, y_max, inf, inf] + list(self.input_hi[:self.nu])
        c_lo = list(-self.input_step[:self.nu]) + [0.0] * n_slack
        c_hi = list(self.input_step[:self.nu]) + [inf] * n_slack
        return self.layout.bounds(x_lo, x_hi, c_lo, c_hi)

    def _rollout(self, z0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """States z_1..z_N for an input sequence (numpy twin of f)."""
        states = np.empty((len(inputs), NZ))
        z = z0.copy()
        psi = self.scenario.buffer.psi_Mbps
        for j, u in enumerate(inputs):
            rate_Mbps = u[2] * 1000.0 if self.rate_is_free else psi
            z = np.array([z[0] + u[0] * math.cos(z[2]) * self.dt,
                          z[1] + u[0] * math.sin(z[2]) * self.dt,
                          z[2] + u[1] * self.dt,
                          z[3] + (psi - rate_Mbps) * self.dt])
            states[j] = z
        return states

    def _cold_guess(self, obs: Observation) -> np.ndarray:
        """Start of a cold solve: track the reference within the input and rate limits.

        Dynamics-exact (states rolled out from the measured state), the rate held. Closer
        to the solution than standing still, so fewer iterations in the nonconvex problem.
        """
        u = np.clip(self._previous_input(obs), self.input_lo, self.input_hi)
        u = np.array([u[0], u[1], u[2] if self.rate_is_free else self.psi_Gbps])
        ref = self.reference_positions(obs)
        z = self._initial_state(obs)
        inputs = np.empty((self.N, self.nu))
        for j in range(self.N):
            # Head for the waypoint two steps ahead; slow down when pointing away from it.
            tx, ty = ref[min(j + 2, self.N)] - z[:2]
            heading_error = math.atan2(ty, tx) - z[2]
            heading_error = math.atan2(math.sin(heading_error), math.cos(heading_error))
            distance = math.hypot(tx, ty)
            v_want = min(self.scenario.planner.reference_speed_mps, distance / (2 * self.dt))
            v_want *= max(math.cos(heading_error), 0.0)
            want = np.array([v_want, heading_error / self.dt, u[2]])
            u = np.clip(want, u - self.input_step, u + self.input_step)
            u = np.clip(u, self.input_lo, self.input_hi)
            inputs[j] = u[:self.nu]
            z = self._rollout(z, inputs[j:j + 1])[0]
        z0 = self._initial_state(obs)
        return self.layout.stack(z0, self._previous_input(obs)[:self.nu], inputs,
                                 self._rollout(z0, inputs))

    def _shifted_guess(self, w, lam_x, lam_g):
        """The next step's primal-dual start: every block one stage earlier (services/
        planner/layout.py), the last input repeated and the state extended by f."""
        step = lambda z, u: self._rollout(z, u[None, :])[0]  # noqa: E731
        return (self.layout.shift_primal(w, step), self.layout.shift_bound_multipliers(lam_x),
                self.rows.shift_multipliers(lam_g))

    def _braking_input(self, obs: Observation) -> np.ndarray:
        """Decelerate and stop turning as fast as allowed; keep the previous rate."""
        u_prev = self._previous_input(obs)
        return np.array([0.0, 0.0, u_prev[2]])[:self.nu]

    def _clipped_command(self, u0: np.ndarray, obs: Observation,
                         deadband_Mbps: float | None = None) -> Command:
        """u_0 within the bounds and within one rate-limit step of the last command; a rate
        below ``deadband_Mbps`` (default planner.rate_deadband_Mbps) is sent as 0."""
        u_prev = self._previous_input(obs)
        u = np.array([u0[0], u0[1], u0[2] if self.rate_is_free else self.psi_Gbps])
        lo = np.maximum(self.input_lo, u_prev - self.input_step)
        hi = np.minimum(self.input_hi, u_prev + self.input_step)
        if deadband_Mbps is None:
            deadband_Mbps = self.scenario.planner.rate_deadband_Mbps
        deadband_Gbps = deadband_Mbps / 1000.0
        if self.rate_is_free and u[2] < deadband_Gbps:
            u[2] = 0.0
            # Stopping is always allowed: ramping down, the rate limit's floor R_prev - dR
            # lies a solver residue above 0 (R_prev = 100.001 Mbps gives 0.001 Mbps), and
            # clipping to it would send what the deadband is there to zero.
            if lo[2] < deadband_Gbps:
                lo[2] = 0.0
        # An empty interval (previous input out of bounds) resolves to the bounds.
        u = np.clip(np.clip(u, lo, np.maximum(lo, hi)), self.input_lo, self.input_hi)
        rate_Mbps = float(u[2] * 1000.0) if self.rate_is_free else self.scenario.buffer.psi_Mbps
        return Command(v_mps=float(u[0]), omega_radps=float(u[1]), rate_Mbps=rate_Mbps)
