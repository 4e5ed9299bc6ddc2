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
    except RecursionError:
        raise ScenarioError(key, raw[:40] + "...", "nested too deeply to be a scenario value") from None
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


#: A scenario is at most 4 tables deep (obstacles -> [[table]] -> position -> value); more
#: than this is not a scenario, and it is refused before anything recurses through it.
MAX_NESTING = 16
#: A scenario file is a few kB; this bound keeps a stray huge file from being parsed.
MAX_FILE_BYTES = 4 * 1024 * 1024


def read_text(path: str | Path) -> str:
    """The scenario file's text: UTF-8, not binary, of a sane size (else ScenarioError)."""
    path = Path(path)
    source = str(path)
    try:
        if path.is_dir():
            raise ScenarioError("<file>", source, "is a directory, not a scenario file", source=source)
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ScenarioError("<file>", source, "no such scenario file", source=source) from None
    except OSError as exc:
        raise ScenarioError("<file>", source, f"cannot be read ({exc.strerror})",
                            source=source) from None
    if len(data) > MAX_FILE_BYTES:
        raise ScenarioError("<file>", source, f"larger than {MAX_FILE_BYTES // 2**20} MiB: not a "
                                              "scenario file", source=source)
    if b"\0" in data:
        raise ScenarioError("<file>", source, "a binary file (it holds NUL bytes), not a TOML "
                                              "scenario", source=source)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise ScenarioError("<file>", source, f"not UTF-8 text (byte {exc.start}, line {line}); "
                                              "a scenario file is TOML in UTF-8",
                            source=source) from None


def _depth(value, limit: int) -> int:
    """Nesting depth of tables and arrays, without recursion (stops past ``limit``)."""
    deepest, todo = 0, [(value, 0)]
    while todo:
        node, depth = todo.pop()
        deepest = max(deepest, depth)
        if deepest > limit:
            break
        if isinstance(node, dict):
            todo.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            todo.extend((v, depth + 1) for v in node)
    return deepest


def load_dict(path: str | Path) -> dict:
    text = read_text(path)
    source = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("<syntax>", None, f"not valid TOML ({exc})", source=source) from None
    except RecursionError:   # tomllib recurses into nested arrays and inline tables
        data = None
    if data is None or _depth(data, MAX_NESTING) > MAX_NESTING:
        raise ScenarioError("<syntax>", None, f"tables or arrays nested more than {MAX_NESTING} "
                                              "deep: not a scenario", source=source)
    return data


def build_scenario(data: dict, overrides: Iterable[tuple[str, object]], base_dir: Path,
                   source: str) -> tuple[Scenario, dict]:
    """Overrides applied to a parsed scenario, validated; a relative trace path is taken
    from ``base_dir``. ``source`` names the file in errors."""
    data = copy.deepcopy(data)
    try:
        for key, value in overrides:
            apply_override(data, key, value)
        scenario = Scenario.from_dict(data)
        scenario = resolve_scenario_trace(scenario, base_dir)  # docs/traces.md
    except ScenarioError as exc:
        raise exc.with_source(source) from None
    return scenario, scenario.to_dict()


def load_scenario(path: str | Path, overrides: Iterable[tuple[str, object]] = ()) -> tuple[Scenario, dict]:
    """The validated scenario and the resolved dict it was built from (what a run records)."""
    return build_scenario(load_dict(path), overrides, Path(path).parent, str(path))
