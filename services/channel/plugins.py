"""Channel models by name, the built-in ones and plugins (as services/methods.py is for
planner methods): ``channel.kind`` names one.

A channel model is a class built once per run from the scenario with, per step,

    link(step, pose, obstacles) -> Link                      (the channel at the robot)
    transmit(link, rate_cmd_Mbps, buffer_Mb) -> Transmission (what the radio did)

(services/types.py). Subclassing services.channel.model.ChannelModel keeps the paper's
transmission rule (buffer, hardware limit, power policy) and changes the link only.
Registered as built-in (``BUILT_INS``), by an entry point of the group
``ENTRY_POINT_GROUP`` (name = the kind, value = "package.module:Class"), or named in the
scenario as ``channel.kind = "package.module:Class"``. Optional class attributes:
``description`` (one line) and ``paper_prediction`` (True if its expected link is the
paper's path-loss model, so that the planners' prediction, which always uses the paper's
expected channel, is the right one in expectation; default False). A run records its
channel's source, and the summary says whether the planners predicted with the model of
the channel they ran in.
"""

from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass, replace

from services import methods

ENTRY_POINT_GROUP = "mmwave_cosim.channels"


class UnknownChannel(ValueError):
    def __init__(self, name: str, problem: str):
        self.name, self.problem = name, problem
        super().__init__(f"channel kind {name!r}: {problem}")


@dataclass(frozen=True)
class ChannelInfo:
    name: str
    target: str
    description: str
    paper_prediction: bool
    source: str = "built-in"
    package: str = "mmwave-cosim"
    version: str = ""
    error: str = ""

    def create(self, scenario):
        if self.error:
            raise UnknownChannel(self.name, self.error)
        module, _, cls = self.target.partition(":")
        return getattr(importlib.import_module(module), cls)(scenario)

    def as_dict(self) -> dict:
        return {"name": self.name, "target": self.target, "description": self.description,
                "paper_prediction": self.paper_prediction, "source": self.source,
                "package": self.package, "version": self.version,
                **({"error": self.error} if self.error else {})}


BUILT_INS = (
    ChannelInfo("model", "services.channel.model:ChannelModel",
                "the paper's: slope-intercept path loss, LOS/NLOS by the obstacles' discs, "
                "seeded Rician fading", paper_prediction=True),
    ChannelInfo("trace", "services.channel.trace:TraceChannel",
                "a measured channel replayed from channel.trace (docs/traces.md)",
                paper_prediction=False),
)


def _plugin_info(name: str, target: str, source: str, package: str, version: str) -> ChannelInfo:
    info = ChannelInfo(name, target, "", False, source, package, version)
    module, _, cls_name = target.partition(":")
    try:
        cls = getattr(importlib.import_module(module), cls_name)
    except Exception as exc:   # a broken plugin is listed with its error, not fatal
        return replace(info, error=f"cannot import {target}: {type(exc).__name__}: {exc}"[:300])
    if not (callable(getattr(cls, "link", None)) and callable(getattr(cls, "transmit", None))):
        return replace(info, error=f"{target} has no link() and transmit() methods")
    doc = (cls.__doc__ or "").strip().splitlines()
    return replace(info, description=str(getattr(cls, "description", doc[0] if doc else ""))[:200],
                   paper_prediction=bool(getattr(cls, "paper_prediction", False)))


@functools.cache
def channels() -> dict[str, ChannelInfo]:
    """Every registered channel model by name: the built-ins, then the entry points'."""
    return methods.add_entry_points({c.name: c for c in BUILT_INS}, ENTRY_POINT_GROUP,
                                    _plugin_info, [c.name for c in BUILT_INS])


def channel(name: str) -> ChannelInfo:
    """The channel model of a channel.kind value: a registered name, or
    'package.module:Class'."""
    return methods.resolve(name, channels(), _plugin_info, UnknownChannel, "channel models")


def problem(name: str) -> str | None:
    """Why ``name`` is not a usable channel.kind, or None (the scenario's check)."""
    try:
        channel(name)
    except UnknownChannel as exc:
        return exc.problem
    return None


def record(name: str) -> dict:
    """What a run records of its channel model (summary 'channel_source')."""
    return {k: v for k, v in channel(name).as_dict().items() if k != "error"}
