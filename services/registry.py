"""Service name -> component class. Imports are lazy: the world process never loads CasADi."""

from __future__ import annotations

import importlib

from services.component import Component
from services.settings import Scenario

COMPONENTS = {
    "world": "services.world.component:WorldComponent",
    "channel": "services.channel.component:ChannelComponent",
    "planner": "services.planner.component:PlannerComponent",
    "safety": "services.safety.component:SafetyComponent",
}


def build_component(name: str, scenario: Scenario) -> Component:
    try:
        module_name, class_name = COMPONENTS[name].split(":")
    except KeyError:
        raise ValueError(f"unknown service {name!r}; known: {', '.join(COMPONENTS)}") from None
    return getattr(importlib.import_module(module_name), class_name)(scenario)
