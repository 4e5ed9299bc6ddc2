"""The channel's physics, written once (paper Sec. II-B, V-A; docs/model.md "Channel"), in
the forms its users need: scalar (the channel service, the energy floor, the summaries),
numpy over arrays (the fixed-rate search, the plots' CNR maps) and CasADi expressions
(the NMPC's expected channel). tests/test_channel.py checks every form against the scalar one.

    d        = max(|p - p_BS|, d_min)
    H_PL,dB  = C_PL - 10 eta log10(d)                        (LOS or NLOS parameters)
    gamma_dB = H_PL,dB + 10 log10|h|^2 - sigma^2_dBm
    P_T(R)   = (2^{R/B} - 1) c / gamma,   c = ln(5 p_BER) / (-1.5)                     [W]
    R^P_max  = B log2(1 + gamma P_max / c)
    LOS      : no obstacle's blocking disc meets the segment robot - base station

The array and CasADi forms keep the operations of the code they came from, in the same
order, so that moving them here changed no recorded message.
"""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

from services.settings import ChannelSettings
from services.types import Obstacle

LN2 = math.log(2.0)
LN10_OVER_10 = math.log(10.0) / 10.0


def mqam_constant(ch: ChannelSettings) -> float:
    """c = ln(5 p_BER) / (-1.5) > 0 of P_T = (2^(R/B) - 1) c / gamma."""
    return math.log(5.0 * ch.p_ber) / -1.5


# ----------------------------------------------------------------------------- scalar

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


def best_path_gain_dB(distance_m: float, ch: ChannelSettings) -> float:
    """The larger of the LOS and NLOS path gains at ``distance_m`` (the energy floor's
    channel: whichever state is better there)."""
    return max(path_gain_dB(distance_m, True, ch), path_gain_dB(distance_m, False, ch))


def energy_per_Mb_at_low_rate(gamma: float, ch: ChannelSettings) -> float:
    """dE/dMb as R -> 0 at linear CNR gamma: c ln2 / (B gamma) (P_T R^-1 is increasing in
    R, so no rate sends a Mb for less)."""
    return mqam_constant(ch) * LN2 / (ch.bandwidth_MHz * gamma)


# ----------------------------------------------------------------------------- numpy

def path_gain_dB_array(distance_m: np.ndarray, los: np.ndarray, ch: ChannelSettings) -> np.ndarray:
    """path_gain_dB over arrays (distances, LOS flags broadcast together)."""
    d = np.maximum(distance_m, ch.min_distance_m)
    return np.where(los, ch.los_C_dB - 10.0 * ch.los_eta * np.log10(d),
                    ch.nlos_C_dB - 10.0 * ch.nlos_eta * np.log10(d))


def required_power_W_array(rate_Mbps: float, cnr: np.ndarray, ch: ChannelSettings) -> np.ndarray:
    """required_power_W of one rate over an array of CNRs (dB)."""
    if rate_Mbps <= 0.0:
        return np.zeros_like(cnr)
    return (math.expm1(rate_Mbps / ch.bandwidth_MHz * math.log(2.0)) * math.log(5.0 * ch.p_ber)
            / -1.5 * np.exp(-cnr * math.log(10.0) / 10.0))


def blocked_array(x: np.ndarray, y: np.ndarray, bs: tuple[float, float], ox: np.ndarray,
                  oy: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """(C,) NLOS of C robot positions against O obstacles (arrays (O,)): the segment
    robot - base station meets some blocking disc. The projection of each centre is
    clamped to the segment, as in point_segment_distance."""
    ex, ey = x[:, None] - bs[0], y[:, None] - bs[1]          # BS -> robot
    wx, wy = ox[None, :] - bs[0], oy[None, :] - bs[1]
    ll = np.maximum(ex * ex + ey * ey, 1e-12)
    t = np.clip((wx * ex + wy * ey) / ll, 0.0, 1.0)
    return (np.hypot(wx - t * ex, wy - t * ey) < radius[None, :]).any(axis=1)


def los_grid(xs: np.ndarray, ys: np.ndarray, bs: tuple[float, float],
             centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """LOS (True) at every point (xs, ys, any shape) against the base station ``bs``: the
    test of line_of_sight broadcast over (points x obstacles), a zero-length segment
    measured to its end point. Obstacles with a NaN position (absent at that step) never
    block. (The scalar function would take points x obstacles Python calls: seconds per
    figure instead of milliseconds.)"""
    xs = np.asarray(xs, dtype=float)
    ys = np.asarray(ys, dtype=float)
    centres = np.asarray(centres, dtype=float).reshape(-1, 2)
    radii = np.asarray(radii, dtype=float).reshape(-1)
    if centres.shape[0] == 0:
        return np.ones(np.broadcast(xs, ys).shape, dtype=bool)
    ax, ay = xs[..., None], ys[..., None]                 # segment start: the point
    abx, aby = bs[0] - ax, bs[1] - ay                     # segment direction: to the BS
    length2 = abx * abx + aby * aby
    cx, cy = centres[:, 0], centres[:, 1]
    degenerate = length2 <= 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        s = ((cx - ax) * abx + (cy - ay) * aby) / np.where(degenerate, 1.0, length2)
    s = np.where(degenerate, 0.0, np.clip(s, 0.0, 1.0))
    dist = np.hypot(cx - (ax + s * abx), cy - (ay + s * aby))
    with np.errstate(invalid="ignore"):
        blocked = (dist < radii).any(axis=-1)            # NaN < r is False: no block
    return ~blocked


# ----------------------------------------------------------------------------- CasADi

def cnr_dB_of_log10_distance(log10_d, ch: ChannelSettings):
    """(LOS, NLOS) expected CNR in dB (no fading) at log10(d), for symbolic d."""
    return (ch.los_C_dB - 10.0 * ch.los_eta * log10_d - ch.noise_dBm,
            ch.nlos_C_dB - 10.0 * ch.nlos_eta * log10_d - ch.noise_dBm)


def smooth_blocking(ex, ey, d2, wx, wy, radius, sharpness_per_m: float, eps_m: float):
    """How much one disc blocks the segment base station -> robot, in (0, 1): a logistic
    of (radius - distance from its centre to the segment), slope ``sharpness_per_m``. ``(ex,
    ey)`` is the robot and ``(wx, wy)`` the disc's centre relative to the base station, d2
    = max(|e|^2, d_min^2); ``eps_m`` keeps the square root differentiable on the segment."""
    import casadi as ca
    t = ca.fmin(ca.fmax((wx * ex + wy * ey) / d2, 0.0), 1.0)
    qx, qy = wx - t * ex, wy - t * ey
    dist = ca.sqrt(qx * qx + qy * qy + eps_m ** 2)
    return 0.5 * (1.0 + ca.tanh(0.5 * sharpness_per_m * (radius - dist)))


def tx_power_W_expr(rate_Gbps, cnr_dB, ch: ChannelSettings):
    """P_T of a symbolic rate (Gbps) at a symbolic CNR (dB)."""
    import casadi as ca
    return (ca.expm1(LN2 * rate_Gbps / (ch.bandwidth_MHz / 1000.0)) * mqam_constant(ch)
            * ca.exp(-LN10_OVER_10 * cnr_dB))


def rate_max_power_Gbps_expr(cnr_dB, ch: ChannelSettings):
    """R^P_max (Gbps) at a symbolic CNR (dB): B log2(1 + e^s), s = gamma_dB ln10/10 +
    ln(P_max / c), as softplus (s stays below ~30 here, so e^s cannot overflow)."""
    import casadi as ca
    s = LN10_OVER_10 * cnr_dB + math.log(ch.p_max_W / mqam_constant(ch))
    return (ch.bandwidth_MHz / 1000.0) / LN2 * ca.log1p(ca.exp(s))
