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
from services.settings import ChannelSettings, Scenario
from services.types import Link, Obstacle, Pose, Transmission

LN10_OVER_10 = math.log(10.0) / 10.0


# ----------------------------------------------------------------------------- pure formulas

def path_gain_dB(distance_m: float, los: bool, ch: ChannelSettings) -> float:
    """H_PL,dB of the slope-intercept model (negative: a loss)."""
    d = max(distance_m, ch.min_distance_m)
    if los:
        return ch.los_C_dB - 10.0 * ch.los_eta * math.log10(d)
    return ch.nlos_C_dB - 10.0 * ch.nlos_eta * math.log10(d)


def segment_hits_disc(ax: float, ay: float, bx: float, by: float,
                      cx: float, cy: float, radius: float) -> bool:
    """True when the segment a-b comes closer than ``radius`` to the centre c."""
    return point_segment_distance(cx, cy, ax, ay, bx, by) < radius


def point_segment_distance(px: float, py: float, ax: float, ay: float,
                           bx: float, by: float) -> float:
    abx, aby = bx - ax, by - ay
    length2 = abx * abx + aby * aby
    if length2 <= 0.0:
        return math.hypot(px - ax, py - ay)
    # Clamp the projection to the segment: an obstacle behind the robot or behind the
    # base station does not block.
    s = min(1.0, max(0.0, ((px - ax) * abx + (py - ay) * aby) / length2))
    return math.hypot(px - (ax + s * abx), py - (ay + s * aby))


def line_of_sight(x_m: float, y_m: float, bs: tuple[float, float],
                  obstacles: Iterable[Obstacle]) -> bool:
    return not any(segment_hits_disc(x_m, y_m, bs[0], bs[1], o.x_m, o.y_m, o.radius_m)
                   for o in obstacles)


def rician_power_gain(K_dB: float, phase_uniform: float, normal_re: float,
                      normal_im: float) -> float:
    """|h|^2 for h = sqrt(K/(K+1)) e^{j phi} + sqrt(1/(K+1)) CN(0,1).

    ``phase_uniform`` in [0, 1) gives phi; ``normal_re``/``normal_im`` are standard normal
    draws (CN(0,1) = (re + j im)/sqrt(2)). Taking the draws as arguments keeps the same
    randomness for LOS and NLOS (K only scales it).
    """
    K = 10.0 ** (K_dB / 10.0)
    phi = 2.0 * math.pi * phase_uniform
    los_amp = math.sqrt(K / (K + 1.0))
    scatter = math.sqrt(1.0 / (K + 1.0)) / math.sqrt(2.0)
    re = los_amp * math.cos(phi) + scatter * normal_re
    im = los_amp * math.sin(phi) + scatter * normal_im
    return re * re + im * im


def cnr_dB(path_gain: float, fading: float, ch: ChannelSettings) -> float:
    return path_gain + fading - ch.noise_dBm


def required_power_W(rate_Mbps: float, cnr: float, ch: ChannelSettings) -> float:
    """P_T for rate R at CNR gamma (MQAM, target BER). Zero rate costs zero power."""
    if rate_Mbps <= 0.0:
        return 0.0
    spectral_efficiency = rate_Mbps / ch.bandwidth_MHz
    # expm1 keeps precision at small rates; exp(-gamma_dB ln10/10) avoids overflow of gamma.
    return (math.expm1(spectral_efficiency * math.log(2.0)) * math.log(5.0 * ch.p_ber) / -1.5
            * math.exp(-cnr * LN10_OVER_10))


def max_rate_for_power_Mbps(cnr: float, power_W: float, ch: ChannelSettings) -> float:
    """R^P_max(gamma): the highest rate that power_W sustains at CNR gamma."""
    gamma = math.exp(cnr * LN10_OVER_10)
    return ch.bandwidth_MHz * math.log2(1.0 + (-1.5 * gamma * power_W) / math.log(5.0 * ch.p_ber))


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
