"""Safety service: the CBF-QP filter between the planner and the world.

Reads:  world/state (k), planner/command (k)   (no one-step delay between the two)
Writes: safety/command (k) (what the world applies), safety/stats (k)
"""

from __future__ import annotations

from services import protocol as p
from services.component import Component, Reaction
from services.safety.cbf import CbfFilter
from services.settings import Scenario


class SafetyComponent(Component):
    name = "safety"

    def __init__(self, scenario: Scenario):
        self.filter = CbfFilter(scenario)
        self.reactions = (Reaction("filter", ((p.WORLD_STATE, 0), (p.PLANNER_COMMAND, 0)),
                                   (p.SAFETY_COMMAND, p.SAFETY_STATS), self.on_command),)

    def on_command(self, step: int, inputs: dict) -> dict:
        out = self.filter.make_step(p.observation_of(inputs[p.WORLD_STATE]),
                                    p.command_of(inputs[p.PLANNER_COMMAND]))
        return {
            p.SAFETY_COMMAND: {**p.command_body(out.command), "intervened": bool(out.intervened),
                               "feasible": bool(out.feasible),
                               # No obstacle: +inf, sent as the schema's largest finite value (JSON has no inf).
                               "min_barrier_m2": min(float(out.min_barrier), 1e12)},
            p.SAFETY_STATS: {"qp_ms": float(out.qp_ms), "status": str(out.status)[:200]},
        }
