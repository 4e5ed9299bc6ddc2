"""Channel service: the link at the robot's true position, then the transmission.

``channel.kind`` chooses the core: "model" (services/channel/model.py: path loss and Rician
fading), "trace" (services/channel/trace.py: a measured channel, docs/traces.md) or a
plugin's (services/channel/plugins.py). All publish the same keys and fields.

Reads:  world/state (k); channel/link (k) and safety/command (k) for the transmission
Writes: channel/link (k), channel/tx (k)
"""

from __future__ import annotations

from services import protocol as p
from services.channel import plugins
from services.component import Component, Reaction
from services.settings import Scenario


class ChannelComponent(Component):
    name = "channel"

    contract = (
        Reaction("link", ((p.WORLD_STATE, 0),), (p.CHANNEL_LINK,), "on_state"),
        Reaction("tx", ((p.WORLD_STATE, 0), (p.CHANNEL_LINK, 0), (p.SAFETY_COMMAND, 0)),
                 (p.CHANNEL_TX,), "on_command"),
    )

    def __init__(self, scenario: Scenario):
        # channel.kind names the core: built-in or a plugin (services/channel/plugins.py).
        self.model = plugins.channel(scenario.channel.kind).create(scenario)

    def on_state(self, step: int, inputs: dict) -> dict:
        obs = p.observation_of(inputs[p.WORLD_STATE])
        return {p.CHANNEL_LINK: p.link_body(self.model.link(step, obs.pose, obs.obstacles))}

    def on_command(self, step: int, inputs: dict) -> dict:
        tx = self.model.transmit(p.link_of(inputs[p.CHANNEL_LINK]),
                                 p.command_of(inputs[p.SAFETY_COMMAND]).rate_Mbps,
                                 p.observation_of(inputs[p.WORLD_STATE]).buffer_Mb)
        return {p.CHANNEL_TX: p.tx_body(tx)}


COMPONENT = ChannelComponent
