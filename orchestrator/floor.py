"""``energy_floor_J``: a lower bound on the energy of every run of a scenario and seed.

No run that reaches the goal without losing data spends less, whatever its method, so the
gap of a method to the floor bounds what any better method could still save. The proof
is in docs/model.md ("A lower bound on the energy"); in short, for a run of K applied steps
(T = K dt) with the world's commands v_k, the rolling, kinetic, idle and communication
terms of the summary's energy are each bounded below by a function of T alone:

    rolling   2 mu m g sum_k max(|v_k|, |b omega_k|) dt  >=  2 mu m g D,
              D = |goal - start| - goal_tolerance  (sum_k |v_k| dt >= |p_K - p_0| >= D)
    kinetic   m sum_k max(v_k (v_k - v_{k-1}), 0)  >=  m v_j^2 / 2 for every j
              (v_k (v_k - v_{k-1}) >= (v_k^2 - v_{k-1}^2) / 2 telescopes; v_{-1} = 0),
              and the peak |v_j| is at least v_hat(K): the lowest cap under which speeds
              that grow by at most a_max dt per step still cover D in K steps
    idle      P_idle T
    comm      sum_k P_T,k dt >= c ln2 / (B gamma*) S,  S >= L_0 + psi T - L_max - lost
              (2^x - 1 >= x ln 2; gamma* the best CNR any step can have: the larger of
              the LOS and NLOS path gain at the nearest distance to the base station the
              robot can reach within max_duration_s, times the largest fading draw of
              the seed; c = ln(5 p_BER) / -1.5)

and the floor is the least sum over the arrival steps K_min..max_steps, K_min being the
fewest steps that can cover D within the speed and acceleration limits. In line of sight
sending costs ~1e-8 J per Mb, so the floor is all but its motion part; it is tight where
time is free (a plan that crawls to the goal approaches it), and loose for a method held
to an early arrival, which pays for its speed and its detours. ``at_arrival_s`` gives the
floor of a run that arrives at a given time, for such comparisons.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from services import streams
from services.channel import physics
from services.channel.physics import rician_power_gain
from services.settings import Scenario


@dataclass(frozen=True)
class EnergyFloor:
    total_J: float            # the floor: the least of rolling + kinetic + idle + comm over T
    rolling_J: float
    kinetic_J: float
    idle_J: float
    comm_J: float
    arrival_s: float          # the arrival time T at which the least is attained
    distance_m: float         # D
    min_arrival_s: float      # K_min dt: no run reaches the goal sooner

    def as_dict(self) -> dict:
        return asdict(self)


def _distance_m(sc: Scenario) -> float:
    sx, sy = sc.robot.start[:2]
    gx, gy = sc.robot.goal
    return max(math.hypot(gx - sx, gy - sy) - sc.robot.goal_tolerance_m, 0.0)


#: The world passes a command within 1e-6 (relative, at least 1e-6 absolute) of its limits
#: unclamped (services/world/core.py ``limit``); the speed limits below are widened by as
#: much, so that the floor holds for such a command too.
LIMIT_TOLERANCE = 2e-6


def _speed_cap(sc: Scenario) -> float:
    return max(sc.robot.v_max_mps, -sc.robot.v_min_mps) * (1.0 + LIMIT_TOLERANCE) + LIMIT_TOLERANCE


def _ramp(sc: Scenario, k):
    """The largest |v_k| the acceleration limit allows from rest: (k + 1) a_max dt."""
    step = sc.robot.accel_max_mps2 * sc.dt_s * (1.0 + LIMIT_TOLERANCE) + LIMIT_TOLERANCE
    return (k + 1) * step


def _min_steps(sc: Scenario, distance_m: float) -> int:
    """K_min: the fewest applied steps whose speeds (|v_k| <= min(v_cap, (k+1) a_max dt))
    cover ``distance_m``."""
    dt, cap = sc.dt_s, _speed_cap(sc)
    covered, k = 0.0, 0
    while covered < distance_m:
        covered += min(cap, _ramp(sc, k)) * dt
        k += 1
    return k


def _peak_speed(sc: Scenario, distance_m: float, steps: np.ndarray) -> np.ndarray:
    """v_hat(K) for each K of ``steps``: the least peak speed with which speeds ramped up
    at a_max cover ``distance_m`` in K steps. The distance covered with a cap c is
    dt (s n (n + 1) / 2 + (K - n) c), s = a_max dt, n = min(K, floor(c / s)) (the steps
    still on the ramp); the least c is found by bisection (60 halvings)."""
    dt, step = sc.dt_s, _ramp(sc, 0)
    K = np.asarray(steps, dtype=float)
    lo, hi = np.zeros(len(K)), np.full(len(K), _speed_cap(sc))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        n = np.minimum(K, np.floor(mid / step))
        covered = dt * (step * n * (n + 1.0) / 2.0 + (K - n) * mid)
        enough = covered >= distance_m
        hi = np.where(enough, mid, hi)
        lo = np.where(enough, lo, mid)
    return hi


#: Arrival steps evaluated one by one up to this many; beyond, the floor is taken over
#: intervals of steps with each term at its least over the interval (still a bound).
EXACT_STEPS = 20_000


def best_cnr_linear(sc: Scenario) -> float:
    """gamma*: an upper bound on every step's CNR (linear) over the run, or inf where the
    channel is a measured trace (no model to bound it: the communication floor is then 0)."""
    ch = sc.channel
    if ch.kind != "model":
        return math.inf
    bs = sc.base_station.position
    sx, sy = sc.robot.start[:2]
    reach = _speed_cap(sc) * sc.max_duration_s
    d = max(ch.min_distance_m, math.hypot(sx - bs[0], sy - bs[1]) - reach)
    gain_dB = physics.best_path_gain_dB(d, ch)
    if sc.max_steps > EXACT_STEPS:   # too many draws to read: the fading is left unbounded
        return math.inf
    fading = 0.0
    for k in range(sc.max_steps):   # the channel's own draws (services/channel/model.py)
        rng = streams.stream(sc.seed, k, streams.FADING)
        phase, re, im = rng.random(), rng.standard_normal(), rng.standard_normal()
        fading = max(fading, rician_power_gain(ch.los_K_dB, phase, re, im),
                     rician_power_gain(ch.nlos_K_dB, phase, re, im))
    return 10.0 ** ((gain_dB - ch.noise_dBm) / 10.0) * fading


def energy_floor(sc: Scenario, lost_Mb: float = 0.0, arrival_s: float | None = None,
                 gamma_best: float | None = None) -> EnergyFloor | None:
    """The floor over every arrival time (module docstring), or at ``arrival_s`` only; for
    a run that loses ``lost_Mb``. None if no run can reach the goal within max_duration_s.
    ``gamma_best``: best_cnr_linear(sc), when the caller has it already."""
    rb, dt = sc.robot, sc.dt_s
    distance = _distance_m(sc)
    k_fastest = _min_steps(sc, distance)
    k_min, k_max = k_fastest, sc.max_steps
    if arrival_s is not None:
        k_min = k_max = max(int(round(arrival_s / dt)), k_fastest)
    if k_min > k_max:
        return None
    first = max(k_min, 1)
    if k_max - first + 1 <= EXACT_STEPS:
        steps = early = late = np.arange(first, k_max + 1)
    else:
        # Intervals [early, late] of arrival steps: the kinetic term falls with K (taken at
        # the interval's end), idle and communication rise with it (taken at its start).
        edges = np.unique(np.linspace(first, k_max + 1, EXACT_STEPS + 1).astype(int))
        early, late = edges[:-1], edges[1:] - 1
        steps = early
    time_s = steps * dt
    rolling = 2.0 * rb.friction_mu * rb.mass_kg * rb.gravity_mps2 * distance
    kinetic = 0.5 * rb.mass_kg * _peak_speed(sc, distance, late) ** 2 if distance > 0 \
        else np.zeros(len(steps))
    idle = rb.idle_power_W * early * dt
    gamma = best_cnr_linear(sc) if gamma_best is None else gamma_best
    must_send_Mb = np.maximum(sc.buffer.initial_Mb + sc.buffer.psi_Mbps * early * dt
                              - sc.buffer.max_Mb - lost_Mb, 0.0)
    ch = sc.channel
    per_Mb = physics.energy_per_Mb_at_low_rate(gamma, ch)
    comm = per_Mb * must_send_Mb
    total = rolling + kinetic + idle + comm
    i = int(np.argmin(total))
    return EnergyFloor(total_J=float(total[i]), rolling_J=float(rolling), kinetic_J=float(kinetic[i]),
                       idle_J=float(idle[i]), comm_J=float(comm[i]), arrival_s=float(time_s[i]),
                       distance_m=distance, min_arrival_s=k_fastest * dt)
