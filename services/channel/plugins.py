"""Channel models by name, the built-in ones and plugins (as services/methods.py is for
planner methods): ``channel.kind`` names one.

A channel model is a class built once per run from the scenario with, per step,

    link(step, pose, obstacles) -> Link                      (the channel at the robot)
    transmit(link, rate_cmd_Mbps, buffer_Mb) -> Transmission (what the radio did)

(``ChannelModel`` in services/types.py). Subclassing services.channel.model.ChannelModel keeps the paper's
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
from dataclasses import dataclass, replace

from services import methods

ENTRY_POINT_GROUP = "mmwave_cosim.channels"


class UnknownChannel(methods.UnknownPlugin):
    what = "channel kind"


@dataclass(frozen=True, kw_only=True)
class ChannelInfo(methods.PluginInfo):
    paper_prediction: bool = False
    unknown = UnknownChannel


BUILT_INS = (
    ChannelInfo(name="model", target="services.channel.model:ChannelModel",
                description="the paper's: slope-intercept path loss, LOS/NLOS by the "
                            "obstacles' discs, seeded Rician fading", paper_prediction=True),
    ChannelInfo(name="trace", target="services.channel.trace:TraceChannel",
                description="a measured channel replayed from channel.trace (docs/traces.md)"),
)


def _plugin_info(name: str, target: str, source: str, package: str, version: str) -> ChannelInfo:
    info, cls = methods.load_checked(ChannelInfo(name=name, target=target, source=source,
                                                 package=package, version=version),
                                     ("link", "transmit"))
    return info if cls is None else replace(
        info, paper_prediction=bool(getattr(cls, "paper_prediction", False)))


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
    return methods.problem_of(channel, name)


def record(name: str) -> dict:
    """What a run records of its channel model (summary 'channel_source')."""
    return channel(name).as_dict()   # a usable one has no error
