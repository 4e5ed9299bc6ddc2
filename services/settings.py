"""Typed, validated, frozen settings of one run: the scenario.

The scenario file (TOML) is the single source of a run's parameters. This module turns
its parsed dict into one frozen object, ``Scenario``, validating every key once (type,
range, allowed values); every service receives the same object (the orchestrator sends
the resolved dict over the bus and each service rebuilds it with ``Scenario.from_dict``).

Every field carries its unit in its name and a one-line doc in its metadata; the
documentation of the file format (docs/scenarios.md) lists the same keys, and a test
checks that the two agree.

Defaults are the paper's values (docs/model.md); where docs/model.md records an
interpretation decision, the doc string says so.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from services import methods, protocol
from services.channel import plugins as channel_plugins
from services.world import motion as obstacle_motions

#: Every position in a scenario (start, goal, workspace, base station, obstacles) lies
#: within +-SITE_LIMIT_M: a 28 GHz small cell spans metres to hundreds of metres, and this
#: keeps a position far inside the wire format's +-protocol.COORD_LIMIT_M while things move.
SITE_LIMIT_M = 1e4
#: rate_max_Mbps / bandwidth_MHz, bit/s/Hz (see Scenario._check_consistency).
MAX_SPECTRAL_EFFICIENCY = 64.0
#: planner.method: the proposed method first, then the paper's two baselines (Sec. V), then
#: the reference policies beyond the paper (services/planner/rate_only.py, fixed_rate.py,
#: offline.py).
#: (The built-in methods; services/methods.py registers them with plugins.)
METHODS = methods.BUILT_IN_NAMES
BASELINES = METHODS[1:]
#: What a compare runs unless told otherwise, by the methods' roles: energy_nmpc is a
#: candidate, opt-in (--methods).
DEFAULT_METHODS = tuple(m.name for m in methods.BUILT_INS
                        if m.role in methods.DEFAULT_COMPARE_ROLES)

#: The largest seed (numpy's SeedSequence takes any non-negative integer; the wire format's
#: integers are int64).
SEED_MAX = 2**63 - 1


#: ScenarioError keys that stand for the whole file (unreadable, not TOML), not for a key.
FILE_LEVEL_KEYS = ("<file>", "<syntax>")


class ScenarioError(ValueError):
    """A scenario value that is unknown, of the wrong type or out of range.

    ``key`` is the dotted key path (``buffer.psi_Mbps``), ``value`` the offending value
    and ``allowed`` a human description of what would be accepted.
    """

    def __init__(self, key: str, value: Any, allowed: str, source: str | None = None):
        self.key = key
        self.value = value
        self.allowed = allowed
        self.source = source
        super().__init__(self._text())

    def _text(self) -> str:
        where = f"{self.source}: " if self.source else ""
        if self.key in FILE_LEVEL_KEYS:   # the file itself, not one of its keys
            return f"{where}{self.allowed}"
        return f"{where}key '{self.key}' = {self.value!r}: {self.allowed}"

    def __reduce__(self):
        # Raised in a batch's worker process, it must cross back to the parent whole (the
        # default reduce calls ScenarioError(text) and the pool breaks).
        return ScenarioError, (self.key, self.value, self.allowed, self.source)

    def with_source(self, source: str) -> "ScenarioError":
        return ScenarioError(self.key, self.value, self.allowed, source)


def _f(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, choices: tuple | None = None, length: int | None = None,
       check=None):
    """A dataclass field with its validation rule and documentation attached. ``check``:
    value -> None, or what is wrong with it (for rules a range or list cannot state)."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices,
            "length": length, "check": check}
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for sequence defaults (settings are frozen)")
    return field(default=default, metadata=meta)


def _required(doc: str, *, length: int | None = None, lo=None, hi=None):
    return field(metadata={"doc": doc, "lo": lo, "hi": hi, "lo_open": False,
                           "choices": None, "length": length, "required": True})


# ----------------------------------------------------------------------------- sections

@dataclass(frozen=True, kw_only=True)
class RobotSettings:
    """Unicycle robot (Pioneer 3-DX): z = [x, y, theta], u = [v, omega]."""
    start: tuple[float, float, float] = _required(
        "start pose [x_m, y_m, theta_rad] (|theta_rad| <= 2 pi)", length=3,
        lo=-SITE_LIMIT_M, hi=SITE_LIMIT_M)
    goal: tuple[float, float] = _required("goal position [x_m, y_m]", length=2,
                                          lo=-SITE_LIMIT_M, hi=SITE_LIMIT_M)
    goal_tolerance_m: float = _f(0.15, "the mission ends when the robot is this close to the goal",
                                 lo=0.01, hi=2.0)
    v_min_mps: float = _f(-0.5, "lower bound of the linear velocity v", lo=-5.0, hi=0.0)
    v_max_mps: float = _f(1.5, "upper bound of the linear velocity v", lo=0.01, hi=5.0)
    omega_max_radps: float = _f(0.5, "bound |omega| of the angular velocity", lo=0.01, hi=10.0)
    accel_max_mps2: float = _f(1.0, "bound |dv/dt| between successive inputs", lo=0.01, hi=20.0)
    alpha_max_radps2: float = _f(3.0, "bound |domega/dt| between successive inputs",
                                 lo=0.01, hi=50.0)
    mass_kg: float = _f(9.0, "mass m of the energy model", lo=0.1, hi=1000.0)
    inertia_kgm2: float = _f(0.162, "moment of inertia I of the energy model", lo=0.0, hi=100.0)
    friction_mu: float = _f(0.082, "rolling friction coefficient mu of the energy model",
                            lo=0.0, hi=1.0)
    half_axle_m: float = _f(0.185, "robot radius b of the energy model", lo=0.01, hi=2.0)
    gravity_mps2: float = _f(9.81, "gravitational acceleration g", lo=0.1, hi=30.0)
    idle_power_W: float = _f(0.0, "constant power drawn while the mission lasts (computing, "
                                  "sensors, drive electronics): idle_power_W x time to goal "
                                  "counts in the total energy, so time has a price; 0 = the "
                                  "paper's evaluation (docs/model.md, 'Energy')", lo=0.0, hi=1e5)


@dataclass(frozen=True, kw_only=True)
class BufferSettings:
    """Onboard buffer: L+ = L + (psi - R) dt, 0 <= L <= L_max."""
    initial_Mb: float = _f(400.0, "buffer length L0 at the start", lo=0.0, hi=1e6)
    max_Mb: float = _f(700.0, "buffer capacity L_max; data arriving into a full buffer is lost",
                       lo=1.0, hi=1e6)
    psi_Mbps: float = _f(500.0, "incoming sensor data rate psi", lo=0.0, hi=1e5)


@dataclass(frozen=True, kw_only=True)
class BaseStationSettings:
    position: tuple[float, float] = _f((0.0, 0.0), "base station position [x_m, y_m]", length=2,
                                       lo=-SITE_LIMIT_M, hi=SITE_LIMIT_M)


@dataclass(frozen=True, kw_only=True)
class ObstacleSettings:
    """A circle moving linearly, with Gaussian white noise added to its position each step.

    Decision (the paper leaves the form open; docs/model.md): the noise is process noise, p_{k+1} = p_k +
    v dt + w_k with w_k ~ N(0, noise_std_m^2 I), so deviations from the nominal line
    accumulate, as for a person who drifts.
    """
    position: tuple[float, float] = _required("initial centre [x_m, y_m]", length=2,
                                              lo=-SITE_LIMIT_M, hi=SITE_LIMIT_M)
    velocity: tuple[float, float] = _f((0.0, 0.0), "nominal velocity [vx_mps, vy_mps]", length=2,
                                       lo=-protocol.SPEED_LIMIT_MPS, hi=protocol.SPEED_LIMIT_MPS)
    radius_m: float = _f(0.25, "blocking radius: the link is NLOS when the segment robot-BS "
                               "crosses this disc", lo=0.0, hi=5.0)
    noise_std_m: float = _f(0.01, "std of the per-step position noise", lo=0.0, hi=1.0)


@dataclass(frozen=True, kw_only=True)
class ChannelSettings:
    """28 GHz link: slope-intercept path loss, Rician fading, MQAM power (docs/model.md).

    ``kind = "trace"`` replaces the modelled link by a measured one (docs/traces.md,
    services/channel/trace.py); the power model (bandwidth, noise, p_ber, p_max, limits)
    stays in force either way.
    """
    kind: str = _f("model", "channel source: 'model' (path loss + Rician fading) or 'trace' "
                            "(a measured channel from channel.trace, docs/traces.md), or a "
                            "plugin's channel model (an entry point's name, `cosim methods`) "
                            "or 'package.module:Class' (docs/extending.md)",
                   check=lambda kind: channel_plugins.problem(kind))
    trace: str = _f("", "trace file when kind = 'trace': a CSV of docs/traces.md or a run's "
                        "trace.mcap; a relative path is relative to the scenario file's "
                        "directory (made absolute when the scenario is loaded)")
    trace_mode: str = _f("cnr", "what the trace holds: 'cnr' (t_s, cnr_dB), 'excess_loss' "
                                "(t_s, excess_loss_dB added to the modelled LOS path loss at "
                                "the robot's distance) or 'map' (x_m, y_m, gain_dB on a grid)",
                         choices=("cnr", "excess_loss", "map"))
    trace_end: str = _f("hold", "a time series outside its time span: 'hold' the first/last "
                                "sample, 'loop' (period = last t_s - first t_s) or 'error' "
                                "(the run is refused unless the trace covers it)",
                        choices=("hold", "loop", "error"))
    trace_offset_s: float = _f(0.0, "trace time at simulated time 0: step k reads the trace at "
                                    "t = k dt_s + trace_offset_s", lo=-1e6, hi=1e6)
    trace_los_threshold_dB: float = _f(10.0, "without a los column: the link counts as LOS when "
                                             "its gain is at most this far below the modelled "
                                             "LOS path gain at the robot's distance (in "
                                             "excess_loss mode: excess loss <= this)",
                                       lo=0.0, hi=300.0)
    trace_obstacles_block: bool = _f(False, "excess_loss mode: true adds the excess loss to the "
                                            "modelled LOS/NLOS path loss (the scenario's "
                                            "obstacles still shadow the link); false adds it "
                                            "to the LOS path loss only")
    trace_sha256: str = _f("", "SHA-256 of the trace file, filled in when the scenario is "
                               "loaded (pins the trace in the recorded scenario and the run "
                               "key); a value given here must match the file")
    power_policy: str = _f("report", "'report': send the commanded rate and count the power "
                                     "above p_max_W as a violation (the paper's convention); "
                                     "'clip': send at most R_max_P(gamma)",
                           choices=("report", "clip"))
    bandwidth_MHz: float = _f(100.0, "bandwidth B", lo=0.001, hi=1e5, lo_open=True)
    noise_dBm: float = _f(-85.0, "receiver noise power sigma^2 (CNR decision of docs/model.md)",
                          lo=-200.0, hi=100.0)
    p_ber: float = _f(1e-6, "target bit error rate of the MQAM power model",
                      lo=1e-15, hi=0.19)
    p_max_W: float = _f(1.0, "maximum transmit power P_max", lo=1e-9, hi=1e6)
    rate_max_Mbps: float = _f(1200.0, "hardware rate limit R_max_HW", lo=0.0, hi=1e6)
    rate_accel_max_Mbps2: float = _f(1000.0, "bound |dR/dt| between successive inputs "
                                             "(Mb/s per s)", lo=1.0, hi=1e7)
    min_distance_m: float = _f(0.1, "distance clamp before log10(d)", lo=1e-6, hi=10.0)
    los_C_dB: float = _f(0.0, "LOS intercept C_PL", lo=-200.0, hi=200.0)
    los_eta: float = _f(2.5, "LOS path-loss exponent eta", lo=0.0, hi=20.0)
    los_K_dB: float = _f(12.0, "LOS Rician factor K", lo=-50.0, hi=50.0)
    nlos_C_dB: float = _f(-25.0, "NLOS intercept C_PL", lo=-200.0, hi=200.0)
    nlos_eta: float = _f(5.76, "NLOS path-loss exponent eta", lo=0.0, hi=20.0)
    nlos_K_dB: float = _f(7.0, "NLOS Rician factor K", lo=-50.0, hi=50.0)

    def __post_init__(self):
        if self.kind == "trace" and not self.trace.strip():
            raise ScenarioError("channel.trace", self.trace,
                                "required when channel.kind = 'trace' (a trace file, "
                                "docs/traces.md)")


@dataclass(frozen=True, kw_only=True)
class PlannerSettings:
    """NMPC of Sec. IV-A with the paper's weights (docs/model.md)."""
    method: str = _f("proposed", "'proposed' (R free), 'motion_baseline' (no communication "
                                 "terms, R = psi), 'comm_baseline' (full NMPC, R = psi), 'rate_only' (the motion "
                                 "baseline's motion, the proposed method's rates along it), "
                                 "'best_fixed_rate' (R = psi, "
                                 "the cheapest of a searched grid of wait-then-drive plans "
                                 "with the nominal obstacle motion known: a reference for "
                                 "fixed-rate methods, the best plan of its search), "
                                 "'offline_optimum' (the clairvoyant reference: one optimal-control "
                                 "problem over the whole mission with the obstacles' "
                                 "trajectories known, their random walk included, arriving with the proposed run and "
                                 "delivering as much, solved from several warm starts: a local "
                                 "optimum, not a bound; the bound is the summary's energy_floor_J), "
                                 "'energy_nmpc' (beyond the paper: an NMPC whose cost is the "
                                 "energy the summary counts, with a cost-to-go and a time knob "
                                 "instead of the paper's tracking terms); or a plugin's method "
                                 "(an entry point's name, `cosim methods`) or "
                                 "'package.module:Class' (docs/extending.md)",
                     check=methods.problem)
    horizon: int = _f(30, "prediction horizon N (steps)", lo=2, hi=200)
    input_weights: tuple[float, float, float] = _f(
        (0.5, 0.1, 0.0), "W = diag(v, omega, R) of the input cost l_u", length=3, lo=0.0)
    input_rate_weights: tuple[float, float, float] = _f(
        (0.1, 0.1, 0.0), "W_a = diag(v, omega, R) of the input-rate cost l_a", length=3, lo=0.0)
    reference_weights: tuple[float, float] = _f(
        (0.1, 0.1), "Q = diag(x, y) of the waypoint cost l_z", length=2, lo=0.0)
    reference_terminal_weights: tuple[float, float] = _f(
        (5.0, 5.0), "Q_N = diag(x, y) of the terminal waypoint cost", length=2, lo=0.0)
    goal_weights: tuple[float, float] = _f(
        (0.1, 0.1), "Q_g = diag(x, y) of the goal cost l_g", length=2, lo=0.0)
    goal_terminal_weights: tuple[float, float] = _f(
        (5.0, 5.0), "Q_gN = diag(x, y) of the terminal goal cost", length=2, lo=0.0)
    power_weight: float = _f(10.0, "delta, weight of the predicted transmit power P_T (W)",
                             lo=0.0, hi=1e6)
    reference_speed_mps: float = _f(0.8, "speed at which the reference waypoints advance "
                                         "along the straight start-goal path", lo=0.01, hi=5.0)
    reference_indexing: str = _f("clock", "how the waypoints advance: 'clock' (p_j^ref at v_ref (t_k + "
                                          "j dt) from the start: the reference runs on when the "
                                          "robot waits) or 'progress' (at v_ref j dt ahead of the "
                                          "robot's projection on the path: the reference waits "
                                          "with it); the same for every method",
                                 choices=("clock", "progress"))
    reverse_check: str = _f("off", "when a decision starts to reverse (v_0 < 0 after v >= 0: "
                                   "'onset') or whenever it reverses ('always'), solve the "
                                   "same horizon problem again with v >= 0 from seven starts "
                                   "and take the forward plan if its objective is lower "
                                   "(a search for a better optimum of the same problem; "
                                   "docs/results.md); the same for every NMPC method",
                            choices=("off", "onset", "always"))
    slow_check: bool = _f(False, "with reverse_check on: also at a decision that slows below "
                                 "0.1 m/s mid-course (after |v| >= 0.1 m/s, farther than 0.5 m "
                                 "from start and goal), solve again with v >= 0.1 m/s and take "
                                 "that plan if its objective is lower")
    los_sharpness_per_m: float = _f(20.0, "slope of the smooth LOS indicator (sigmoid of the "
                                          "obstacle-to-segment distance)", lo=0.1, hi=1000.0)
    blocking_margin_m: float = _f(0.05, "margin added to the blocking radius in the "
                                        "prediction", lo=0.0, hi=2.0)
    blocked_now_is_nlos: bool = _f(True, "at stage 0 (the robot where it is, the people where "
                                         "they are observed) a link blocked by the exact "
                                         "geometry is NLOS in the plan, whatever the smooth "
                                         "indicator says; a lit one keeps the smooth value")
    slack_weight: float = _f(1e4, "penalty per Mb on the slack of the soft buffer constraints "
                                  "0 <= L <= L_max (the collision and power slacks have their "
                                  "own weights)", lo=0.0, hi=1e12)
    power_slack_weight: float = _f(1e3, "penalty per Gbps on the slack of the soft constraint "
                                        "R <= R_max_P(E[gamma]); with R fixed at psi "
                                        "(comm_baseline) it is what keeps the robot out of "
                                        "shadows, so it trades detours against NLOS exposure",
                                   lo=0.0, hi=1e12)
    collision_slack_weight: float = _f(1e6, "penalty per m^2 on the slack of the soft obstacle "
                                            "constraints |p - p_o|^2 >= r^2", lo=0.0, hi=1e12)
    collision_margin_m: float = _f(0.1, "added to safety.r_safe_m in the planner's obstacle "
                                        "constraints; matching safety.margin_m keeps the plan "
                                        "out of the filter's inflated disc so that it rarely "
                                        "has to intervene", lo=0.0, hi=2.0)
    buffer_margin_Mb: float = _f(2.0, "the plan keeps the buffer this far below buffer.max_Mb, so "
                                      "that rates zeroed by the deadband and solver tolerances "
                                      "never overflow the real buffer", lo=0.0, hi=1e5)
    rate_deadband_Mbps: float = _f(1.0, "a planned rate below this is sent as 0 (the interior-"
                                        "point solution of 'send nothing' is ~1e-5 Mbps, which "
                                        "would count as sending)", lo=0.0, hi=1e4)
    max_iterations: int = _f(100, "iteration limit of a warm-started solve (every step but "
                                  "the first); at the limit the planner falls back to its "
                                  "previous plan", lo=1, hi=10000)
    solver_tolerance: float = _f(1e-4, "Ipopt convergence tolerance 'tol' (with the warm "
                                       "start, a few iterations per step; measured: "
                                       "benchmarks/NOTES.md, 'Planner solver settings')",
                                 lo=1e-12, hi=1.0, lo_open=True)
    acceptable_iterations: int = _f(3, "Ipopt 'acceptable_iter': a solve also ends after this "
                                       "many consecutive iterates below the acceptable "
                                       "tolerance 1e-2; 1 stops at the first (faster at the "
                                       "median, slower at p99; measured: benchmarks/NOTES.md, "
                                       "'Planner solver settings')",
                                    lo=0, hi=1000)
    warm_start_mu_init: float = _f(1e-4, "initial barrier parameter of a warm-started solve "
                                         "(the cold first solve uses Ipopt's default 0.1)",
                                   lo=1e-12, hi=1.0, lo_open=True)
    solver: str = _f("ipopt", "NMPC solver: 'ipopt' (converged interior point, exact Hessian, "
                              "primal-dual warm start) or 'sqp_rti' (real-time iteration: "
                              "rti_iterations Gauss-Newton SQP steps with the QP solver HPIPM "
                              "per step, after a converged Ipopt first step; for energy_nmpc "
                              "exact-Hessian steps, convexified, with a line search; a QP that "
                              "HPIPM does not finish is retried from a smaller barrier, then "
                              "replaced by a warm Ipopt solve in the same step, as is an "
                              "energy_nmpc step that lowers no merit)",
                     choices=("ipopt", "sqp_rti"))
    jit: bool = _f(False, "compile the solver's functions to C (gcc), once per problem, cached "
                          "by a hash of the code in $MMWAVE_COSIM_CACHE or "
                          "~/.cache/mmwave-cosim/jit; the first build of a problem takes "
                          "seconds to a minute at construction, never in a step")
    rti_iterations: int = _f(1, "SQP steps per decision in solver = 'sqp_rti' "
                                "(at most, with rti_step_tolerance_m > 0)", lo=1, hi=20)
    rti_step_tolerance_m: float = _f(
        0.0, "solver = 'sqp_rti': stop the SQP steps of a decision early once a step moves no "
             "planned position by more than this (an SQP to convergence on HPIPM, with "
             "rti_iterations as its limit); 0 = always rti_iterations steps", lo=0.0, hi=10.0)
    rti_extra_blocking_margin_m: float = _f(
        0.07, "added to blocking_margin_m in solver = 'sqp_rti' (not for energy_nmpc, whose "
              "exact-Hessian steps did worse with it): its Gauss-Newton steps track "
              "the plan and meet shadow edges at higher rates than a converged solve, which "
              "the wider margin compensates (measured: benchmarks/NOTES.md, 'Real-time "
              "iteration (sqp_rti)'); 0 compares the two solvers on the same model",
        lo=0.0, hi=2.0)
    solver_options: dict = field(default_factory=dict, metadata={
        "doc": "options passed through to the solvers, overriding the project's own: "
               "'ipopt.<name>' to Ipopt (both the cold and the warm solves, e.g. "
               "{\"ipopt.max_iter\" = 50}), 'hpipm.<name>' to HPIPM in solver = 'sqp_rti' "
               "(e.g. {\"hpipm.iter_max\" = 20}); values are numbers, booleans or strings. "
               "An option the solver does not know stops the planner at its start, with "
               "the solver's message in logs/planner.log",
        "options_prefixes": ("ipopt.", "hpipm.")})
    energy_time_knob: str = _f(
        "arrival", "energy_nmpc's time knob: 'arrival' (a target arrival time, "
                   "planner.energy_arrival_s: the price of time rises as the robot falls behind "
                   "the speed that arrives then and falls when it is ahead) or 'price' (a "
                   "constant price of time, planner.energy_time_price_W); robot.idle_power_W "
                   "is priced either way", choices=("arrival", "price"))
    energy_arrival_s: float = _f(
        0.0, "energy_nmpc, knob 'arrival': the target arrival time (s from the start); 0 = the "
             "proposed method's run of the same scenario and seed, which the run performs "
             "first in-process and records here (orchestrator/offline_targets.py)",
        lo=0.0, hi=1e5)
    energy_time_price_W: float = _f(
        0.0, "energy_nmpc: a price of time (J per s of mission) its cost adds to "
             "robot.idle_power_W (with knob 'price' the time knob: higher, earlier arrival)",
        lo=0.0, hi=1e5)
    energy_max_iterations: int = _f(
        300, "energy_nmpc: iteration limit of a warm-started solve (its cost is flatter than "
             "the tracking NMPC's: at 100 iterations 13-28 of ~120 Scenario 1 decisions fell "
             "back to the previous plan)", lo=1, hi=10000)
    energy_regularisation: float = _f(
        1e-3, "energy_nmpc: weight of |(dv, domega)|^2 per stage, the only term of its cost "
              "that is not energy (keeps the epigraph problem's flat directions well posed)",
        lo=0.0, hi=1e3)
    fixed_rate_arrival_cap_s: float = _f(
        0.0, "best_fixed_rate: only plans that reach the goal by this time are admissible (its "
             "time knob); 0 = max_duration_s", lo=0.0, hi=1e5)
    offline_multistart: bool = _f(True, "offline_optimum: solve from every warm start of "
                                        "services/planner/offline.py (the proposed run, the "
                                        "straight line, a via point on either side, the best "
                                        "fixed-rate plan, wait-then-go) and keep the cheapest "
                                        "plan; false: the proposed run's start only")
    offline_arrival_s: float = _f(0.0, "offline_optimum: the arrival time K dt of the whole-mission "
                                       "problem; 0 = the proposed method's run of the same scenario "
                                       "and seed, which the run performs first in-process and "
                                       "records here (orchestrator/offline_targets.py)",
                                  lo=0.0, hi=1e5)
    offline_final_buffer_Mb: float = _f(1e9, "offline_optimum: the plan arrives with at most this "
                                             "much buffered (set with offline_arrival_s = 0 to the "
                                             "proposed run's final buffer: it delivers as much)",
                                        lo=0.0, hi=1e12)
    offline_lost_Mb: float = _f(0.0, "offline_optimum: the plan may lose this much to overflow "
                                     "(more only at a price of 1e4 J per Mb, which its status "
                                     "reports), and then delivers correspondingly less from its "
                                     "buffer (set with offline_arrival_s = 0 to the proposed "
                                     "run's lost data: under power_policy 'clip' a long shadow "
                                     "can leave no way to avoid overflow)", lo=0.0, hi=1e12)
    cold_max_iterations: int = _f(1000, "iteration limit of a cold solve (the first step or "
                                        "after reset()): from no warm start the nonconvex "
                                        "problem can need a few hundred iterations",
                                  lo=1, hi=100000)


@dataclass(frozen=True, kw_only=True)
class SafetySettings:
    """CBF-QP safety filter (Sec. IV-C)."""
    enabled: bool = _f(True, "false bypasses the filter (the nominal command is applied)")
    r_safe_m: float = _f(0.35, "safety radius: h = |p - p_o|^2 - r_safe^2", lo=0.0, hi=10.0)
    alpha1: float = _f(1.0, "gain (1/s) of the class-K function alpha_1(h) = alpha1 h of the "
                            "HOCBF on [x, y, theta, v] with inputs [a, omega]", lo=0.0,
                       hi=1e4, lo_open=True)
    alpha2: float = _f(2.0, "gain (1/s) of the class-K function alpha_2(h_2) = alpha2 h_2",
                       lo=0.0, hi=1e4, lo_open=True)
    margin_m: float = _f(0.1, "added to r_safe in the continuous-time HOCBF condition, so that "
                               "sampling (dt) and obstacle noise stay outside the true disc",
                         lo=0.0, hi=5.0)
    horizon_s: float = _f(3.0, "look-ahead T of the predictive condition: a command is safe if "
                               "one of the backup manoeuvres after it keeps every predicted gap "
                               ">= margin_m over T (constant-velocity obstacles)",
                          lo=0.0, hi=30.0, lo_open=True)
    accel_weight: float = _f(1.0, "weight of (a - a_nom)^2 in the QP cost (a = dv/dt, m/s^2)",
                             lo=0.0, hi=1e6, lo_open=True)
    omega_weight: float = _f(1.0, "weight of (omega - omega_nom)^2 in the QP cost (rad/s)",
                             lo=0.0, hi=1e6, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class OrchestratorSettings:
    step_warn_s: float = _f(2.0, "a warning names the services that have not answered a step "
                                 "after this wall-clock time", lo=0.001, hi=3600.0)
    step_timeout_s: float = _f(15.0, "a service that has not answered a step within this "
                                     "wall-clock time ends the run (fault)", lo=0.01, hi=3600.0)
    realtime: bool = _f(False, "pace the cycle to dt of wall-clock time (cosim run --realtime); "
                               "false: lockstep as fast as possible")
    realtime_budget_ms: float = _f(90.0, "real-time mode: planner and filter must deliver within "
                                         "this time after the tick, or the filter falls back "
                                         "(previous plan's next input, else braking)",
                                   lo=1.0, hi=1e5)
    startup_timeout_s: float = _f(120.0, "time allowed for all services to become ready",
                                  lo=0.1, hi=3600.0)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str = _required(f"scenario name (used in summaries, run ids and output directories: "
                          f"{protocol.RUN_ID_RULE})")
    dt_s: float = _f(0.1, "lockstep period Delta t", lo=0.001, hi=10.0)
    max_duration_s: float = _f(60.0, "the run stops here if the goal is not reached",
                               lo=0.001, hi=1e5)
    seed: int = _f(1, "seed of every random stream (obstacle noise, fading)", lo=0, hi=SEED_MAX)
    obstacle_motion: str = _f("random_walk", "how the obstacles move: 'random_walk' (nominal "
                                             "velocity plus a seeded random walk, the paper's), "
                                             "a plugin's (an entry point's name, `cosim methods`) "
                                             "or 'package.module:Class' (docs/extending.md)",
                              check=lambda name: obstacle_motions.problem(name))
    workspace: tuple[float, float, float, float] = _f(
        (0.0, 10.0, 0.0, 10.0), "[x_min, x_max, y_min, y_max] of the area the robot must stay in",
        length=4, lo=-SITE_LIMIT_M, hi=SITE_LIMIT_M)
    robot: RobotSettings = _required("robot section")
    buffer: BufferSettings = field(default_factory=BufferSettings, metadata={"doc": "buffer"})
    base_station: BaseStationSettings = field(default_factory=BaseStationSettings,
                                              metadata={"doc": "base station"})
    obstacles: tuple[ObstacleSettings, ...] = field(
        default=(), metadata={"doc": f"obstacles (at most {protocol.MAX_OBSTACLES})"})
    planner: PlannerSettings = field(default_factory=PlannerSettings, metadata={"doc": "planner"})
    safety: SafetySettings = field(default_factory=SafetySettings, metadata={"doc": "safety"})
    channel: ChannelSettings = field(default_factory=ChannelSettings, metadata={"doc": "channel"})
    orchestrator: OrchestratorSettings = field(default_factory=OrchestratorSettings,
                                               metadata={"doc": "orchestrator"})

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, data: dict) -> "Scenario":
        """Validate a parsed scenario (TOML dict) and build the frozen settings.

        Raises ScenarioError naming the first bad key.
        """
        scenario = _build(cls, data, "")
        scenario._check_consistency()
        return scenario

    def to_dict(self) -> dict:
        """Plain dict (TOML/msgpack friendly: tuples become lists)."""
        return _to_plain(dataclasses.asdict(self))

    def replace(self, **changes) -> "Scenario":
        return dataclasses.replace(self, **changes)

    def _check_reach(self) -> None:
        """Nothing leaves the wire format's ranges during the run (ranges: services/protocol.py)."""
        theta = self.robot.start[2]
        if abs(theta) > 2 * math.pi:
            raise ScenarioError("robot.start", list(self.robot.start),
                                "theta_rad (the third value) must lie within [-2 pi, 2 pi]")
        if 2 * math.pi + self.robot.omega_max_radps * self.max_duration_s > protocol.ANGLE_LIMIT_RAD:
            raise ScenarioError("max_duration_s", self.max_duration_s,
                                f"turning at robot.omega_max_radps = {self.robot.omega_max_radps} "
                                f"for this long could take theta beyond the protocol's "
                                f"+-{protocol.ANGLE_LIMIT_RAD:g} rad; shorten the run")
        for i, o in enumerate(self.obstacles):
            drift = 6 * o.noise_std_m * math.sqrt(self.max_steps)   # 6 sigma of the random walk
            reach = max(abs(c) for c in o.position) + math.hypot(*o.velocity) * self.max_duration_s
            if reach + drift > protocol.COORD_LIMIT_M:
                raise ScenarioError(f"obstacles[{i}].velocity", list(o.velocity),
                                    f"moving for max_duration_s = {self.max_duration_s:g} s this "
                                    f"obstacle could reach {reach + drift:.3g} m, beyond the "
                                    f"protocol's +-{protocol.COORD_LIMIT_M:g} m; lower its speed "
                                    "or the duration")

    def check_safe_start(self) -> None:
        """Raise ScenarioError if an obstacle's safety disc covers the start or the goal.

        Such a run is unsafe from step 0: the filter cannot leave a disc it starts in, and
        a goal inside a disc cannot be reached safely (the CLI's --allow-unsafe-start runs
        it anyway, e.g. to study the filter's recovery)."""
        r = self.safety.r_safe_m
        for i, o in enumerate(self.obstacles):
            for what, (x, y) in (("robot.start", self.robot.start[:2]), ("robot.goal", self.robot.goal)):
                d = math.hypot(x - o.position[0], y - o.position[1])
                if d < r:
                    raise ScenarioError(
                        f"obstacles[{i}].position", list(o.position),
                        f"obstacle {i}'s safety disc (safety.r_safe_m = {r:g} m) covers {what} "
                        f"{[x, y]} ({d:.3g} m from its centre); move one of them, or pass "
                        "--allow-unsafe-start to run it anyway")

    @property
    def max_steps(self) -> int:
        return int(round(self.max_duration_s / self.dt_s))

    def _check_consistency(self) -> None:
        if not protocol.is_run_id(self.name):
            raise ScenarioError("name", self.name, f"must be {protocol.RUN_ID_RULE} (it names the "
                                                   "run's Zenoh keys and output directory)")
        if len(self.obstacles) > protocol.MAX_OBSTACLES:
            raise ScenarioError("obstacles", f"{len(self.obstacles)} obstacles",
                                f"at most {protocol.MAX_OBSTACLES} (one world/state message "
                                "carries them all)")
        self._check_reach()
        x_min, x_max, y_min, y_max = self.workspace
        if not (x_min < x_max and y_min < y_max):
            raise ScenarioError("workspace", list(self.workspace),
                                "need x_min < x_max and y_min < y_max")
        for key, (x, y) in (("robot.start", self.robot.start[:2]), ("robot.goal", self.robot.goal)):
            if not (x_min <= x <= x_max and y_min <= y <= y_max):
                raise ScenarioError(key, [x, y], f"must lie inside the workspace {list(self.workspace)}")
        if self.buffer.initial_Mb > self.buffer.max_Mb:
            raise ScenarioError("buffer.initial_Mb", self.buffer.initial_Mb,
                                f"must not exceed buffer.max_Mb = {self.buffer.max_Mb}")
        if self.robot.v_min_mps >= self.robot.v_max_mps:
            raise ScenarioError("robot.v_min_mps", self.robot.v_min_mps,
                                f"must be below robot.v_max_mps = {self.robot.v_max_mps}")
        # MQAM power grows as 2^(R/B): past ~64 bit/s/Hz no radio exists, and 2^(R/B) soon
        # overflows a float (a run would crash at its first transmission).
        efficiency = self.channel.rate_max_Mbps / self.channel.bandwidth_MHz
        if efficiency > MAX_SPECTRAL_EFFICIENCY:
            raise ScenarioError("channel.rate_max_Mbps", self.channel.rate_max_Mbps,
                                f"at most {MAX_SPECTRAL_EFFICIENCY:g} bit/s/Hz x channel.bandwidth_MHz "
                                f"= {MAX_SPECTRAL_EFFICIENCY * self.channel.bandwidth_MHz:g} Mbps "
                                f"(spectral efficiency; here {efficiency:.3g})")
        if self.planner.method in BASELINES[:2] + ("best_fixed_rate",) \
                and self.buffer.psi_Mbps > self.channel.rate_max_Mbps:
            raise ScenarioError("buffer.psi_Mbps", self.buffer.psi_Mbps,
                                "the baselines send at R = psi: psi must not exceed "
                                f"channel.rate_max_Mbps = {self.channel.rate_max_Mbps}")


# ----------------------------------------------------------------------------- machinery

def _type_name(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return "array of tables"
        return f"array of {len(args)} numbers"
    return {float: "number", int: "integer", bool: "boolean", str: "string",
            dict: "table"}.get(tp, str(tp))


def _build(cls, data: Any, prefix: str):
    if not isinstance(data, dict):
        raise ScenarioError(prefix.rstrip(".") or "<top>", data, "must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = prefix + unknown[0]
        raise ScenarioError(key, data[unknown[0]],
                            f"unknown key; allowed keys here: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, f in fields.items():
        key = prefix + name
        if name not in data:
            if f.metadata.get("required"):
                raise ScenarioError(key, None, f"required ({f.metadata['doc']})")
            continue
        kwargs[name] = _convert(hints[name], data[name], key, f.metadata)
    return cls(**kwargs)


def _convert(tp, value, key: str, meta):
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, key + ".")
    if tp is dict:
        return _options(value, key, meta)
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:  # array of tables
            if not isinstance(value, list):
                raise ScenarioError(key, value, "must be an array of tables ([[...]])")
            return tuple(_build(args[0], item, f"{key}[{i}].") for i, item in enumerate(value))
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ScenarioError(key, value, f"must be an array of {len(args)} numbers")
        return tuple(_scalar(a, v, key, meta) for a, v in zip(args, value))
    if isinstance(tp, types.UnionType):
        tp = typing.get_args(tp)[0]
    return _scalar(tp, value, key, meta)


def _options(value, key: str, meta) -> dict:
    """A table of solver options: names with an allowed prefix, scalar values."""
    prefixes = meta.get("options_prefixes", ())
    if not isinstance(value, dict):
        raise ScenarioError(key, value, "must be a table of options, e.g. "
                                        "{\"ipopt.max_iter\" = 50}")
    out = {}
    for name, option in value.items():
        if not (isinstance(name, str) and name.startswith(prefixes) and len(name) <= 100
                and len(name) > min(map(len, prefixes))):
            raise ScenarioError(f"{key}.{name}", option,
                                f"an option name starts with {' or '.join(map(repr, prefixes))}")
        if isinstance(option, float) and not math.isfinite(option):
            raise ScenarioError(f"{key}.{name}", option, "must be a finite number")
        if not isinstance(option, (bool, int, float, str)) or (isinstance(option, str)
                                                                and len(option) > 200):
            raise ScenarioError(f"{key}.{name}", option,
                                "must be a number, a boolean or a string (at most 200 characters)")
        out[name] = option
    return out


def _scalar(tp, value, key: str, meta):
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(key, value, "must be true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(key, value, "must be a string" + _choices(meta))
        if meta.get("choices") and value not in meta["choices"]:
            raise ScenarioError(key, value, "must be" + _choices(meta))
        problem = meta["check"](value) if meta.get("check") else None
        if problem:
            raise ScenarioError(key, value, problem)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ScenarioError(key, value, "must be an integer" + _range(meta))
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(key, value, "must be a number" + _range(meta))
        value = float(value)
        if not math.isfinite(value):
            raise ScenarioError(key, value, "must be a finite number" + _range(meta))
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        raise ScenarioError(key, value, "out of range:" + _range(meta))
    if hi is not None and value > hi:
        raise ScenarioError(key, value, "out of range:" + _range(meta))
    return tp(value)


def _choices(meta) -> str:
    return f" one of {', '.join(repr(c) for c in meta['choices'])}" if meta.get("choices") else ""


def _range(meta) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is None and hi is None:
        return ""
    left = "(" if meta.get("lo_open") else "["
    return f" within {left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"


def _to_plain(obj):
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    return obj


def iter_keys(cls=Scenario, prefix: str = ""):
    """Yield (dotted_key, type_name, default, doc) for every key of the scenario format."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = prefix + f.name
        if dataclasses.is_dataclass(tp):
            yield from iter_keys(tp, key + ".")
            continue
        args = typing.get_args(tp)
        if typing.get_origin(tp) is tuple and len(args) == 2 and args[1] is Ellipsis:
            yield from iter_keys(args[0], key + "[].")
            continue
        if f.metadata.get("required"):
            default = "required"
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING and not dataclasses.is_dataclass(tp):
            default = f.default_factory()
        else:
            default = None
        allowed = _range(f.metadata).replace(" within ", "range ") or _choices(f.metadata).strip()
        yield key, _type_name(tp), default, f.metadata.get("doc", "") + (
            f" ({allowed})" if allowed else "")
