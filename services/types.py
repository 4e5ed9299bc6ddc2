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
