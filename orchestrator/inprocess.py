"""The lockstep cycle in one process, without Zenoh.

The same components and the same scheduler as the multi-process run, wired by a
synchronous in-memory bus: a published message is offered, in publication order, to every
component that reads its topic. It produces the same messages as ``cosim run`` (the
integration tests check this), and is what unit tests, tuning and benchmarks use when
the transport is not what they measure.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable, Sequence

from orchestrator import metrics
from orchestrator.offline_targets import with_offline_targets
from services import protocol as p
from services.component import Component, Scheduler
from services.registry import build_component
from services.settings import Scenario


@dataclass
class InProcessRun:
    scenario: Scenario
    messages: list[tuple[str, dict]]   # (topic, message) in delivery order
    summary: dict


def run_inprocess(scenario: Scenario, components: Sequence[Component] | None = None,
                  on_step: Callable[[int, dict], None] | None = None,
                  max_steps: int | None = None) -> InProcessRun:
    scenario = with_offline_targets(scenario)
    if components is None:
        components = [build_component(name, scenario) for name in p.SERVICES]
    schedulers = [Scheduler(c) for c in components]
    messages: list[tuple[str, dict]] = []
    last = scenario.max_steps if max_steps is None else max_steps
    for step in range(last + 1):
        queue = deque([(p.TICK, p.make(p.TICK, step, step * scenario.dt_s, {}))])
        produced: dict[str, dict] = {}
        while queue:
            topic, msg = queue.popleft()
            messages.append((topic, msg))
            produced[topic] = msg
            for scheduler in schedulers:
                if topic in scheduler.component.reads:
                    queue.extend(scheduler.offer(topic, msg))
        if on_step:
            on_step(step, produced)
        if metrics.at_goal(scenario, produced[p.WORLD_STATE]):
            break
    return InProcessRun(scenario, messages, metrics.summarize(scenario, messages))
