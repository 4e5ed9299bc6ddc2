"""The emulated 28 GHz link (paper Sec. II-B, V-A; docs/model.md "Channel").

Equations, in the paper's symbols:

    d        = max(|p - p_BS|, d_min)
    H_PL,dB  = C_PL - 10 eta log10(d)                        (LOS or NLOS parameters)
    |h|^2    , h = sqrt(K/(K+1)) e^{j phi} + sqrt(1/(K+1)) CN(0, 1),   E|h|^2 = 1
    gamma_dB = H_PL,dB + 10 log10|h|^2 - sigma^2_dBm         (docs/model.md decision: dB domain)
    P_T(R)   = (2^{R/B} - 1) ln(5 p_BER) / (-1.5 gamma)                               [W]
    R^P_max  = B log2(1 + (-1.5 gamma P_max) / ln(5 p_BER))

LOS/NLOS: the link is NLOS when the segment robot-BS intersects any obstacle's blocking
disc (radius ``radius_m`` of the obstacle).

Fading is drawn independently per step (at 28 GHz the robot moves ~10 wavelengths per
step) from the stream (seed, step, FADING), with the same underlying normal draws whatever
the LOS state or the method, so runs of different methods are paired.

Transmission (``ChannelModel.transmit``): the robot cannot send more than it holds,
R_sent <= (L + psi dt) / dt, nor above the hardware limit. Under the ``report`` power
policy (the paper's) it sends the commanded rate and the power above P_max counts as a
violation; under ``clip`` the radio obeys P_max and sends at most R^P_max(gamma).
"""

from __future__ import annotations

import math
from typing import Iterable

from services import streams
# The formulas live in services/channel/physics.py; imported here by the names the
# channel's users have always used.
from services.channel.physics import (LN10_OVER_10, cnr_dB, line_of_sight,  # noqa: F401
                                      max_rate_for_power_Mbps, path_gain_dB,
                                      point_segment_distance, required_power_W,
                                      rician_power_gain, segment_hits_disc)
from services.settings import Scenario
from services.types import Link, Obstacle, Pose, Transmission

# ----------------------------------------------------------------------------- the core

class ChannelModel:
    """Per step: ``link`` (geometry + fading) and ``transmit`` (rate -> power)."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.ch = scenario.channel
        self.bs = scenario.base_station.position

    def fading_dB(self, step: int, los: bool) -> float:
        rng = streams.stream(self.scenario.seed, step, streams.FADING)
        phase, re, im = rng.random(), rng.standard_normal(), rng.standard_normal()
        K_dB = self.ch.los_K_dB if los else self.ch.nlos_K_dB
        return 10.0 * math.log10(rician_power_gain(K_dB, phase, re, im))

    def link(self, step: int, pose: Pose, obstacles: Iterable[Obstacle]) -> Link:
        los = line_of_sight(pose.x_m, pose.y_m, self.bs, obstacles)
        distance = math.hypot(pose.x_m - self.bs[0], pose.y_m - self.bs[1])
        gain = path_gain_dB(distance, los, self.ch)
        fading = self.fading_dB(step, los)
        return Link(los=los, distance_m=distance, path_gain_dB=gain, fading_dB=fading,
                    cnr_dB=cnr_dB(gain, fading, self.ch))

    def transmit(self, link: Link, rate_cmd_Mbps: float, buffer_Mb: float) -> Transmission:
        dt = self.scenario.dt_s
        psi = self.scenario.buffer.psi_Mbps
        # What the buffer holds by the end of the step bounds what can leave it.
        deliverable = max(0.0, (buffer_Mb + psi * dt) / dt)
        rate = min(max(rate_cmd_Mbps, 0.0), deliverable, self.ch.rate_max_Mbps)
        rate_max_power = max_rate_for_power_Mbps(link.cnr_dB, self.ch.p_max_W, self.ch)
        if self.ch.power_policy == "clip":
            rate = min(rate, rate_max_power)
        power = required_power_W(rate, link.cnr_dB, self.ch)
        # A relative tolerance: a clipped rate sits exactly at P_max up to rounding.
        violation = power > self.ch.p_max_W * (1.0 + 1e-9)
        return Transmission(rate_cmd_Mbps=rate_cmd_Mbps, rate_sent_Mbps=rate, tx_power_W=power,
                            power_violation=violation, rate_max_power_Mbps=rate_max_power)
