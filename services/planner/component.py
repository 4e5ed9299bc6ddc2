"""Planner service: one NMPC decision per step.

Reads:  world/state (k), channel/link (k)
Writes: planner/command (k), planner/stats (k)

The NMPC predicts the channel from its own model (expected gain) and does not use the
measured link; it waits for channel/link only so that the cycle order is total
(state -> link -> command), which makes every recording of a seed identical.
"""

from __future__ import annotations

from services import methods
from services import protocol as p
from services.component import Component, Reaction
from services.settings import Scenario


class PlannerComponent(Component):
    name = "planner"
    contract = (Reaction("plan", ((p.WORLD_STATE, 0), (p.CHANNEL_LINK, 0)),
                         (p.PLANNER_COMMAND, p.PLANNER_STATS), "on_state"),)

    def __init__(self, scenario: Scenario):
        # The method's class is imported here: reading the contract (services/dataflow.py)
        # must not load CasADi. An unknown method is an error (services/methods.py).
        self.planner = methods.method(scenario.planner.method).create(scenario)

    def on_state(self, step: int, inputs: dict) -> dict:
        out = self.planner.make_step(p.observation_of(inputs[p.WORLD_STATE]))
        return {p.PLANNER_COMMAND: p.planner_command_body(out),
                p.PLANNER_STATS: p.planner_stats_body(out)}


COMPONENT = PlannerComponent
