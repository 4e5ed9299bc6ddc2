"""Channel service: the link at the robot's true position, then the transmission.

``channel.kind`` chooses the core: "model" (services/channel/model.py: path loss and Rician
fading) or "trace" (services/channel/trace.py: a measured channel, docs/traces.md). Both
publish the same keys and fields.

Reads:  world/state (k); channel/link (k) and safety/command (k) for the transmission
Writes: channel/link (k), channel/tx (k)
"""

from __future__ import annotations

from services import protocol as p
from services.channel.model import ChannelModel, Link
from services.channel.trace import TraceChannel
from services.component import Component, Reaction
from services.settings import Scenario


class ChannelComponent(Component):
    name = "channel"

    def __init__(self, scenario: Scenario):
        trace = scenario.channel.kind == "trace"
        self.model = TraceChannel(scenario) if trace else ChannelModel(scenario)
        self.reactions = (
            Reaction("link", ((p.WORLD_STATE, 0),), (p.CHANNEL_LINK,), self.on_state),
            Reaction("tx", ((p.WORLD_STATE, 0), (p.CHANNEL_LINK, 0), (p.SAFETY_COMMAND, 0)),
                     (p.CHANNEL_TX,), self.on_command),
        )

    def on_state(self, step: int, inputs: dict) -> dict:
        obs = p.observation_of(inputs[p.WORLD_STATE])
        link = self.model.link(step, obs.pose, obs.obstacles)
        return {p.CHANNEL_LINK: {"los": link.los, "distance_m": link.distance_m,
                                 "path_gain_dB": link.path_gain_dB, "fading_dB": link.fading_dB,
                                 "cnr_dB": link.cnr_dB}}

    def on_command(self, step: int, inputs: dict) -> dict:
        lk = inputs[p.CHANNEL_LINK]
        link = Link(los=lk["los"], distance_m=lk["distance_m"], path_gain_dB=lk["path_gain_dB"],
                    fading_dB=lk["fading_dB"], cnr_dB=lk["cnr_dB"])
        tx = self.model.transmit(link, inputs[p.SAFETY_COMMAND]["rate_Mbps"],
                                 inputs[p.WORLD_STATE]["buffer_Mb"])
        return {p.CHANNEL_TX: {"rate_cmd_Mbps": tx.rate_cmd_Mbps, "rate_sent_Mbps": tx.rate_sent_Mbps,
                               "tx_power_W": tx.tx_power_W, "power_violation": tx.power_violation,
                               "rate_max_power_Mbps": tx.rate_max_power_Mbps}}
