"""Load a scenario file (TOML), apply command-line overrides, validate once.

Overrides name a dotted key: ``--set buffer.psi_Mbps=1000``, ``--set safety.enabled=false``,
``--set obstacles.1.radius_m=0.3`` (an index selects one ``[[obstacles]]`` table). The value
is read as a TOML value (``1000``, ``false``, ``[1.0, 2.0]``, ``"text"``); a bare word that is
not valid TOML is taken as a string (``--set planner.method=comm_baseline``).

Every failure raises ScenarioError naming the file, the key, the value and what is
allowed; the CLI turns it into exit code 2 before anything starts.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Iterable

from services.channel.trace import resolve_scenario_trace
from services.settings import Scenario, ScenarioError


def parse_override(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise ScenarioError(text, None, "an override is written section.key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ScenarioError(text, None, "an override is written section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def apply_override(data: dict, key: str, value) -> None:
    parts = key.split(".")
    node = data
    for i, part in enumerate(parts[:-1]):
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ScenarioError(key, value, f"index {part!r} not in 0..{len(node) - 1}")
            node = node[int(part)]
            continue
        if part not in node:
            node[part] = {}
        node = node[part]
        if not isinstance(node, (dict, list)):
            raise ScenarioError(".".join(parts[:i + 1]), node, "is a value, not a table")
    last = parts[-1]
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise ScenarioError(key, value, f"index {last!r} not in 0..{len(node) - 1}")
        node[int(last)] = value
    else:
        node[last] = value


def load_dict(path: str | Path) -> dict:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError("<file>", str(path), "no such scenario file", source=str(path)) from None
    except OSError as exc:
        raise ScenarioError("<file>", str(path), f"cannot be read ({exc.strerror})",
                            source=str(path)) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<syntax>", None, f"not valid TOML ({exc})", source=str(path)) from None


def load_scenario(path: str | Path, overrides: Iterable[tuple[str, object]] = ()) -> tuple[Scenario, dict]:
    """The validated scenario and the resolved dict it was built from (what a run records)."""
    data = copy.deepcopy(load_dict(path))
    try:
        for key, value in overrides:
            apply_override(data, key, value)
        scenario = Scenario.from_dict(data)
        scenario = resolve_scenario_trace(scenario, Path(path).parent)  # docs/traces.md
    except ScenarioError as exc:
        raise exc.with_source(str(path)) from None
    return scenario, scenario.to_dict()
