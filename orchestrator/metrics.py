"""The summary of a run, computed from its recorded messages alone.

A run of K applied steps has messages for steps 0..K: step K carries the final state
(the goal reached, or the time limit), and its commands are computed but never applied.
Energies and counts are over the applied steps 0..K-1 (see services/world/energy.py for
the energy model); buffer, clearance and collision figures are over the states 0..K.

``drain_energy_J``: nothing in the NMPC cost rewards an empty buffer, so a method can
look cheap by arriving full (docs/model.md, "Energy"). This is the energy to send the final
buffer at the hardware rate in the channel expected at the final position (expected gain,
no fading, with the final step's LOS state), sensors off.

``reverse_m`` and ``slow_away_s`` say whether a method detours or hovers: the distance
driven in reverse, and the time spent below 0.1 m/s farther than 0.5 m from the start and
the goal (motion_quality).

Fair accounting beside the energies: ``sent_Mb`` is what was delivered by arrival,
``energy_per_delivered_Gb_J`` the total energy over it, and ``comm_energy_expected_J`` the
communication energy of the same rates sent over the same geometry without the fading
(each step's CNR less its fading draw): Rician fading makes fixed-rate NLOS energy
heavy-tailed, and this separates what the geometry costs from what the fading tail adds.
"""

from __future__ import annotations

import math
from collections import defaultdict
from typing import Iterable

import numpy as np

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


def summarize(scenario: Scenario, messages: Iterable[tuple[str, dict]]) -> dict:
    steps = group_by_step(messages)
    states = [steps[k][p.WORLD_STATE] for k in sorted(steps) if p.WORLD_STATE in steps[k]]
    if not states:
        raise ValueError("no world/state message: nothing to summarise")
    final = states[-1]
    applied = [k for k in sorted(steps) if k < final["step"]]
    dt = scenario.dt_s
    r_safe = scenario.safety.r_safe_m

    cmds = [steps[k][p.SAFETY_COMMAND] for k in applied]
    txs = [steps[k][p.CHANNEL_TX] for k in applied]
    links = [steps[k][p.CHANNEL_LINK] for k in applied]
    motion = motion_energy_J([c["v_mps"] for c in cmds], [c["omega_radps"] for c in cmds],
                             scenario.robot, dt)
    comm = comm_energy_J([t["tx_power_W"] for t in txs], dt)
    comm_expected = comm_energy_J(
        [required_power_W(t["rate_sent_Mbps"], lk["cnr_dB"] - lk["fading_dB"], scenario.channel)
         for t, lk in zip(txs, links)], dt)

    clearances = []
    for s in states:
        r = s["robot"]
        clearances.append(min((math.hypot(r["x_m"] - o["x_m"], r["y_m"] - o["y_m"])
                               for o in s["obstacles"]), default=math.inf))
    buffers = [s["buffer_Mb"] for s in states]

    solve = [steps[k][p.PLANNER_STATS]["solve_ms"] for k in sorted(steps)
             if p.PLANNER_STATS in steps[k]]
    qp = [steps[k][p.SAFETY_STATS]["qp_ms"] for k in sorted(steps) if p.SAFETY_STATS in steps[k]]
    compute = [steps[k][p.PLANNER_STATS]["solve_ms"] + steps[k][p.SAFETY_STATS]["qp_ms"]
               for k in sorted(steps) if p.PLANNER_STATS in steps[k] and p.SAFETY_STATS in steps[k]]

    # Drain energy: expected channel at the final position, final LOS state.
    ch = scenario.channel
    r = final["robot"]
    bs = scenario.base_station.position
    final_link = steps[final["step"]].get(p.CHANNEL_LINK)
    los_final = final_link["los"] if final_link else True
    expected_cnr = cnr_dB(path_gain_dB(math.hypot(r["x_m"] - bs[0], r["y_m"] - bs[1]),
                                       los_final, ch), 0.0, ch)
    drain_time_s = final["buffer_Mb"] / ch.rate_max_Mbps if ch.rate_max_Mbps > 0 else math.inf
    drain = required_power_W(ch.rate_max_Mbps, expected_cnr, ch) * drain_time_s

    reverse_m, slow_away_s = motion_quality(scenario, states, cmds)

    last = steps[max(steps)]
    rejected = {svc: dict(last[p.bus_stats(svc)]["rejected_by_topic"])
                for svc in p.SERVICES if p.bus_stats(svc) in last}

    return {
        "scenario": scenario.name,
        "method": scenario.planner.method,
        "seed": scenario.seed,
        "power_policy": ch.power_policy,
        "safety_enabled": scenario.safety.enabled,
        "psi_Mbps": scenario.buffer.psi_Mbps,
        "steps": len(applied),
        "duration_s": len(applied) * dt,
        "reached_goal": at_goal(scenario, final),
        "motion_energy_J": motion,
        "comm_energy_J": comm,
        "total_energy_J": motion + comm,
        "lost_Mb": final["lost_Mb"],
        "sent_Mb": final["sent_Mb"],
        "energy_per_delivered_Gb_J": ((motion + comm) / (final["sent_Mb"] / 1000.0)
                                      if final["sent_Mb"] > 0 else None),
        "comm_energy_expected_J": comm_expected,
        "max_buffer_Mb": max(buffers),
        "min_buffer_Mb": min(buffers),
        "final_buffer_Mb": final["buffer_Mb"],
        "drain_energy_J": drain,
        "power_violations": sum(1 for t in txs if t["power_violation"]),
        "max_tx_power_W": max((t["tx_power_W"] for t in txs), default=0.0),
        "nlos_steps": sum(1 for lk in links if not lk["los"]),
        "nlos_tx_steps": sum(1 for lk, t in zip(links, txs) if not lk["los"] and t["rate_sent_Mbps"] > 0),
        "reverse_m": reverse_m,
        "slow_away_s": slow_away_s,
        "min_clearance_m": min(clearances),
        "collisions": sum(1 for c in clearances if c < r_safe),
        "cbf_interventions": sum(1 for c in cmds if c["intervened"]),
        "cbf_infeasible": sum(1 for c in cmds if not c["feasible"]),
        "planner_failures": sum(1 for k in sorted(steps) if p.PLANNER_COMMAND in steps[k]
                                and not steps[k][p.PLANNER_COMMAND]["solver_ok"]),
        "fallback_commands": sum(1 for c in cmds if c["nominal_source"] != "planner"),
        "solve_ms": _percentiles(solve),
        "qp_ms": _percentiles(qp),
        "cycle_ms": dt * 1e3,   # a step whose compute exceeds it misses the real-time cycle
        "deadline_misses": sum(1 for c in compute if c > dt * 1e3),
        "rejected_messages": rejected,
    }


def realtime_summary(messages, lateness_ms: list[float]) -> dict:
    """Real-time mode: deadline misses are steps whose filter answered without the planner
    (fallback) or after the deadline; lateness is measured when the late answer arrives."""
    steps = group_by_step(messages)
    fallbacks = [k for k in sorted(steps) if p.SAFETY_COMMAND in steps[k]
                 and steps[k][p.SAFETY_COMMAND]["nominal_source"] != "planner"]
    slack = [steps[k][p.ORCHESTRATOR_STATS]["slack_ms"] for k in sorted(steps)
             if p.ORCHESTRATOR_STATS in steps[k]]
    late_filter = [k for k in sorted(steps) if p.ORCHESTRATOR_STATS in steps[k]
                   and steps[k][p.ORCHESTRATOR_STATS]["slack_ms"] < 0]
    return {
        "realtime": True,
        "deadline_misses": len(set(fallbacks) | set(late_filter)),
        "fallback_steps": fallbacks,
        "fallback_sources": {src: sum(1 for k in fallbacks
                                      if steps[k][p.SAFETY_COMMAND]["nominal_source"] == src)
                             for src in ("previous_plan", "brake")},
        "lateness_ms": _percentiles(lateness_ms),
        "slack_ms": {"min": min(slack) if slack else None,
                     "median": float(np.median(slack)) if slack else None},
    }


def format_summary(s: dict) -> str:
    goal = "reached the goal" if s["reached_goal"] else "did NOT reach the goal"
    lines = [
        f"{s['scenario']} / {s['method']} / seed {s['seed']} ({s['power_policy']} power policy): "
        f"{goal} in {s['duration_s']:.1f} s ({s['steps']} steps)",
        f"  energy   total {s['total_energy_J']:.1f} J = motion {s['motion_energy_J']:.1f} J "
        f"+ communication {s['comm_energy_J']:.3g} J",
        f"  buffer   final {s['final_buffer_Mb']:.0f} Mb (drain {s['drain_energy_J']:.3g} J), "
        f"range [{s['min_buffer_Mb']:.0f}, {s['max_buffer_Mb']:.0f}] Mb, lost {s['lost_Mb']:.1f} Mb",
        f"  link     {s['nlos_steps']} NLOS steps, {s['nlos_tx_steps']} sending in NLOS, "
        f"{s['power_violations']} power violations (max {s['max_tx_power_W']:.3g} W)",
        f"  safety   min clearance {s['min_clearance_m']:.2f} m, {s['collisions']} collision steps, "
        f"{s['cbf_interventions']} CBF interventions",
    ]
    sm = s["solve_ms"]
    if sm["median"] is not None:
        lines.append(f"  compute  planner solve median {sm['median']:.1f} ms, p95 {sm['p95']:.1f} ms, "
                     f"max {sm['max']:.1f} ms; {s['deadline_misses']} steps over {s['cycle_ms']:.0f} ms")
    if s.get("realtime"):
        late = s["lateness_ms"]
        lines.append(f"  realtime {s['deadline_misses']} deadline misses ({s['fallback_sources']}), "
                     f"min slack {s['slack_ms']['min']:.1f} ms"
                     + (f", planner late by median {late['median']:.1f} ms, max {late['max']:.1f} ms"
                        if late["median"] is not None else ""))
    return "\n".join(lines)
