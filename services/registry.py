"""Service name -> component class, by convention: ``services/<name>/component.py`` exports
``COMPONENT``. The names are protocol.SERVICES, spelled there only. The component modules
import their heavy cores (CasADi, Clarabel) when a component is built, not when the class
is looked up, so reading a contract is cheap."""

from __future__ import annotations

import importlib

from services import protocol as p
from services.component import Component
from services.settings import Scenario


def component_class(name: str) -> type[Component]:
    if name not in p.SERVICES:
        raise ValueError(f"unknown service {name!r}; known: {', '.join(p.SERVICES)}")
    cls = importlib.import_module(f"services.{name}.component").COMPONENT
    if cls.name != name:   # pragma: no cover - a wiring mistake, caught by the tests
        raise ValueError(f"services/{name}/component.py exports the component of {cls.name!r}")
    return cls


def build_component(name: str, scenario: Scenario) -> Component:
    return component_class(name)(scenario)
