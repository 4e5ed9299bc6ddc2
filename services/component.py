"""The contract of a service, and the scheduler that serves it.

A component (mosaik style) declares what it reads and what it writes, once, at class
level: ``contract``, a tuple of reactions, each with its inputs as (topic, step offset)
pairs, the topics it writes and the name of its handler method. The data-flow graph of
the cycle (services/dataflow.py) is derived from these declarations. When every input of
a reaction has arrived for step k, the scheduler calls

    handler(step, {topic: message}) -> {topic: body}

once, and wraps each body with the protocol header of step k. Inputs with a negative
offset (the world's previous commands) are only required where step + offset >= 0.

The same scheduler serves a component in its own process over Zenoh
(services/runtime.py) and in the in-process runner (orchestrator/inprocess.py), so the
two execute the same cycle.

The scheduler is also the component's gate: ``offer_bytes`` decodes and validates a
payload (services/protocol.py) and refuses a message outside the step window (older than
the newest accepted step minus one, or newer than it plus one) or a second message for a
(topic, step) it already holds. Refused messages are counted per topic and never reach
the component; once every reaction of a step has fired, the scheduler publishes
``<service>/bus/stats`` with the counts so far and the wall-clock time its handlers took.

Steps are applied in order: a reaction never fires for a step at or before one it has
fired for, and a ``contiguous`` one (the world, whose state k needs state k-1) fires for
step k only once it has fired for k-1 (its first step is 0). A message for a step the
component has not reached is held, and used when the step comes; it is never applied
ahead of time, whatever order messages arrive in (on the bus only the run's own processes
get this far: services/protocol.py, "authenticity"). The others may skip a step whose
input never came: a planner that was late catches up with the newest step.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable

from services import protocol

Handler = Callable[[int, dict], dict]


@dataclass(frozen=True)
class Reaction:
    """Fires once per step when all its inputs are there.

    With a ``deadline`` topic, it also fires when that topic's message for the step arrives
    and only ``optional`` inputs are still missing (the handler then sees them absent):
    this is how the safety filter applies a fallback when the planner misses a real-time
    deadline.
    """
    name: str
    inputs: tuple[tuple[str, int], ...]
    outputs: tuple[str, ...]
    handler: Handler | str   # in a class's contract: the name of the handler method
    deadline: str | None = None
    optional: tuple[str, ...] = ()
    contiguous: bool = False   # step k only right after step k-1


class Component:
    """Base class: subclasses set ``name`` (the service's name, protocol.SERVICES) and
    ``contract`` (their reactions, with handler method names)."""

    name: str = "component"
    contract: tuple[Reaction, ...] = ()

    @functools.cached_property
    def reactions(self) -> tuple[Reaction, ...]:
        """The contract with each handler bound to this instance."""
        return tuple(dataclasses.replace(r, handler=getattr(self, r.handler)) for r in self.contract)

    @property
    def reads(self) -> frozenset[str]:
        return frozenset([topic for r in self.contract for topic, _ in r.inputs]
                         + [r.deadline for r in self.contract if r.deadline])

    @property
    def writes(self) -> tuple[str, ...]:
        """What the component's reactions write, and the bus statistics its scheduler adds."""
        return tuple(t for r in self.contract for t in r.outputs) + (protocol.bus_stats(self.name),)


class Scheduler:
    """Collects a component's inputs by (topic, step) and fires ready reactions once."""

    # Inputs older than this many steps behind the newest are dropped (a reaction looks
    # back one step at most).
    KEEP_STEPS = 3

    def __init__(self, component: Component):
        self.component = component
        self._inputs: dict[tuple[str, int], dict] = {}
        self._fired: set[tuple[str, int]] = set()
        self._last_fired: dict[str, int] = {}   # reaction name -> the last step it fired for
        self._newest = -1
        self.rejected: Counter = Counter()
        # Samples refused before they reached the scheduler (services/runtime.py Inbox: wrong
        # key, too long, not authenticated), counted in the same statistics.
        self.dropped: Counter = Counter()
        self.last_rejection = ""
        self._stats_topic = protocol.bus_stats(component.name)
        self._compute_ms: dict[int, float] = {}   # wall-clock of the handlers, per step
        self._reads = component.reads

    def reject(self, topic: str, reason: str) -> list:
        self.rejected[topic] += 1
        self.last_rejection = f"{topic}: {reason}"
        return []

    def offer_bytes(self, topic: str, payload: bytes) -> list[tuple[str, dict]]:
        """Decode, validate and offer one payload; a refused one is counted, never applied."""
        try:
            message = protocol.decode(topic, payload)
        except protocol.ProtocolError as exc:
            return self.reject(topic, str(exc))
        return self.offer(topic, message)

    def offer(self, topic: str, message: dict) -> list[tuple[str, dict]]:
        """Take one validated message; return the messages to publish, in order."""
        step = message["step"]
        if topic not in self._reads:
            return self.reject(topic, "not an input of this service")
        if not self._newest - 1 <= step <= self._newest + 1:
            return self.reject(topic, f"step {step} outside the window around step {self._newest}")
        if (topic, step) in self._inputs:
            return self.reject(topic, f"a second message for step {step}")
        self._inputs[(topic, step)] = message
        if step > self._newest:
            self._newest = step
            self._prune()
        out: list[tuple[str, dict]] = []
        for reaction in self.component.reactions:
            if reaction.deadline == topic:
                out.extend(self._try(reaction, step, at_deadline=True))
            for offset_topic, offset in reaction.inputs:
                if offset_topic == topic:
                    out.extend(self._try(reaction, step - offset))
        return out

    def _try(self, reaction: Reaction, step: int, at_deadline: bool = False) -> list[tuple[str, dict]]:
        out = self._fire(reaction, step, at_deadline)
        # Inputs of the next step that came early were held: that step may be ready now.
        while out and (reaction.name, step + 1) not in self._fired:
            step += 1
            more = self._fire(reaction, step)
            if not more:
                break
            out.extend(more)
        return out

    def _fire(self, reaction: Reaction, step: int, at_deadline: bool = False) -> list[tuple[str, dict]]:
        if step < 0 or (reaction.name, step) in self._fired:
            return []
        last = self._last_fired.get(reaction.name, -1)
        if step <= last or (reaction.contiguous and step != last + 1):
            return []   # never back in time; a contiguous one holds it until step - 1 has fired
        inputs = {}
        t_s = None
        for topic, offset in reaction.inputs:
            if step + offset < 0:
                continue
            message = self._inputs.get((topic, step + offset))
            if message is None:
                if at_deadline and topic in reaction.optional:
                    continue
                return []
            inputs[topic] = message
            if offset == 0:
                t_s = message["t_s"]
        if t_s is None:
            return []
        self._fired.add((reaction.name, step))
        self._last_fired[reaction.name] = step
        started = time.perf_counter()
        bodies = reaction.handler(step, inputs)
        self._compute_ms[step] = self._compute_ms.get(step, 0.0) + (time.perf_counter() - started) * 1e3
        out = [(topic, protocol.make(topic, step, t_s, bodies[topic])) for topic in reaction.outputs]
        if all((r.name, step) in self._fired for r in self.component.reactions):
            # Inputs a component corrected before use (the world's clamps) count as refused.
            refused = self.rejected + self.dropped + getattr(self.component, "corrected", Counter())
            out.append((self._stats_topic, protocol.make(self._stats_topic, step, t_s, {
                "compute_ms": self._compute_ms.pop(step, 0.0),
                "rejected_total": sum(refused.values()),
                "rejected_by_topic": sorted([t, n] for t, n in refused.items())})))
        return out

    def _prune(self) -> None:
        horizon = self._newest - self.KEEP_STEPS
        self._inputs = {k: v for k, v in self._inputs.items() if k[1] >= horizon}
        self._fired = {k for k in self._fired if k[1] >= horizon}
