"""The contract of a service, and the scheduler that serves it.

A component (mosaik style) declares what it reads and what it writes: a tuple of
reactions, each with its inputs as (topic, step offset) pairs and the topics it writes.
When every input of a reaction has arrived for step k, the scheduler calls

    handler(step, {topic: message}) -> {topic: body}

once, and wraps each body with the protocol header of step k. Inputs with a negative
offset (the world's previous commands) are only required where step + offset >= 0.

The same scheduler serves a component in its own process over Zenoh
(services/runtime.py) and in the in-process runner (orchestrator/inprocess.py), so the
two execute the same cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from services import protocol

Handler = Callable[[int, dict], dict]


@dataclass(frozen=True)
class Reaction:
    name: str
    inputs: tuple[tuple[str, int], ...]
    outputs: tuple[str, ...]
    handler: Handler


class Component:
    """Base class: subclasses set ``name`` and build ``reactions`` in ``__init__``."""

    name: str = "component"
    reactions: tuple[Reaction, ...] = ()

    @property
    def reads(self) -> frozenset[str]:
        return frozenset(topic for r in self.reactions for topic, _ in r.inputs)

    @property
    def writes(self) -> tuple[str, ...]:
        return tuple(t for r in self.reactions for t in r.outputs)


class Scheduler:
    """Collects a component's inputs by (topic, step) and fires ready reactions once."""

    # Inputs older than this many steps behind the newest are dropped (a reaction looks
    # back one step at most).
    KEEP_STEPS = 3

    def __init__(self, component: Component):
        self.component = component
        self._inputs: dict[tuple[str, int], dict] = {}
        self._fired: set[tuple[str, int]] = set()
        self._newest = -1

    def offer(self, topic: str, message: dict) -> list[tuple[str, dict]]:
        """Take one validated message; return the messages to publish, in order."""
        step = message["step"]
        self._inputs[(topic, step)] = message
        if step > self._newest:
            self._newest = step
            self._prune()
        out: list[tuple[str, dict]] = []
        for reaction in self.component.reactions:
            for offset_topic, offset in reaction.inputs:
                if offset_topic == topic:
                    out.extend(self._try(reaction, step - offset))
        return out

    def _try(self, reaction: Reaction, step: int) -> list[tuple[str, dict]]:
        if step < 0 or (reaction.name, step) in self._fired:
            return []
        inputs = {}
        t_s = None
        for topic, offset in reaction.inputs:
            if step + offset < 0:
                continue
            message = self._inputs.get((topic, step + offset))
            if message is None:
                return []
            inputs[topic] = message
            if offset == 0:
                t_s = message["t_s"]
        self._fired.add((reaction.name, step))
        bodies = reaction.handler(step, inputs)
        return [(topic, protocol.make(topic, step, t_s, bodies[topic])) for topic in reaction.outputs]

    def _prune(self) -> None:
        horizon = self._newest - self.KEEP_STEPS
        self._inputs = {k: v for k, v in self._inputs.items() if k[1] >= horizon}
        self._fired = {k for k in self._fired if k[1] >= horizon}
