"""An example channel model for mmwave-cosim (docs/extending.md): Gilbert-Elliott blockage.

Besides the people's shadows of the paper's model, the link is blocked by a two-state
Markov chain, as by traffic the scenario does not draw: from "good" it turns "bad" with
probability P_BLOCK per step and from "bad" back with P_CLEAR (a mean blockage of
1 / P_CLEAR steps). In "bad" the link is NLOS whatever the geometry. The chain's draws come
from the run's seed (one generator per step, as the fading's), so a seed's run is the same
every time. Transmission (buffer, hardware limit, power policy) is the paper's: the class
changes the link only.
"""

from __future__ import annotations

import math

import numpy as np

from services.channel import physics
from services.channel.model import ChannelModel
from services.types import Link


class GilbertElliottChannel(ChannelModel):
    """the paper's channel plus a Gilbert-Elliott blockage chain (good <-> bad)"""

    paper_prediction = False   # the planners' expected channel knows nothing of the chain
    P_BLOCK = 0.05
    P_CLEAR = 0.25

    def __init__(self, scenario):
        super().__init__(scenario)
        self.bad = False
        self.last_step = -1

    def link(self, step, pose, obstacles) -> Link:
        if step != self.last_step:   # one transition per step, the first time it is asked
            draw = np.random.default_rng([self.scenario.seed, step, 0x6E]).random()
            self.bad = draw < (1.0 - self.P_CLEAR if self.bad else self.P_BLOCK)
            self.last_step = step
        los = not self.bad and physics.line_of_sight(pose.x_m, pose.y_m, self.bs, obstacles)
        distance = math.hypot(pose.x_m - self.bs[0], pose.y_m - self.bs[1])
        gain = physics.path_gain_dB(distance, los, self.ch)
        fading = self.fading_dB(step, los)
        return Link(los=los, distance_m=distance, path_gain_dB=gain, fading_dB=fading,
                    cnr_dB=physics.cnr_dB(gain, fading, self.ch))
