"""The summary of a run, computed from its recorded messages alone.

A run of K applied steps has messages for steps 0..K: step K carries the final state
(the goal reached, or the time limit), and its commands are computed but never applied.
Energies and counts are over the applied steps 0..K-1 (see services/world/energy.py for
the energy model); buffer, clearance and collision figures are over the states 0..K.
The motion is the one the world applied: command k is read from state k+1's
``last_command``, after the world's limits (services/world/core.py ``limit``). A genuine
run's safety/command passes those limits bit for bit, so this is the filter's command; a
corrupt one that the world clamped is counted as corrected, and the energy is that of
what the robot did.

``drain_energy_J``: nothing in the NMPC cost rewards an empty buffer, so a method can
look cheap by arriving full (docs/model.md, "Energy"). This is the energy to send the final
buffer at the hardware rate in the channel expected at the final position (expected gain,
no fading, with the final step's LOS state), sensors off.

``reverse_m`` and ``slow_away_s`` say whether a method detours or hovers: the distance
driven in reverse, and the time spent below 0.1 m/s farther than 0.5 m from the start and
the goal (motion_quality).

Time has a price only with ``robot.idle_power_W`` > 0: ``idle_energy_J`` = idle power x
time to goal, part of ``total_energy_J`` (0 by default, the paper's evaluation).
``energy_floor_J`` is a lower bound on the total energy of any run of this scenario and
seed that reaches the goal without losing data, whatever its method (orchestrator/floor.py;
``energy_floor_at_arrival_J``: the same bound for a run arriving when this one did).
``planner_status`` is the planner's status of the first step (what the references chose:
best_fixed_rate's plan, offline_optimum's winning warm start).

Fair accounting beside the energies: ``sent_Mb`` is what was delivered by arrival,
``energy_per_delivered_Gb_J`` the total energy over it, and ``comm_energy_expected_J`` the
communication energy of the same rates sent over the same geometry without the fading
(each step's CNR less its fading draw): Rician fading makes fixed-rate NLOS energy
heavy-tailed, and this separates what the geometry costs from what the fading tail adds.
"""

from __future__ import annotations

import math
from array import array
from collections import defaultdict
from typing import Iterable

import numpy as np

from orchestrator.floor import best_cnr_linear, energy_floor
from services import methods
from services.channel import plugins as channel_plugins
from services.world import motion as obstacle_motions
from services import protocol as p
from services.channel.model import cnr_dB, path_gain_dB, required_power_W
from services.settings import Scenario
from services.world.energy import comm_energy_J, motion_energy_J

def group_by_step(messages: Iterable[tuple[str, dict]]) -> dict[int, dict[str, dict]]:
    steps: dict[int, dict[str, dict]] = defaultdict(dict)
    for topic, msg in messages:
        steps[msg["step"]][topic] = msg
    return dict(steps)


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p95": None, "max": None}
    arr = np.asarray(values)
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)),
            "max": float(arr.max())}


def at_goal(scenario: Scenario, state_msg: dict) -> bool:
    r = state_msg["robot"]
    gx, gy = scenario.robot.goal
    return math.hypot(r["x_m"] - gx, r["y_m"] - gy) <= scenario.robot.goal_tolerance_m


#: Within this distance of the start or the goal, driving slowly is starting or arriving.
NEAR_ENDPOINT_M = 0.5
#: Below this speed the robot counts as waiting or creeping.
SLOW_SPEED_MPS = 0.1


def motion_quality(scenario: Scenario, states: list[dict], cmds: list[dict]) -> tuple[float, float]:
    """How the robot moved, from the applied commands: the distance driven in reverse
    (sum of |v_k| dt over v_k < 0) and the time spent below SLOW_SPEED_MPS farther than
    NEAR_ENDPOINT_M from both the start and the goal (hovering or waiting mid-course)."""
    dt = scenario.dt_s
    sx, sy = scenario.robot.start[:2]
    gx, gy = scenario.robot.goal
    reverse_m = sum(-c["v_mps"] * dt for c in cmds if c["v_mps"] < 0.0)
    slow_away_s = 0.0
    for s, c in zip(states, cmds):   # state k is where command k is applied
        x, y = s["robot"]["x_m"], s["robot"]["y_m"]
        away = (math.hypot(x - sx, y - sy) > NEAR_ENDPOINT_M
                and math.hypot(x - gx, y - gy) > NEAR_ENDPOINT_M)
        if away and abs(c["v_mps"]) < SLOW_SPEED_MPS:
            slow_away_s += dt
    return reverse_m, slow_away_s


class SummaryBuilder:
    """The summary of a run, built as its messages come, in any order.

    A run's messages are not kept: each one leaves a few numbers in per-step columns
    (``array('d')``, 8 bytes each, about 150 bytes per step in all), so a 100,000-step run
    needs ~15 MB here instead of the ~2 GB its messages would. The last world/state and
    each service's last bus/stats are kept whole. ``summary()`` is what ``summarize`` of
    the same messages gives.
    """

    COLUMNS = ("v", "omega", "intervened", "infeasible", "fallback", "tx_power", "rate_sent",
               "violation", "los", "cnr_no_fading", "x", "y", "clearance", "buffer", "solve",
               "solver_failed", "qp", "slack")

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.col = {name: array("d") for name in self.COLUMNS}
        self.final: dict | None = None      # the world/state of the highest step
        self.bus_stats: dict[str, dict] = {}   # service -> its bus/stats of the highest step
        self.fallback_sources: dict[int, str] = {}
        self.first_planner_status: tuple[int, str] | None = None

    def _put(self, name: str, step: int, value: float) -> None:
        column = self.col[name]
        if len(column) <= step:
            column.extend([math.nan] * (step + 1 - len(column)))
        column[step] = value

    def add(self, topic: str, m: dict) -> None:
        k = m["step"]
        if topic == p.WORLD_STATE:
            r = m["robot"]
            self._put("x", k, r["x_m"])
            self._put("y", k, r["y_m"])
            self._put("buffer", k, m["buffer_Mb"])
            self._put("clearance", k, min((math.hypot(r["x_m"] - o["x_m"], r["y_m"] - o["y_m"])
                                           for o in m["obstacles"]), default=math.inf))
            if k >= 1:   # the command applied at step k-1
                self._put("v", k - 1, m["last_command"]["v_mps"])
                self._put("omega", k - 1, m["last_command"]["omega_radps"])
            if self.final is None or k >= self.final["step"]:
                self.final = m
        elif topic == p.SAFETY_COMMAND:
            self._put("intervened", k, m["intervened"])
            self._put("infeasible", k, not m["feasible"])
            self._put("fallback", k, m["nominal_source"] != "planner")
            if m["nominal_source"] != "planner":
                self.fallback_sources[k] = m["nominal_source"]
        elif topic == p.CHANNEL_TX:
            self._put("tx_power", k, m["tx_power_W"])
            self._put("rate_sent", k, m["rate_sent_Mbps"])
            self._put("violation", k, m["power_violation"])
        elif topic == p.CHANNEL_LINK:
            self._put("los", k, m["los"])
            self._put("cnr_no_fading", k, m["cnr_dB"] - m["fading_dB"])
        elif topic == p.PLANNER_STATS:
            self._put("solve", k, m["solve_ms"])
            if self.first_planner_status is None or k < self.first_planner_status[0]:
                self.first_planner_status = (k, m["status"])
        elif topic == p.PLANNER_COMMAND:
            self._put("solver_failed", k, not m["solver_ok"])
        elif topic == p.SAFETY_STATS:
            self._put("qp", k, m["qp_ms"])
        elif topic == p.ORCHESTRATOR_STATS:
            self._put("slack", k, m["slack_ms"])
        elif topic in _BUS_STATS:
            service = _BUS_STATS[topic]
            if service not in self.bus_stats or k >= self.bus_stats[service]["step"]:
                self.bus_stats[service] = m

    def _column(self, name: str, n: int | None = None) -> np.ndarray:
        """A column as an array over steps 0..n-1 (all steps seen if n is None), NaN where
        a step had no such message."""
        values = np.frombuffer(self.col[name], dtype=float) if len(self.col[name]) else np.zeros(0)
        if n is None:
            return values.copy()
        out = np.full(n, math.nan)
        out[:min(n, len(values))] = values[:n]
        return out

    def summary(self) -> dict:
        sc, final = self.scenario, self.final
        if final is None:
            raise ValueError("no world/state message: nothing to summarise")
        K = final["step"]   # the applied steps are 0..K-1
        dt = sc.dt_s
        ch = sc.channel
        v, omega = self._column("v", K), self._column("omega", K)
        tx_power, rate_sent = self._column("tx_power", K), self._column("rate_sent", K)
        los, cnr_no_fading = self._column("los", K), self._column("cnr_no_fading", K)
        motion = motion_energy_J(list(v), list(omega), sc.robot, dt)
        comm = comm_energy_J(list(tx_power), dt)
        idle = sc.robot.idle_power_W * K * dt
        total = motion + comm + idle
        gamma_best = best_cnr_linear(sc)
        floor = energy_floor(sc, gamma_best=gamma_best)
        floor_then = energy_floor(sc, arrival_s=K * dt, gamma_best=gamma_best)
        comm_expected = comm_energy_J([required_power_W(r, c, ch)
                                       for r, c in zip(rate_sent, cnr_no_fading)], dt)
        states = ~np.isnan(self._column("x"))   # steps that have a state
        clearances = self._column("clearance")[states]
        buffers = self._column("buffer")[states]

        solve_all = self._column("solve")
        qp_all = self._column("qp")
        solve = [float(x) for x in solve_all if not math.isnan(x)]
        qp = [float(x) for x in qp_all if not math.isnan(x)]
        n = min(len(solve_all), len(qp_all))
        compute = solve_all[:n] + qp_all[:n]
        compute = compute[~np.isnan(compute)]

        # Drain energy: expected channel at the final position, final LOS state.
        r = final["robot"]
        bs = sc.base_station.position
        los_col = self._column("los")
        los_final = bool(los_col[K]) if K < len(los_col) and not math.isnan(los_col[K]) else True
        expected_cnr = cnr_dB(path_gain_dB(math.hypot(r["x_m"] - bs[0], r["y_m"] - bs[1]),
                                           los_final, ch), 0.0, ch)
        drain_time_s = final["buffer_Mb"] / ch.rate_max_Mbps if ch.rate_max_Mbps > 0 else math.inf
        drain = required_power_W(ch.rate_max_Mbps, expected_cnr, ch) * drain_time_s

        # How the robot moved: reverse distance, slow time away from start and goal.
        sx, sy = sc.robot.start[:2]
        gx, gy = sc.robot.goal
        x, y = self._column("x", K), self._column("y", K)
        away = (np.hypot(x - sx, y - sy) > NEAR_ENDPOINT_M) & (np.hypot(x - gx, y - gy) > NEAR_ENDPOINT_M)
        reverse_m = float(sum(-vk * dt for vk in v if vk < 0.0))
        slow_away_s = float(np.count_nonzero(away & (np.abs(v) < SLOW_SPEED_MPS))) * dt

        rejected = {svc: dict(self.bus_stats[svc]["rejected_by_topic"])
                    for svc in p.SERVICES if svc in self.bus_stats}
        count = lambda name, n=K: int(np.nansum(self._column(name, n)))  # noqa: E731
        return {
            "scenario": sc.name,
            "method": sc.planner.method,
            "method_source": methods.record(sc.planner.method),
            # The built-in planners predict with the paper's expected channel whatever the
            # channel is: whether that is this channel's model (services/channel/plugins.py).
            "channel_source": channel_plugins.record(ch.kind),
            "obstacle_motion_source": obstacle_motions.record(sc.obstacle_motion),
            "seed": sc.seed,
            "power_policy": ch.power_policy,
            "safety_enabled": sc.safety.enabled,
            "psi_Mbps": sc.buffer.psi_Mbps,
            "steps": K,
            "duration_s": K * dt,
            "reached_goal": at_goal(sc, final),
            "motion_energy_J": motion,
            "comm_energy_J": comm,
            "idle_energy_J": idle,
            "total_energy_J": total,
            "energy_floor_J": floor.total_J if floor else None,
            "energy_floor_at_arrival_J": floor_then.total_J if floor_then else None,
            "energy_floor": floor.as_dict() if floor else None,
            "lost_Mb": final["lost_Mb"],
            "sent_Mb": final["sent_Mb"],
            "energy_per_delivered_Gb_J": (total / (final["sent_Mb"] / 1000.0)
                                          if final["sent_Mb"] > 0 else None),
            "comm_energy_expected_J": comm_expected,
            "max_buffer_Mb": float(buffers.max()),
            "min_buffer_Mb": float(buffers.min()),
            "final_buffer_Mb": final["buffer_Mb"],
            "drain_energy_J": drain,
            "power_violations": count("violation"),
            "max_tx_power_W": float(np.nanmax(tx_power)) if K else 0.0,
            "nlos_steps": int(np.count_nonzero(los == 0.0)),
            "nlos_tx_steps": int(np.count_nonzero((los == 0.0) & (rate_sent > 0))),
            "reverse_m": reverse_m,
            "slow_away_s": slow_away_s,
            "min_clearance_m": float(clearances.min()),
            "collisions": int(np.count_nonzero(clearances < sc.safety.r_safe_m)),
            "cbf_interventions": count("intervened"),
            "cbf_infeasible": count("infeasible"),
            "planner_failures": count("solver_failed", None),
            "fallback_commands": count("fallback"),
            "solve_ms": _percentiles(solve),
            "qp_ms": _percentiles(qp),
            "cycle_ms": dt * 1e3,   # a step whose compute exceeds it misses the real-time cycle
            "deadline_misses": int(np.count_nonzero(compute > dt * 1e3)),
            "rejected_messages": rejected,
            "planner_status": self.first_planner_status[1] if self.first_planner_status else None,
        }

    def realtime_summary(self, lateness_ms: list[float]) -> dict:
        """Real-time mode: deadline misses are steps whose filter answered without the
        planner (fallback) or after the deadline; lateness is measured when the late
        answer arrives."""
        fallbacks = sorted(self.fallback_sources)
        slack_all = self._column("slack")
        slack = slack_all[~np.isnan(slack_all)]
        late_filter = [k for k, value in enumerate(slack_all) if value < 0]
        return {
            "realtime": True,
            "deadline_misses": len(set(fallbacks) | set(late_filter)),
            "fallback_steps": fallbacks,
            "fallback_sources": {src: sum(1 for k in fallbacks if self.fallback_sources[k] == src)
                                 for src in ("previous_plan", "brake")},
            "lateness_ms": _percentiles(lateness_ms),
            "slack_ms": {"min": float(slack.min()) if len(slack) else None,
                         "median": float(np.median(slack)) if len(slack) else None},
        }


_BUS_STATS = {p.bus_stats(svc): svc for svc in p.SERVICES}


def summarize(scenario: Scenario, messages: Iterable[tuple[str, dict]]) -> dict:
    builder = SummaryBuilder(scenario)
    for topic, message in messages:
        builder.add(topic, message)
    return builder.summary()


def format_summary(s: dict) -> str:
    goal = "reached the goal" if s["reached_goal"] else "did NOT reach the goal"
    lines = [
        f"{s['scenario']} / {s['method']} / seed {s['seed']} ({s['power_policy']} power policy): "
        f"{goal} in {s['duration_s']:.1f} s ({s['steps']} steps)"
        + ("; the planner was an external process (the scenario's planner.method did not run)"
           if "planner" in s.get("external_services", ()) else "")
        + (f"; channel '{s['channel_source']['name']}', which the planners' prediction (the "
           "paper's expected channel) does not model"
           if s.get("channel_source") and not s["channel_source"]["paper_prediction"] else ""),
        f"  energy   total {s['total_energy_J']:.1f} J = motion {s['motion_energy_J']:.1f} J "
        f"+ communication {s['comm_energy_J']:.3g} J"
        + (f" + idle {s['idle_energy_J']:.1f} J" if s.get("idle_energy_J") else "")
        + (f"; floor {s['energy_floor_J']:.1f} J (no run of this seed spends less; "
           f"{s['energy_floor_at_arrival_J']:.1f} J arriving at {s['duration_s']:.1f} s)"
           if s.get("energy_floor_J") is not None and s.get("reached_goal") else ""),
        f"  buffer   final {s['final_buffer_Mb']:.0f} Mb (drain {s['drain_energy_J']:.3g} J), "
        f"range [{s['min_buffer_Mb']:.0f}, {s['max_buffer_Mb']:.0f}] Mb, lost {s['lost_Mb']:.1f} Mb",
        f"  link     {s['nlos_steps']} NLOS steps, {s['nlos_tx_steps']} sending in NLOS, "
        f"{s['power_violations']} power violations (max {s['max_tx_power_W']:.3g} W)",
        f"  safety   min clearance {s['min_clearance_m']:.2f} m, {s['collisions']} collision steps, "
        f"{s['cbf_interventions']} CBF interventions, {s['cbf_infeasible']} infeasible "
        f"(no command safe over the filter's horizon)",
    ]
    sm = s["solve_ms"]
    if sm["median"] is not None:
        lines.append(f"  compute  planner solve median {sm['median']:.1f} ms, p95 {sm['p95']:.1f} ms, "
                     f"max {sm['max']:.1f} ms; {s['deadline_misses']} steps over {s['cycle_ms']:.0f} ms")
    if s.get("realtime"):
        late = s["lateness_ms"]
        sources = ", ".join(f"{n} {name.replace('_', ' ')}" for name, n in s["fallback_sources"].items())
        lines.append(f"  realtime {s['deadline_misses']} deadline misses (fallbacks: {sources or 'none'}), "
                     f"min slack {s['slack_ms']['min']:.1f} ms"
                     + (f", planner late by median {late['median']:.1f} ms, max {late['max']:.1f} ms"
                        if late["median"] is not None else ""))
    return "\n".join(lines)
