"""The true world: robot kinematics, onboard buffer, moving obstacles (paper Sec. II).

Equations, in the paper's symbols (dt = Delta t):

    x_{k+1}     = x_k + v_k cos(theta_k) dt
    y_{k+1}     = y_k + v_k sin(theta_k) dt
    theta_{k+1} = theta_k + omega_k dt
    L_{k+1}     = min(L_k + (psi - R_k) dt, L_max),   lost += max(L_k + (psi - R_k) dt - L_max, 0)
    p^o_{k+1}   = p^o_k + v^o dt + w_k,   w_k ~ N(0, sigma_o^2 I)   (seeded, per obstacle;
                  services/world/motion.py, or a plugin's obstacle_motion)

R_k here is the rate actually sent (channel/tx), which the channel already bounded by
what the buffer holds, so L never goes below 0 (a tiny negative from rounding is clamped).
The world owns the true state; the obstacles are published at their true positions
(the paper assumes accurate measurement) with their nominal velocities.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.settings import Scenario
from services.types import Command, Obstacle, Pose
from services.world import motion


@dataclass(frozen=True)
class WorldState:
    step: int
    t_s: float
    pose: Pose
    buffer_Mb: float
    lost_Mb: float            # cumulative data lost to overflow
    sent_Mb: float            # cumulative data delivered to the base station
    last_command: Command     # the command applied during the previous step
    obstacles: tuple[Obstacle, ...]


class WorldCore:
    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        # How the obstacles move (services/world/motion.py: the paper's random walk, or a
        # plugin's).
        self.motion = motion.motion(scenario.obstacle_motion).create(scenario)

    def initial_state(self) -> WorldState:
        sc = self.scenario
        x, y, theta = sc.robot.start
        obstacles = self.motion.start()
        # docs/model.md: start with the previous rate equal to psi (a 0 start overfills the
        # buffer by itself at psi = 1000 Mbps under the 1 Gb/s^2 rate limit).
        last = Command(v_mps=0.0, omega_radps=0.0, rate_Mbps=sc.buffer.psi_Mbps)
        return WorldState(step=0, t_s=0.0, pose=Pose(x, y, theta), buffer_Mb=sc.buffer.initial_Mb,
                          lost_Mb=0.0, sent_Mb=0.0, last_command=last, obstacles=obstacles)

    def limit(self, state: WorldState, command: Command, rate_sent_Mbps: float) -> tuple[Command, float, list[str]]:
        """The command and sent rate within what the robot and radio can do, and what was
        out of bounds. The last line against a corrupt or spoofed input: the safety filter
        and the channel already keep genuine ones within these bounds (to 1e-6), which
        therefore pass bit for bit.

            v     in [max(v_min, v_prev - a_max dt), min(v_max, v_prev + a_max dt)]
            omega in [max(-omega_max, omega_prev - alpha_max dt), min(omega_max, omega_prev + alpha_max dt)]
            R_sent in [0, min(R_max_HW, (L + psi dt) / dt)]
        """
        rb, dt, tol = self.scenario.robot, self.scenario.dt_s, 1e-6
        last = state.last_command
        bounds = {
            "v": (max(rb.v_min_mps, last.v_mps - rb.accel_max_mps2 * dt),
                  min(rb.v_max_mps, last.v_mps + rb.accel_max_mps2 * dt), command.v_mps),
            "omega": (max(-rb.omega_max_radps, last.omega_radps - rb.alpha_max_radps2 * dt),
                      min(rb.omega_max_radps, last.omega_radps + rb.alpha_max_radps2 * dt),
                      command.omega_radps),
            "rate_sent": (0.0, min(self.scenario.channel.rate_max_Mbps,
                                   (state.buffer_Mb + self.scenario.buffer.psi_Mbps * dt) / dt),
                          rate_sent_Mbps),
        }
        value, clamped = {}, []
        for name, (lo, hi, x) in bounds.items():
            span = max(abs(lo), abs(hi), 1.0) * tol
            if x < lo - span or x > hi + span:
                clamped.append(name)
                x = min(max(x, lo), hi)
            value[name] = x
        return (Command(value["v"], value["omega"], command.rate_Mbps), value["rate_sent"], clamped)

    def advance(self, state: WorldState, command: Command, rate_sent_Mbps: float) -> WorldState:
        """Apply the filtered command and the sent rate for one dt (the caller has bounded
        them with limit())."""
        sc = self.scenario
        dt = sc.dt_s
        p = state.pose
        pose = Pose(x_m=p.x_m + command.v_mps * math.cos(p.theta_rad) * dt,
                    y_m=p.y_m + command.v_mps * math.sin(p.theta_rad) * dt,
                    theta_rad=p.theta_rad + command.omega_radps * dt)
        buffer = state.buffer_Mb + (sc.buffer.psi_Mbps - rate_sent_Mbps) * dt
        lost = max(buffer - sc.buffer.max_Mb, 0.0)
        buffer = min(max(buffer, 0.0), sc.buffer.max_Mb)
        next_step = state.step + 1
        return WorldState(
            step=next_step, t_s=next_step * dt, pose=pose, buffer_Mb=buffer,
            lost_Mb=state.lost_Mb + lost, sent_Mb=state.sent_Mb + rate_sent_Mbps * dt,
            last_command=command,
            obstacles=self.motion.advance(state.obstacles, next_step))
