"""Safety service: the CBF-QP filter between the planner and the world.

Reads:  world/state (k), planner/command (k)   (no one-step delay between the two)
        orchestrator/deadline (k), real-time mode only: the planner missed the deadline
Writes: safety/command (k) (what the world applies), safety/stats (k)

When the planner misses a real-time deadline the filter still answers, with a fallback
nominal command (``nominal_source``):
- ``previous_plan``: the previous plan's next input (v_1, omega_1, R_1 of the plan made at
  step k-1), if it is still admissible: within the input bounds and the rate limits from
  the command applied last;
- ``brake``: otherwise, v and omega brought toward 0 as fast as the acceleration limits
  allow, the rate held.
The fallback then goes through the same CBF-QP as a planner command.
"""

from __future__ import annotations

from services import protocol as p
from services.component import Component, Reaction
from services.settings import Scenario
from services.types import Command, PlannedInputs


def _toward(value: float, target: float, max_step: float) -> float:
    return value + max(-max_step, min(max_step, target - value))


class SafetyComponent(Component):
    name = "safety"

    contract = (Reaction("filter", ((p.WORLD_STATE, 0), (p.PLANNER_COMMAND, 0)),
                         (p.SAFETY_COMMAND, p.SAFETY_STATS), "on_command",
                         deadline=p.DEADLINE, optional=(p.PLANNER_COMMAND,)),)

    def __init__(self, scenario: Scenario):
        # Imported here: reading the contract (services/dataflow.py) must not load Clarabel.
        from services.safety.cbf import CbfFilter
        self.scenario = scenario
        self.filter = CbfFilter(scenario)
        self.last_plan: PlannedInputs | None = None   # the planner's previous plan

    def fallback(self, last: Command) -> tuple[Command, str]:
        sc, dt = self.scenario, self.scenario.dt_s
        rb = sc.robot
        plan = self.last_plan
        if plan and len(plan.v_mps) > 1:
            v, w, r = plan.v_mps[1], plan.omega_radps[1], plan.rate_Mbps[1]
            admissible = (rb.v_min_mps <= v <= rb.v_max_mps and abs(w) <= rb.omega_max_radps
                          and 0.0 <= r <= sc.channel.rate_max_Mbps
                          and abs(v - last.v_mps) <= rb.accel_max_mps2 * dt + 1e-9
                          and abs(w - last.omega_radps) <= rb.alpha_max_radps2 * dt + 1e-9
                          and abs(r - last.rate_Mbps) <= sc.channel.rate_accel_max_Mbps2 * dt + 1e-9)
            if admissible:
                return Command(v, w, r), "previous_plan"
        return Command(_toward(last.v_mps, 0.0, rb.accel_max_mps2 * dt),
                       _toward(last.omega_radps, 0.0, rb.alpha_max_radps2 * dt),
                       last.rate_Mbps), "brake"

    def on_command(self, step: int, inputs: dict) -> dict:
        obs = p.observation_of(inputs[p.WORLD_STATE])
        if p.PLANNER_COMMAND in inputs:
            nominal, source = p.command_of(inputs[p.PLANNER_COMMAND]), "planner"
            self.last_plan = p.planned_inputs_of(inputs[p.PLANNER_COMMAND])
        else:
            nominal, source = self.fallback(obs.last_command)
            self.last_plan = None   # its next input is used; the one after is two steps old
        out = self.filter.make_step(obs, nominal)
        return {p.SAFETY_COMMAND: p.safety_command_body(out, source),
                p.SAFETY_STATS: p.safety_stats_body(out)}


COMPONENT = SafetyComponent
