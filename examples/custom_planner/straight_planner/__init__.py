"""An example planner method for mmwave-cosim (docs/extending.md).

Drives straight at the goal at a constant cruise speed, turning toward it, and sends at the
rate that keeps the buffer at half its capacity: it knows nothing of the channel, so it
sends in shadows too. Every limit it must keep (speeds, accelerations, rate steps) is read
from the scenario; the safety filter still keeps it out of the people's safety discs.
"""

from __future__ import annotations

import math

from services.types import Command, Observation, PlannerOutput


class StraightLinePlanner:
    """straight to the goal at 0.8 m/s; a rate that holds the buffer at half capacity"""

    label = "straight line"         # what tables and figures call it
    role = "candidate"              # run when asked for (--methods), not by a default compare
    cruise_mps = 0.8

    def __init__(self, scenario):
        self.robot, self.buffer, self.channel = scenario.robot, scenario.buffer, scenario.channel
        self.dt = scenario.dt_s

    def make_step(self, obs: Observation) -> PlannerOutput:
        rb, last = self.robot, obs.last_command
        dx, dy = rb.goal[0] - obs.pose.x_m, rb.goal[1] - obs.pose.y_m
        heading_error = math.atan2(dy, dx) - obs.pose.theta_rad
        heading_error = math.atan2(math.sin(heading_error), math.cos(heading_error))
        # Slow down for the last metre so that the goal is reached, not overshot.
        v_goal = min(self.cruise_mps, math.hypot(dx, dy)) * max(math.cos(heading_error), 0.0)
        v = _toward(last.v_mps, v_goal, rb.accel_max_mps2 * self.dt)
        omega = _toward(last.omega_radps, max(-rb.omega_max_radps, min(rb.omega_max_radps,
                                                                         2.0 * heading_error)),
                        rb.alpha_max_radps2 * self.dt)
        # Send what arrives plus what is above half the buffer, within the radio's limits.
        excess_Mb = obs.buffer_Mb - 0.5 * self.buffer.max_Mb
        rate = self.buffer.psi_Mbps + excess_Mb / (10 * self.dt)
        rate = _toward(last.rate_Mbps, max(0.0, min(self.channel.rate_max_Mbps, rate)),
                       self.channel.rate_accel_max_Mbps2 * self.dt)
        command = Command(v, omega, rate)
        # A one-stage plan: where it is now, and the command.
        return PlannerOutput(command=command, plan_xy=((obs.pose.x_m, obs.pose.y_m),),
                             plan_buffer_Mb=(obs.buffer_Mb,), plan_rate_Mbps=(rate,),
                             plan_v_mps=(v,), plan_omega_radps=(omega,), solve_ms=0.0,
                             iterations=0, status="ok", success=True)


def _toward(value: float, target: float, step: float) -> float:
    return value + max(-step, min(step, target - value))
