"""Planner service: one NMPC decision per step.

Reads:  world/state (k), channel/link (k)
Writes: planner/command (k), planner/stats (k)

The NMPC predicts the channel from its own model (expected gain) and does not use the
measured link; it waits for channel/link only so that the cycle order is total
(state -> link -> command), which makes every recording of a seed identical.
"""

from __future__ import annotations

from services import protocol as p
from services.component import Component, Reaction
from services.planner.nmpc import NmpcPlanner
from services.settings import Scenario


class PlannerComponent(Component):
    name = "planner"

    def __init__(self, scenario: Scenario):
        self.planner = NmpcPlanner(scenario)
        self.reactions = (Reaction("plan", ((p.WORLD_STATE, 0), (p.CHANNEL_LINK, 0)),
                                   (p.PLANNER_COMMAND, p.PLANNER_STATS), self.on_state),)

    def on_state(self, step: int, inputs: dict) -> dict:
        out = self.planner.make_step(p.observation_of(inputs[p.WORLD_STATE]))
        # The whole predicted input sequence: the safety filter's real-time fallback uses
        # its next input when the planner misses a deadline.
        plan_inputs = self.planner.last_plan_inputs
        return {
            p.PLANNER_COMMAND: {**p.command_body(out.command),
                                "plan": [[float(x), float(y)] for x, y in out.plan_xy],
                                "plan_v_mps": [float(v) for v in plan_inputs[:, 0]],
                                "plan_omega_radps": [float(w) for w in plan_inputs[:, 1]],
                                "plan_rate_Mbps": [float(r) for r in out.plan_rate_Mbps],
                                "plan_buffer_Mb": [float(b) for b in out.plan_buffer_Mb],
                                "solver_ok": bool(out.success)},
            p.PLANNER_STATS: {"solve_ms": float(out.solve_ms), "iterations": int(out.iterations),
                              "status": str(out.status)[:200]},
        }
