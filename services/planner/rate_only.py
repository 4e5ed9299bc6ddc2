"""`rate_only`: the motion baseline's motion, with the proposed method's rate optimisation.

A reference policy beyond the paper (issue 14). Each step, the motion baseline's NMPC
plans the motion (no communication terms), and the proposed method's NMPC, with that
motion pinned (services/planner/nmpc.py, ``make_step(obs, motion=...)``), chooses only
the rates along it: buffer limits, R <= R_max_P(E[gamma]) and delta P_T as for the
proposed method. Against the motion baseline it measures what rate scheduling alone
saves; against the proposed method, what planning the motion for the channel adds.
"""

from __future__ import annotations

import dataclasses

from services.planner.nmpc import NmpcPlanner
from services.settings import Scenario
from services.types import Command, Observation, PlannerOutput


class RateOnlyPlanner:
    def __init__(self, scenario: Scenario):
        def with_method(method: str) -> Scenario:
            return scenario.replace(planner=dataclasses.replace(scenario.planner, method=method))
        self.motion = NmpcPlanner(with_method("motion_baseline"))
        self.rate = NmpcPlanner(with_method("proposed"))
        self.psi_view = (scenario.buffer.initial_Mb, scenario.buffer.psi_Mbps)

    def make_step(self, obs: Observation) -> PlannerOutput:
        # The motion planner sees what the motion baseline's sees: a buffer held at L0 and
        # a previous rate of psi (it uses neither; as inputs to the solver they would still
        # move its iterates by the solver tolerance), so the motion is the baseline's.
        baseline_view = dataclasses.replace(
            obs, buffer_Mb=self.psi_view[0],
            last_command=dataclasses.replace(obs.last_command, rate_Mbps=self.psi_view[1]))
        m = self.motion.make_step(baseline_view)
        v = (m.command.v_mps, *m.plan_v_mps[1:])
        w = (m.command.omega_radps, *m.plan_omega_radps[1:])
        r = self.rate.make_step(obs, motion=(v, w))
        return PlannerOutput(
            command=Command(m.command.v_mps, m.command.omega_radps, r.command.rate_Mbps),
            plan_xy=r.plan_xy, plan_buffer_Mb=r.plan_buffer_Mb, plan_rate_Mbps=r.plan_rate_Mbps,
            plan_v_mps=r.plan_v_mps, plan_omega_radps=r.plan_omega_radps,
            solve_ms=m.solve_ms + r.solve_ms, iterations=m.iterations + r.iterations,
            status=f"motion:{m.status};rate:{r.status}"[:200], success=m.success and r.success)
