"""Plain value types shared by the pure cores (no Zenoh, no msgpack here).

The wire protocol (services/protocol.py) converts between these and messages; the cores
only ever see these.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Pose:
    x_m: float
    y_m: float
    theta_rad: float


@dataclass(frozen=True)
class Command:
    """One input u = [v, omega, R] of the robot and its radio."""
    v_mps: float
    omega_radps: float
    rate_Mbps: float


@dataclass(frozen=True)
class Obstacle:
    """An obstacle as measured at the current step (position exact, velocity nominal)."""
    id: int
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float
    radius_m: float


@dataclass(frozen=True)
class Link:
    """The channel of one step at the robot's true position (channel/link)."""
    los: bool
    distance_m: float
    path_gain_dB: float
    fading_dB: float
    cnr_dB: float


@dataclass(frozen=True)
class Transmission:
    """What the radio did with the commanded rate in one step (channel/tx)."""
    rate_cmd_Mbps: float
    rate_sent_Mbps: float
    tx_power_W: float
    power_violation: bool
    rate_max_power_Mbps: float   # R^P_max at this step's realised CNR


@dataclass(frozen=True)
class PlannedInputs:
    """The inputs of the planner's last plan, j = 0..N-1 (what the safety filter's
    real-time fallback takes its next input from)."""
    v_mps: tuple[float, ...]
    omega_radps: tuple[float, ...]
    rate_Mbps: tuple[float, ...]


@dataclass(frozen=True)
class Observation:
    """What the planner and the safety filter know at step k (from world/state_k).

    ``last_command`` is the command the world applied during step k-1 (for the rate
    limits); at k = 0 it is v = omega = 0 and R = psi (docs/model.md: starting with R_prev = 0
    overfills the buffer at psi = 1000 Mbps by itself).
    """
    step: int
    t_s: float
    pose: Pose
    buffer_Mb: float
    last_command: Command
    obstacles: tuple[Obstacle, ...]
