"""`offline_optimum`: the clairvoyant reference, one optimal-control problem over the whole
mission, solved before the run from several warm starts.

A reference policy beyond the paper: what a planner could do that knows in advance what
no online method knows, the obstacles' trajectories c_o(k) as the world will move them
(their seeded random walk included: it does not depend on the robot; docs/model.md) and
the fading the world will draw at each step. It must arrive by step K and deliver at least
as much as its target says (its final buffer L_K at most the target); by default K and the
target are the proposed run's (planner.offline_arrival_s = 0; orchestrator/
offline_targets.py), so that it shows what the proposed NMPC leaves on the table on the
same terms. It is a local optimum of a nonconvex problem, not a bound: the bound is the
summary's energy_floor_J (orchestrator/floor.py).

Problem (stages k = 0..K-1, z = [x, y, theta, L], u = [v, omega, R], R in Gbps):

    min   sum_k ( m e^a_k + I e^b_k + 2 mu m g e^r_k ) dt  +  sum_k P_T(R_k, gamma_k(p_k)) dt
          + REGULARISATION sum_k |(v, omega)_k - (v, omega)_{k-1}|^2
    s.t.  z_{k+1} = f(z_k, u_k)                                 (the world's Euler step)
          e^a_k >= v_k (v_k - v_{k-1}) / dt,  e^a_k >= 0         (epigraph of m max(v a, 0))
          e^b_k >= omega_k (omega_k - omega_{k-1}) / dt, e^b_k >= 0
          e^r_k >= +-v_k, e^r_k >= +-b omega_k                  (epigraph of max(|v|, |b omega|))
          u_min <= u_k <= u_max,  |u_k - u_{k-1}| <= du_max     (u_{-1} = [0, 0, psi])
          under power policy 'clip': the radio sends S_k <= R_k, S_k <= R^P_max(gamma_k(p_k))
          (the world's min), and S_k replaces R_k in the buffer and in P_T
          0 <= L_k <= L_max - m_L,   L_K + sum_k o_k <= min(L_K^target, L_max - m_L) + O^target + s,
          s >= 0, cost DELIVERY_PENALTY s (delivered at least as much)
          o_k >= 0, sum_k o_k <= O^target + e, e >= 0, cost DELIVERY_PENALTY e
                    (overflow, subtracted from L_{k+1}; only when the target run lost
                    O^target > 0: the excess e keeps the problem feasible where the
                    model's wider shadows leave no plan that loses no more)
          |p_k - c_o(k)|^2 >= (r_safe + m_c + EXTRA_CLEARANCE_M)^2,  p_k in the workspace   (k >= 1)
                    (once more without EXTRA_CLEARANCE_M if no start converges: solve)
          |p_k - goal| >= goal_tolerance + m_a (k < K),  |p_K - goal| <= goal_tolerance - m_a

A constant idle power (robot.idle_power_W) adds idle_power_W K dt to the objective: a
constant at a fixed K, so it changes no plan; the time knob of this reference is K itself.

Under the default power policy 'report' the proposed method may send above P_max and pays
the energy (a power violation); the reference is held to the same terms, so above P_max is
priced, not forbidden (with it forbidden, a proposed run that sent through a shadow could
not be matched: measured, the problem failed in 10 of 20 random scenarios). Under 'clip'
the radio cannot exceed P_max and the constraint holds. The slack s keeps the problem
feasible when the delivery cannot be matched; it is priced far above any energy, so it is
zero whenever the target can be met, and the run's status says when it was not; the
same holds for the excess loss e (status 'lost_X_Mb_more').

The epigraph variables make the motion energy, the paper's Pioneer model with its max()
terms, exact at the optimum without smoothing it. gamma_k(p) is the NMPC's prediction model
(expected path gain, smooth LOS blend with the same blocking margin) with a sharper blend
(LOS_SHARPNESS_PER_M = 60 per m against the NMPC's 20), plus the world's fading draw of
step k for the LOS and the NLOS state, blended alike; P_T and R^P_max are the NMPC's
expressions (services/planner/nmpc.py).

Warm starts (``STARTS``): the problem is nonconvex, so where Ipopt ends depends on where
it starts. It is solved from each of: the proposed NMPC's own closed loop against the same
obstacle trajectories (no fading, no filter; standing still once at the goal), the
straight line, a via point VIA_OFFSET_M to either side of its midpoint, the best
fixed-rate plan that arrives by step K (services/planner/fixed_rate.py), and waiting, then
driving straight at WAIT_THEN_GO_SPEED_MPS; each motion timed to arrive at step K (a
longer wait where it would arrive early), its rate constant to reach the delivery target.
Of the converged plans the one that would cost least in the world (``world_energy_J``:
the exact line of sight, the fading draws, the world's transmit and buffer rules) is kept;
the planner's status names the start that won and what each start gave.

In the run, the plan is followed with a trajectory-tracking feedback (zero when the robot
is on the plan) so that the obstacles' noise and any safety-filter correction do not leave
it off its path; after step K it heads for the goal at low speed.
"""

from __future__ import annotations

import dataclasses
import math
import time

import casadi as ca
import numpy as np

from services import threads
from services.channel.model import ChannelModel
from services.planner import fixed_rate
from services.planner.nmpc import NmpcPlanner
from services.settings import Scenario
from services.types import Command, Observation, Obstacle, PlannerOutput, Pose
from services.world.core import WorldCore
from services.world.energy import motion_energy_J

#: Gains of the tracking feedback (Kanayama et al. 1990): along-track (1/s), cross-track
#: (1/m^2 per m/s) and heading (1/m per m/s, as omega = ... + v_r (k_y e_y + k_th sin e_th)).
TRACK_GAIN_X, TRACK_GAIN_Y, TRACK_GAIN_THETA = 1.0, 4.0, 2.0
#: Cost per Mb of delivery short of the target (J per Mb, far above any energy per Mb).
DELIVERY_PENALTY = 1e4
#: After the plan ends short of the goal: head for it at this speed.
FINISH_SPEED_MPS = 0.3
#: A tiny cost on input changes keeps the problem's degenerate directions (e.g. omega
#: while v = 0) well-posed; it adds at most ~1e-3 J-equivalent to the objective.
REGULARISATION = 1e-4
#: Clearance beyond the NMPC's r_safe + collision_margin_m: an optimum of energy hugs its
#: constraints, and on the filter's own boundary (r_safe + safety.margin_m) the HOCBF
#: corrects every step it approaches, which moves the robot off its plan.
EXTRA_CLEARANCE_M = 0.05
#: m_a: outside goal_tolerance_m + m_a before step K and inside goal_tolerance_m - m_a at
#: K, so that a few millimetres off the plan do not end the run a step early or late. The
#: last step must then cover 2 m_a, i.e. arrive at >= 2 m_a / dt = 0.2 m/s; wider margins
#: force a dash the proposed run does not make (it creeps in at 0.1-0.4 m/s): with 3 cm
#: outside and half the tolerance inside, the bound had to arrive at 1.05 m/s, which cost
#: it kinetic energy and made the problem infeasible in two random scenarios.
ARRIVAL_MARGIN_M = 0.01
#: Planned rates below this are sent as 0. Not the NMPC's 1 Mbps (planner.rate_deadband_Mbps,
#: sized for its 1e-4-tolerance residues): this plan is solved to 1e-8 (residues ~1e-5
#: Mbps) and followed open loop, so its small rates are real delivery. Zeroed at 1 Mbps they
#: left the bound up to 1.2 Mb short of the proposed run's delivery (Scenario 1, seeds 4,
#: 19, 20; 2026-12-21).
PLAN_RATE_DEADBAND_MBPS = 1e-3
#: Slope of the LOS blend in this problem (the NMPC's planner.los_sharpness_per_m is 20):
#: solved once, offline, it can afford a blend closer to the world's hard LOS/NLOS.
LOS_SHARPNESS_PER_M = 60.0


def obstacle_trajectories(scenario: Scenario, steps: int) -> list[tuple[Obstacle, ...]]:
    """The obstacles at steps 0..``steps`` as the world will move them: c_o(k+1) = c_o(k) +
    v_o dt + w_k with the world's own seeded draws (services/world/core.py). The obstacles'
    motion does not depend on the robot, so a clairvoyant planner can know it."""
    world = WorldCore(scenario)
    state = world.initial_state()
    out = [state.obstacles]
    for _ in range(steps):
        state = world.advance(state, Command(0.0, 0.0, 0.0), 0.0)
        out.append(state.obstacles)
    return out


def proposed_rollout(scenario: Scenario, obstacles: list) -> tuple[np.ndarray, np.ndarray]:
    """The proposed NMPC in closed loop against the given obstacle trajectories, without
    fading or safety filter, for len(obstacles) - 1 steps (states z_0..z_K, inputs
    u_0..u_{K-1} with R in Mbps; at the goal it stands still)."""
    steps = len(obstacles) - 1
    proposed = scenario.replace(planner=dataclasses.replace(scenario.planner, method="proposed"))
    nmpc = NmpcPlanner(proposed)
    sc, dt = scenario, scenario.dt_s
    psi = sc.buffer.psi_Mbps
    x, y, th = sc.robot.start
    buffer = sc.buffer.initial_Mb
    last = Command(0.0, 0.0, psi)
    gx, gy = sc.robot.goal
    states, inputs = [[x, y, th, buffer]], []
    for k in range(steps):
        if math.hypot(x - gx, y - gy) <= 0.5 * sc.robot.goal_tolerance_m:
            cmd = Command(0.0, 0.0, 0.0)
        else:
            obs = Observation(step=k, t_s=k * dt, pose=Pose(x, y, th), buffer_Mb=buffer,
                              last_command=last, obstacles=obstacles[k])
            cmd = nmpc.make_step(obs).command
        rate = min(cmd.rate_Mbps, (buffer + psi * dt) / dt)
        x, y, th = (x + cmd.v_mps * math.cos(th) * dt, y + cmd.v_mps * math.sin(th) * dt,
                    th + cmd.omega_radps * dt)
        buffer = min(max(buffer + (psi - rate) * dt, 0.0), sc.buffer.max_Mb)
        last = Command(cmd.v_mps, cmd.omega_radps, rate)
        states.append([x, y, th, buffer])
        inputs.append([cmd.v_mps, cmd.omega_radps, rate])
    return np.array(states), np.array(inputs)


@dataclasses.dataclass(frozen=True)
class OfflinePlan:
    states: np.ndarray      # z_0..z_K (K+1 x 4), buffer in Mb
    inputs: np.ndarray      # u_0..u_{K-1} (K x 3), R in Mbps
    expected_J: float       # the objective: motion + expected communication energy
    success: bool
    status: str
    solve_ms: float
    cost_J: float = math.inf   # the objective with its penalties (what the starts are ranked by)
    start: str = "proposed"    # the warm start it was solved from
    tried: tuple = ()          # (start, cost_J or None if not converged) of every start


#: The warm starts, in the order they are solved (module docstring, "Warm starts").
STARTS = ("proposed", "straight", "via_left", "via_right", "fixed_rate", "wait_then_go")
#: The via points' offset to either side of the straight path's midpoint [m].
VIA_OFFSET_M = 1.5
#: wait_then_go drives straight at this speed after its wait.
WAIT_THEN_GO_SPEED_MPS = 0.8


def _with_rates(scenario: Scenario, xyth: np.ndarray, vw: np.ndarray,
                final_buffer_Mb: float) -> tuple[np.ndarray, np.ndarray]:
    """A motion's states and inputs with a constant rate that brings the buffer from L_0 to
    the target by the last step (within the rate and buffer limits)."""
    sc = scenario
    K, dt, psi = len(vw), sc.dt_s, sc.buffer.psi_Mbps
    cap_Mb = max(sc.buffer.max_Mb - sc.planner.buffer_margin_Mb, 0.0)
    target = min(final_buffer_Mb, cap_Mb)
    rate = float(np.clip(psi + (sc.buffer.initial_Mb - target) / (K * dt), 0.0, sc.channel.rate_max_Mbps))
    buffer = np.clip(sc.buffer.initial_Mb + (psi - rate) * dt * np.arange(K + 1), 0.0, cap_Mb)
    return np.column_stack([xyth, buffer]), np.column_stack([vw, np.full(K, rate)])


def _arriving_at(scenario: Scenario, steps: int, plans: fixed_rate.Plans) -> fixed_rate.Plans | None:
    """Of several plans (speeds of one path), the slowest that arrives by ``steps``, with
    its wait lengthened so that it arrives at ``steps`` (None if none arrives in time)."""
    sc = scenario.replace(planner=dataclasses.replace(scenario.planner, fixed_rate_arrival_cap_s=0.0),
                          max_duration_s=steps * scenario.dt_s)
    _, result = fixed_rate.search(sc, plans, prune=False)
    arrival = np.where(result["arrival_step"] >= 0, result["arrival_step"], np.iinfo(int).max)
    fits = np.flatnonzero(arrival <= steps)
    if not len(fits):
        return None
    i = int(fits[np.argmax(arrival[fits])])
    return fixed_rate.Plans(wait_s=plans.wait_s[i:i + 1] + (steps - arrival[i]) * scenario.dt_s,
                            via_xy=plans.via_xy[i:i + 1], speed_mps=plans.speed_mps[i:i + 1])


def warm_starts(scenario: Scenario, steps: int, final_buffer_Mb: float,
                obstacles: list) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every warm start of STARTS that exists for this mission (module docstring)."""
    sc, rb = scenario, scenario.robot
    start, goal = np.array(rb.start[:2], float), np.array(rb.goal, float)
    mid = (start + goal) / 2.0
    normal = np.array([-(goal - start)[1], (goal - start)[0]]) / max(float(np.hypot(*(goal - start))), 1e-9)
    speeds = np.round(np.arange(0.05, rb.v_max_mps + 1e-9, 0.01), 3)
    starts = {"proposed": proposed_rollout(sc, obstacles)}

    def path(via, wait=0.0, speed=None):
        v = speeds if speed is None else np.array([speed])
        return fixed_rate.Plans(wait_s=np.full(len(v), wait), via_xy=np.repeat(via[None, :], len(v), 0),
                                speed_mps=v)

    motions = {"straight": path(mid), "via_left": path(mid + VIA_OFFSET_M * normal),
               "via_right": path(mid - VIA_OFFSET_M * normal),
               "wait_then_go": path(mid, speed=WAIT_THEN_GO_SPEED_MPS)}
    capped = sc.replace(planner=dataclasses.replace(sc.planner, fixed_rate_arrival_cap_s=steps * sc.dt_s))
    best, _ = fixed_rate.best_plan(capped)
    if best is not None:
        motions["fixed_rate"] = best
    for name in STARTS:
        if name not in motions:
            continue
        plan = _arriving_at(sc, steps, motions[name])
        if plan is None:
            continue
        xyth, vw = fixed_rate.trajectory(sc, plan, steps)
        starts[name] = _with_rates(sc, xyth, vw, final_buffer_Mb)
    return {name: starts[name] for name in STARTS if name in starts}


def world_energy_J(scenario: Scenario, plan: OfflinePlan, obstacles: list,
                   final_buffer_Mb: float, lost_Mb: float) -> float:
    """What ``plan`` would cost if the world applied its inputs as planned: the Pioneer
    motion energy of its (v, omega), the transmit energy of its rates (after the run's
    deadband) over the exact line of sight and the seed's own fading draws, under the
    world's transmit and buffer rules, plus idle power; with DELIVERY_PENALTY per Mb that
    it would deliver short of its target or lose beyond it. The starts' plans are ranked
    by it: the problem's own objective sees the smooth shadow model and no fades, so the
    plan it ranks first can send into a fade the world draws (Scenario 1, seed 2)."""
    sc, dt = scenario, scenario.dt_s
    channel = ChannelModel(sc)
    psi, cap_Mb = sc.buffer.psi_Mbps, sc.buffer.max_Mb
    buffer, lost, comm = sc.buffer.initial_Mb, 0.0, 0.0
    K = len(plan.inputs)
    for k in range(K):
        x, y, th, _ = plan.states[k]
        rate = plan.inputs[k, 2] if plan.inputs[k, 2] >= PLAN_RATE_DEADBAND_MBPS else 0.0
        link = channel.link(k, Pose(float(x), float(y), float(th)), obstacles[k])
        tx = channel.transmit(link, float(rate), buffer)
        comm += tx.tx_power_W * dt
        buffer += (psi - tx.rate_sent_Mbps) * dt
        lost += max(buffer - cap_Mb, 0.0)
        buffer = min(max(buffer, 0.0), cap_Mb)
    motion = motion_energy_J(list(plan.inputs[:, 0]), list(plan.inputs[:, 1]), sc.robot, dt)
    short = max(buffer + lost - (min(final_buffer_Mb, cap_Mb) + lost_Mb), 0.0)
    return motion + comm + sc.robot.idle_power_W * K * dt + DELIVERY_PENALTY * short


def solve(scenario: Scenario, steps: int, final_buffer_Mb: float,
          lost_Mb: float = 0.0) -> OfflinePlan:
    """The whole-mission problem of the module docstring for K = ``steps``, from every warm
    start (planner.offline_multistart; else the proposed run's only). Of the converged
    plans the one that would cost least in the world (world_energy_J) is kept; ``tried``
    records what each start gave.

    Solved with the clearance r_safe + collision_margin_m + EXTRA_CLEARANCE_M first; if no
    start converges, once more from the proposed run with EXTRA_CLEARANCE_M = 0 (status
    '...:retry'): where the proposed run passed between people through a gap the extra
    5 cm closes, the first problem is infeasible along the proposed path (measured: one of
    20 random scenarios). solve_ms is the sum over every solve."""
    threads.use_one_thread()
    obstacles = obstacle_trajectories(scenario, steps)
    if scenario.planner.offline_multistart:
        guesses = warm_starts(scenario, steps, final_buffer_Mb, obstacles)
    else:
        guesses = {"proposed": proposed_rollout(scenario, obstacles)}
    mission = _Mission(scenario, steps, final_buffer_Mb, lost_Mb, obstacles, EXTRA_CLEARANCE_M)
    plans = [mission.solve_from(name, guess) for name, guess in guesses.items()]
    spent = sum(p.solve_ms for p in plans)
    world = {p.start: world_energy_J(scenario, p, obstacles, final_buffer_Mb, lost_Mb)
             for p in plans if p.success}
    tried = tuple((p.start, round(float(world[p.start]), 3) if p.start in world else None)
                  for p in plans)
    if world:
        best = min((p for p in plans if p.success), key=lambda p: world[p.start])
        return dataclasses.replace(best, solve_ms=spent, tried=tried,
                                   status=f"{best.status}:start={best.start}")
    retry = _Mission(scenario, steps, final_buffer_Mb, lost_Mb, obstacles, 0.0).solve_from(
        "proposed", guesses["proposed"])
    return dataclasses.replace(retry, status=f"{retry.status}:start=proposed:retry",
                               solve_ms=spent + retry.solve_ms, tried=tried)


class _Mission:
    """The whole-mission problem (module docstring) built once, solved from each warm start
    (``solve_from``): the starts change only the initial values, so the problem and its
    solver (expanded to SX) are built one time."""

    def __init__(self, scenario: Scenario, steps: int, final_buffer_Mb: float, lost_Mb: float,
                 obstacles: list, extra_clearance_m: float):
        self._build(scenario, steps, final_buffer_Mb, lost_Mb, obstacles, extra_clearance_m)

    def _build(self, scenario, steps, final_buffer_Mb, lost_Mb, obstacles, extra_clearance_m):
        sc, pl, rb = scenario, scenario.planner, scenario.robot
        dt, K, psi_Gbps = sc.dt_s, steps, sc.buffer.psi_Mbps / 1000.0
        model = NmpcPlanner(sc.replace(planner=dataclasses.replace(
            pl, method="proposed", horizon=2, los_sharpness_per_m=LOS_SHARPNESS_PER_M)))

        opti = ca.Opti()
        Z = opti.variable(4, K + 1)
        U = opti.variable(3, K)
        Ea, Eb, Er = opti.variable(1, K), opti.variable(1, K), opti.variable(1, K)
        u_prev = ca.DM([0.0, 0.0, psi_Gbps])
        step = model.input_step
        m, inertia = rb.mass_kg, rb.inertia_kgm2
        rolling = 2.0 * rb.friction_mu * rb.mass_kg * rb.gravity_mps2
        x_min, x_max, y_min, y_max = sc.workspace
        keep_out = sc.safety.r_safe_m + pl.collision_margin_m + extra_clearance_m
        blocking = [o.radius_m + pl.blocking_margin_m for o in sc.obstacles]
        cap_Mb = max(sc.buffer.max_Mb - pl.buffer_margin_Mb, 0.0)
        # gamma_k(x, y; the obstacles' centres) as one SX function, called at every stage:
        # the same expression as writing it out on Opti's MX variables, built once instead
        # of K times (after `expand` below the solver sees the same scalar operations). The
        # reference is clairvoyant about the channel too: the path gain of the NMPC's
        # prediction model (LOS/NLOS blended by the smooth visibility) plus the fading the
        # world draws at step k for either state (services/channel/model.py).
        sx_x, sx_y = ca.SX.sym("x"), ca.SX.sym("y")
        sx_centres = ca.SX.sym("centres", 2, len(blocking))
        sx_fade = ca.SX.sym("fade_dB", 2)   # this step's fading draw if LOS, if NLOS
        los_dB, nlos_dB, visibility = model._cnr_parts_dB(
            sx_x, sx_y, [(sx_centres[0, i], sx_centres[1, i]) for i in range(len(blocking))],
            [(r, 1.0) for r in blocking])
        cnr_of = ca.Function("offline_cnr_dB", [sx_x, sx_y, sx_centres, sx_fade], [
            nlos_dB + sx_fade[1] + visibility * (los_dB + sx_fade[0] - nlos_dB - sx_fade[1])])
        channel = ChannelModel(sc)
        fades = [(channel.fading_dB(k, True), channel.fading_dB(k, False)) for k in range(K)]

        # Overflow o_k >= 0 (Mb lost at step k), only when the proposed run lost data: then
        # sum o_k <= its loss, and the delivery row below counts what was lost as not sent.
        overflow = opti.variable(1, K) if lost_Mb > 0.0 else None
        if overflow is not None:
            opti.subject_to(overflow >= 0)
            # Held to sum o_k <= O^target exactly, the problem was infeasible under 'clip' in 4
            # of 20 random scenarios (random-9, -16, -19, -20): the model's shadows are wider
            # than the world's (blocking margin, blend) and it sees no fades, so it can need to
            # lose more than the proposed run did. With the excess priced instead, all 20
            # converge below the proposed runs; in the world, which is kinder than the model,
            # two of them lost more than the proposed run (docs/results.md, "A random family").
            excess_loss = opti.variable()
            opti.subject_to(excess_loss >= 0)
            opti.subject_to(ca.sum2(overflow) <= lost_Mb + excess_loss)
            opti.set_initial(overflow, 0.0)
        # Under 'clip' the radio sends S_k = min(R_k, R^P_max) of the commanded rate R_k (the
        # world's rule): S is a variable with S_k <= R_k and S_k <= R^P_max, and the buffer and
        # the power follow S. (Bounding the commanded R_k by R^P_max instead, with its rate
        # limit of 0.1 Gbps per step from R_{-1} = psi, made the problem infeasible whenever the
        # robot met a shadow within its first five steps: 10 of 20 random scenarios.)
        clip = sc.channel.power_policy == "clip"
        sent = opti.variable(1, K) if clip else None
        if clip:
            opti.subject_to(sent >= 0)
        opti.subject_to(Z[:, 0] == ca.DM([*rb.start, sc.buffer.initial_Mb]))
        objective = 0
        for k in range(K):
            z, u = Z[:, k], U[:, k]
            rate = sent[k] if clip else u[2]
            before = u_prev if k == 0 else U[:, k - 1]
            opti.subject_to(Z[:, k + 1] == ca.vertcat(
                z[0] + u[0] * ca.cos(z[2]) * dt, z[1] + u[0] * ca.sin(z[2]) * dt,
                z[2] + u[1] * dt, z[3] + (sc.buffer.psi_Mbps - 1000.0 * rate) * dt
                - (overflow[k] if overflow is not None else 0.0)))
            opti.subject_to(opti.bounded(model.input_lo, u, model.input_hi))
            opti.subject_to(opti.bounded(-step, u - before, step))
            opti.subject_to(Ea[k] >= u[0] * (u[0] - before[0]) / dt)
            opti.subject_to(Eb[k] >= u[1] * (u[1] - before[1]) / dt)
            opti.subject_to(Ea[k] >= 0)
            opti.subject_to(Eb[k] >= 0)
            for bound in (u[0], -u[0], rb.half_axle_m * u[1], -rb.half_axle_m * u[1]):
                opti.subject_to(Er[k] >= bound)
            cnr = cnr_of(z[0], z[1], np.array([[o.x_m for o in obstacles[k]],
                                               [o.y_m for o in obstacles[k]]]).reshape(2, -1),
                         ca.DM(fades[k]))
            if clip:
                opti.subject_to(rate <= u[2])
                opti.subject_to(rate <= model._rate_max_power_Gbps(cnr))
            objective += (m * Ea[k] + inertia * Eb[k] + rolling * Er[k]) * dt
            objective += model._tx_power_W(rate, cnr) * dt
            objective += REGULARISATION * ca.sumsqr(u[:2] - before[:2])
        for k in range(1, K + 1):
            z = Z[:, k]
            opti.subject_to(opti.bounded(0.0, z[3], cap_Mb))
            opti.subject_to(opti.bounded(x_min, z[0], x_max))
            opti.subject_to(opti.bounded(y_min, z[1], y_max))
            for o in obstacles[k]:
                opti.subject_to((z[0] - o.x_m) ** 2 + (z[1] - o.y_m) ** 2 >= keep_out ** 2)
        gx, gy = rb.goal
        # Arrive at step K, not before: the world ends a run at the first state within the
        # goal tolerance, and an earlier end would deliver less than the target says.
        for k in range(1, K):
            opti.subject_to((Z[0, k] - gx) ** 2 + (Z[1, k] - gy) ** 2 >= (rb.goal_tolerance_m + ARRIVAL_MARGIN_M) ** 2)
        opti.subject_to((Z[0, K] - gx) ** 2 + (Z[1, K] - gy) ** 2 <= (rb.goal_tolerance_m - ARRIVAL_MARGIN_M) ** 2)
        shortfall = opti.variable()
        opti.subject_to(shortfall >= 0)
        # Delivered = L_0 + psi K dt - L_K - sum o_k >= the proposed run's delivery.
        lost = ca.sum2(overflow) if overflow is not None else 0.0
        opti.subject_to(Z[3, K] + lost <= min(final_buffer_Mb, cap_Mb) + lost_Mb + shortfall)
        cost = objective + DELIVERY_PENALTY * shortfall
        if overflow is not None:
            cost += DELIVERY_PENALTY * excess_loss
        opti.minimize(cost)
        # expand: Opti builds the problem as an MX graph of ~10^4 scalar operations; expanded
        # to SX before Ipopt sees it, every evaluation (the Hessian above all) runs on a flat
        # scalar tape instead of the MX virtual machine. The same problem, 2.5-5x faster to
        # solve (S1: 13-29 s -> 2-6 s); the evaluations round differently in the last bits,
        # so where the problem has local optima of nearly equal cost Ipopt can end at another
        # one (benchmarks/NOTES.md "The offline bound's solve").
        options = {"ipopt.max_iter": 3000, "ipopt.tol": 1e-8, "ipopt.print_level": 0,
                   "ipopt.sb": "yes", "print_time": False, "ipopt.linear_solver": "mumps",
                   "expand": True}
        options.update({k: v for k, v in pl.solver_options.items() if k.startswith("ipopt.")})
        opti.solver("ipopt", options)
        self.opti, self.Z, self.U, self.Ea, self.Eb, self.Er = opti, Z, U, Ea, Eb, Er
        self.sent, self.overflow, self.shortfall = sent, overflow, shortfall
        self.excess_loss = excess_loss if overflow is not None else None
        self.objective, self.cost = objective, cost
        self.model, self.scenario, self.target_Mb = model, sc, min(final_buffer_Mb, cap_Mb)

    def solve_from(self, name: str, guess: tuple[np.ndarray, np.ndarray]) -> OfflinePlan:
        """Solve from the warm start ``guess`` (states K+1 x 4, inputs K x 3, R in Mbps)."""
        opti, sc, dt, rb = self.opti, self.scenario, self.scenario.dt_s, self.scenario.robot
        guess_z, guess_u = guess
        gu = guess_u.T.copy()
        gu[2] /= 1000.0
        opti.set_initial(self.Z, guess_z.T)
        opti.set_initial(self.U, gu)
        v, w = guess_u[:, 0], guess_u[:, 1]
        v_before, w_before = np.concatenate([[0.0], v[:-1]]), np.concatenate([[0.0], w[:-1]])
        opti.set_initial(self.Ea, np.maximum(v * (v - v_before) / dt, 0.0) + 1e-3)
        opti.set_initial(self.Eb, np.maximum(w * (w - w_before) / dt, 0.0) + 1e-3)
        opti.set_initial(self.Er, np.maximum(np.abs(v), np.abs(rb.half_axle_m * w)) + 1e-3)
        opti.set_initial(self.shortfall, max(float(guess_z[-1, 3]) - self.target_Mb, 0.0))
        if self.sent is not None:
            opti.set_initial(self.sent, np.minimum(guess_u[:, 2] / 1000.0, self.model.rate_max_Gbps))
        if self.overflow is not None:
            opti.set_initial(self.overflow, 0.0)
            opti.set_initial(self.excess_loss, 0.0)
        started = time.perf_counter()
        try:
            sol = opti.solve()
            success, value = True, sol.value
        except RuntimeError:   # not converged: keep the last iterate, flagged
            success, value = False, opti.debug.value
        solve_ms = (time.perf_counter() - started) * 1e3
        status = str(opti.stats().get("return_status", "unknown"))
        states = np.array(value(self.Z)).T
        inputs = np.array(value(self.U)).T
        inputs[:, 2] = np.clip(inputs[:, 2], 0.0, self.model.rate_max_Gbps) * 1000.0
        short_Mb = float(value(self.shortfall))
        if short_Mb > 1e-3:
            status = f"{status}:delivery_short_by_{short_Mb:.1f}_Mb"
        if self.excess_loss is not None and float(value(self.excess_loss)) > 1e-3:
            status = f"{status}:lost_{float(value(self.excess_loss)):.1f}_Mb_more"
        return OfflinePlan(states=states, inputs=inputs, expected_J=float(value(self.objective)),
                           success=success, status=status, solve_ms=solve_ms,
                           cost_J=float(value(self.cost)), start=name)


class OfflineOptimumPlanner:
    """``make_step(obs) -> PlannerOutput``, like NmpcPlanner, for planner.method =
    'offline_optimum' (module docstring). The problem is solved when the planner starts."""

    def __init__(self, scenario: Scenario):
        pl = scenario.planner
        if pl.offline_arrival_s <= 0.0:
            raise ValueError("offline_optimum needs planner.offline_arrival_s > 0 (a run sets "
                             "it from the proposed method's run; orchestrator/offline_targets.py)")
        self.scenario = scenario
        self.steps = int(round(pl.offline_arrival_s / scenario.dt_s))
        self._model = NmpcPlanner(scenario.replace(
            planner=dataclasses.replace(pl, method="proposed", horizon=2)))
        # Solved before the run, like best_fixed_rate's search: seconds of planning that no
        # step's deadline (orchestrator.step_timeout_s) should have to wait for.
        self.plan = solve(scenario, self.steps, pl.offline_final_buffer_Mb, pl.offline_lost_Mb)
        self._reported_solve = False

    def make_step(self, obs: Observation) -> PlannerOutput:
        started = time.perf_counter()
        iterations = 0
        # The first step's solve time is the whole problem's (planner/stats says so once).
        solve_ms = 0.0 if self._reported_solve else self.plan.solve_ms
        self._reported_solve = True
        N = self.scenario.planner.horizon
        k = obs.step
        command = self._track(obs, k)
        # The plan from here on, N stages (the last state held past the plan's end).
        idx = np.minimum(np.arange(k, k + N + 1), self.steps)
        uidx = np.minimum(np.arange(k, k + N), self.steps - 1)
        planned = self.plan.states[idx]
        inputs = self.plan.inputs[uidx]
        # Which warm start won, and what each would have cost in the world (J; '-': did not
        # converge), in the status of every step.
        tried = ",".join(f"{name}={'-' if cost is None else f'{cost:.2f}'}"
                         for name, cost in self.plan.tried)
        status = f"offline_optimum:{self.plan.status}" + (f":tried={tried}" if tried else "")
        return PlannerOutput(
            command=command,
            plan_xy=tuple((float(x), float(y)) for x, y in planned[:, :2]),
            plan_buffer_Mb=tuple(float(b) for b in planned[:, 3]),
            plan_rate_Mbps=tuple(float(r) for r in inputs[:, 2]),
            plan_v_mps=tuple(float(v) for v in inputs[:, 0]),
            plan_omega_radps=tuple(float(w) for w in inputs[:, 1]),
            solve_ms=solve_ms if solve_ms else (time.perf_counter() - started) * 1e3,
            iterations=iterations, status=status[:200], success=self.plan.success)

    def _track(self, obs: Observation, k: int) -> Command:
        """The planned input at step k, corrected toward the planned state (zero correction
        on the plan), within the limits; past the plan's end, toward the goal."""
        sc = self.scenario
        p = obs.pose
        if k < self.steps:
            xr, yr, thr, _ = self.plan.states[k]
            vr, wr, rate = self.plan.inputs[k]
        else:
            gx, gy = sc.robot.goal
            xr, yr = gx, gy
            thr = math.atan2(gy - p.y_m, gx - p.x_m)
            vr, wr, rate = FINISH_SPEED_MPS, 0.0, 0.0
        dx, dy = xr - p.x_m, yr - p.y_m
        c, s = math.cos(p.theta_rad), math.sin(p.theta_rad)
        ex, ey = c * dx + s * dy, -s * dx + c * dy
        eth = math.atan2(math.sin(thr - p.theta_rad), math.cos(thr - p.theta_rad))
        v = vr * math.cos(eth) + TRACK_GAIN_X * ex
        w = wr + vr * (TRACK_GAIN_Y * ey + TRACK_GAIN_THETA * math.sin(eth))
        return self._model._clipped_command(np.array([v, w, rate / 1000.0]), obs,
                                            deadband_Mbps=PLAN_RATE_DEADBAND_MBPS)
