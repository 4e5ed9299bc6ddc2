"""World service: applies step k-1's filtered command and sent rate, publishes state_k.

Reads:  orchestrator/tick (k), safety/command (k-1), channel/tx (k-1)
Writes: world/state (k)

An input outside what the robot or the radio can do (a corrupt or spoofed command) is
clamped to the limits before it is applied, and counted (WorldCore.limit).
"""

from __future__ import annotations

from collections import Counter

from services import protocol as p
from services.component import Component, Reaction
from services.settings import Scenario
from services.world.core import WorldCore, WorldState


class WorldComponent(Component):
    name = "world"

    # contiguous: state k is state k-1 advanced by step k-1's inputs, so no step is skipped.
    contract = (Reaction("state", ((p.TICK, 0), (p.SAFETY_COMMAND, -1), (p.CHANNEL_TX, -1)),
                         (p.WORLD_STATE,), "on_tick", contiguous=True),)

    def __init__(self, scenario: Scenario):
        self.core = WorldCore(scenario)
        self.state: WorldState | None = None
        self.corrected: Counter = Counter()

    def on_tick(self, step: int, inputs: dict) -> dict:
        if step == 0:
            self.state = self.core.initial_state()
        else:
            if self.state is None or self.state.step != step - 1:
                raise RuntimeError(f"world: tick {step} does not follow state "
                                   f"{None if self.state is None else self.state.step}")
            command, rate_sent, clamped = self.core.limit(
                self.state, p.command_of(inputs[p.SAFETY_COMMAND]),
                p.tx_of(inputs[p.CHANNEL_TX]).rate_sent_Mbps)
            for name in clamped:   # counted with the rejections (bus stats, summary)
                self.corrected[f"{p.CHANNEL_TX if name == 'rate_sent' else p.SAFETY_COMMAND} "
                               f"{name} clamped"] += 1
            self.state = self.core.advance(self.state, command, rate_sent)
        return {p.WORLD_STATE: p.world_state_body(self.state)}


COMPONENT = WorldComponent
