"""Plain value types shared by the pure cores (no Zenoh, no msgpack here), and the
interfaces a plugin implements: a planner method (``Planner``), a channel model
(``ChannelModel``) and an obstacle motion (``ObstacleMotion``).

The wire protocol (services/protocol.py) converts between these and messages; the cores
only ever see these.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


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


@dataclass(frozen=True)
class PlannerOutput:
    """One decision: the command to apply and the plan it came from.

    On a failed solve, ``command`` is the fallback (the previous plan's next input clipped
    to the rate limits, or braking) and the plan fields show the solver's last iterate.
    """
    command: Command                            # first input u_0
    plan_xy: tuple[tuple[float, float], ...]    # predicted positions, j = 0..N
    plan_buffer_Mb: tuple[float, ...]           # predicted buffer, j = 0..N
    plan_rate_Mbps: tuple[float, ...]           # planned rates, j = 0..N-1
    plan_v_mps: tuple[float, ...]               # planned speeds, j = 0..N-1
    plan_omega_radps: tuple[float, ...]         # planned turn rates, j = 0..N-1
    solve_ms: float                             # wall-clock of the solver call only
    iterations: int
    status: str                                 # solver's return status
    success: bool


class Planner(Protocol):
    """A planner method (services/methods.py registers them by name).

    Built once per run as ``Planner(scenario)`` (services.settings.Scenario: every
    parameter of the run), then asked once per 100 ms step, in step order:

        make_step(obs: Observation) -> PlannerOutput

    ``obs`` is what the robot knows at step k (its pose, buffer, last applied command, the
    obstacles as measured); the returned ``command`` goes through the safety filter to the
    world. The plan fields may hold a single stage (``plan_xy`` = the current position,
    the others the command's values): the safety filter's real-time fallback takes the
    plan's next input when there is one. A planner keeps whatever state it needs between
    steps; it must not read the clock or anything but its inputs, so that a seed's run is
    the same every time.
    """

    def make_step(self, obs: Observation) -> PlannerOutput: ...


class ChannelModel(Protocol):
    """A channel model (services/channel/plugins.py registers them; ``channel.kind`` names
    one).

    Built once per run as ``ChannelModel(scenario)``, then asked every step, in order:

        link(step, pose, obstacles) -> Link          the channel at the robot's true pose
        transmit(link, rate_cmd_Mbps, buffer_Mb) -> Transmission

    ``transmit`` decides what the radio sends of the commanded rate and at what power
    (services/channel/model.py: the buffer, the hardware limit and the power policy).
    Draw randomness from the run's seed (services/streams.py), never from the clock.
    """

    def link(self, step: int, pose: Pose, obstacles: tuple[Obstacle, ...]) -> Link: ...

    def transmit(self, link: Link, rate_cmd_Mbps: float, buffer_Mb: float) -> Transmission: ...


class ObstacleMotion(Protocol):
    """How the obstacles move (services/world/motion.py registers them by name).

    Built once per run as ``ObstacleMotion(scenario)``; the world asks ``start()`` for the
    obstacles at step 0 and ``advance(obstacles, next_step)`` for them one dt later, every
    step in order. Each obstacle keeps its ``id``; its velocity is what the planners and the
    safety filter are told (they hold it constant over their horizons).
    """

    def start(self) -> tuple[Obstacle, ...]: ...

    def advance(self, obstacles: tuple[Obstacle, ...], next_step: int) -> tuple[Obstacle, ...]: ...

