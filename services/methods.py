"""The registry of planner methods: the built-in ones and plugins by name, with what the
tools need to know (services/registry.py is the registry of services).

A method is a class built once per run from the scenario, whose one runtime call is
``make_step(obs) -> PlannerOutput`` (the ``Planner`` interface of services/types.py). It is
registered in one of three ways, all listed by ``cosim methods``:

- built in (``BUILT_INS`` below; the paper's methods and the references beyond it);
- a Python entry point of a installed package, in the group ``ENTRY_POINT_GROUP``: the
  entry point's name is the method's name, its value ``"package.module:Class"``
  (examples/custom_planner/pyproject.toml);
- a scenario's ``planner.method = "package.module:Class"``: the class itself, named by
  that string (the module must be importable where the planner runs; a scenario that
  names a module makes every process of the run import it, so run such scenarios from
  sources you trust; standard-library modules are refused).

A plugin's metadata are optional class attributes of its class: ``label`` (tables and
figures; default: the name), ``colour`` (a matplotlib colour; default: one of
``PLUGIN_COLOURS`` by name), ``role`` (one of ``ROLES``; default ``"candidate"``) and
``description`` (one line; default: the class docstring's first line). What a default
compare runs follows from the roles (``DEFAULT_COMPARE_ROLES``): a new method is never a
baseline by accident. Only built-in methods take targets from another run (their arrival
time from the proposed run: orchestrator/offline_targets.py).

An unknown name is an error that lists the known ones, never a silent fallback.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import importlib.metadata
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, replace

ENTRY_POINT_GROUP = "mmwave_cosim.methods"
#: proposed: the method under study; baseline: what it is compared with (the paper's two);
#: reference: a yardstick beyond the paper (a policy with more knowledge or a searched
#: plan); candidate: a new method to evaluate, run only when asked for (--methods).
ROLES = ("proposed", "baseline", "reference", "candidate")
DEFAULT_COMPARE_ROLES = ("proposed", "baseline", "reference")
#: Colours of plugins without their own, distinct from the built-ins' on the figures' maps.
PLUGIN_COLOURS = ("#ffffff", "#4169e1", "#8b4513", "#a9a9a9", "#2e8b57")
#: "package.module:Class" as a scenario's planner.method.
TARGET_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")
#: A plugin's method name (its entry point's name).
NAME_RE = re.compile(r"^[a-z][a-z0-9_]{0,39}$")


class UnknownPlugin(ValueError):
    """A name that is not a usable method, channel model or obstacle motion."""
    what = "plugin"

    def __init__(self, name: str, problem: str):
        self.name, self.problem = name, problem
        super().__init__(f"{self.what} {name!r}: {problem}")


class UnknownMethod(UnknownPlugin):
    what = "planner method"


@dataclass(frozen=True, kw_only=True)
class PluginInfo:
    """What a registry knows of one entry (methods here; channel models in
    services/channel/plugins.py; obstacle motions in services/world/motion.py)."""
    name: str
    target: str               # "package.module:Class"
    description: str = ""
    source: str = "built-in"  # built-in | entry point | scenario
    package: str = "mmwave-cosim"
    version: str = ""
    error: str = ""           # why a registered plugin cannot be loaded ("" = it can)
    unknown = UnknownPlugin   # the error of this kind of entry

    def load(self) -> type:
        module, _, cls = self.target.partition(":")
        return getattr(importlib.import_module(module), cls)

    def create(self, scenario):
        """The entry's object for one run."""
        if self.error:
            raise self.unknown(self.name, self.error)
        return self.load()(scenario)

    def where(self) -> str:
        """Where it comes from, in a few words ("built-in", "entry point PACKAGE VERSION")."""
        return ("built-in" if self.source == "built-in"
                else f"{self.source} {self.package} {self.version}".rstrip())

    def as_dict(self) -> dict:
        out = dataclasses.asdict(self)
        if not self.error:
            del out["error"]
        return out


def load_checked(info: PluginInfo, required: tuple[str, ...]) -> tuple[PluginInfo, type | None]:
    """``info`` and its class, imported now; or ``info`` with the reason it cannot be used
    (an import that fails, a method of ``required`` missing) and None. A broken plugin is
    listed with its error, not fatal. The description defaults to the docstring's first line."""
    try:
        cls = info.load()
    except Exception as exc:  # noqa: BLE001 - anything a plugin's import raises
        return replace(info, error=f"cannot import {info.target}: {type(exc).__name__}: {exc}"[:300]), None
    missing = [m for m in required if not callable(getattr(cls, m, None))]
    if missing:
        return replace(info, error=f"{info.target} has no {' and '.join(f'{m}()' for m in missing)} method"), None
    doc = (cls.__doc__ or "").strip().splitlines()
    return replace(info, description=str(getattr(cls, "description", doc[0] if doc else ""))[:200]), cls


@dataclass(frozen=True, kw_only=True)
class MethodInfo(PluginInfo):
    label: str
    colour: str
    role: str
    needs_targets: bool = False
    unknown = UnknownMethod


def _version_of(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return ""


def _built_in(name, target, label, colour, role, description, needs_targets=False) -> MethodInfo:
    return MethodInfo(name=name, target=target, label=label, colour=colour, role=role,
                      description=description, needs_targets=needs_targets,
                      version=_version_of("mmwave-cosim"))


_NMPC = "services.planner.nmpc:NmpcPlanner"
#: The built-in methods, in the order of every table (the proposed method first).
BUILT_INS = (
    _built_in("proposed", _NMPC, "proposed", "#ff7f0e", "proposed",
              "the paper's NMPC: motion and transmission rate co-optimised (Sec. IV-A)"),
    _built_in("motion_baseline", _NMPC, "motion baseline", "#00e5ff", "baseline",
              "the paper's motion-only NMPC: no communication terms, R = psi (Sec. V)"),
    _built_in("comm_baseline", _NMPC, "communication baseline", "#ff4fd8", "baseline",
              "the paper's NMPC with the communication terms but R = psi (Sec. V)"),
    _built_in("rate_only", "services.planner.rate_only:RateOnlyPlanner", "rate only", "#ffd700",
              "reference", "the motion baseline's motion, the proposed method's rates along it"),
    _built_in("best_fixed_rate", "services.planner.fixed_rate:FixedRatePlanner",
              "best fixed rate", "#a0ff40", "reference",
              "R = psi: the cheapest of a searched grid of wait-then-drive plans"),
    _built_in("offline_optimum", "services.planner.offline:OfflineOptimumPlanner",
              "clairvoyant reference", "#c8a2ff", "reference",
              "one whole-mission problem with the future known, arriving with the proposed run",
              needs_targets=True),
    _built_in("energy_nmpc", _NMPC, "energy NMPC", "#ff3b3b", "candidate",
              "an NMPC whose cost is the energy the summary counts (beyond the paper)",
              needs_targets=True),
)
BUILT_IN_NAMES = tuple(m.name for m in BUILT_INS)


def _plugin_info(name: str, target: str, source: str, package: str, version: str) -> MethodInfo:
    """A plugin's entry, its metadata read off its class (imported now)."""
    colour = PLUGIN_COLOURS[int(hashlib.sha256(name.encode()).hexdigest(), 16) % len(PLUGIN_COLOURS)]
    info, cls = load_checked(MethodInfo(name=name, target=target, label=name, colour=colour,
                                        role="candidate", source=source, package=package,
                                        version=version), ("make_step",))
    if cls is None:
        return info
    role = getattr(cls, "role", "candidate")
    if role not in ROLES:
        return replace(info, error=f"{target}.role = {role!r}: one of {', '.join(ROLES)}")
    return replace(info, label=str(getattr(cls, "label", name))[:60],
                   colour=str(getattr(cls, "colour", colour)), role=role)


def entry_points(group: str) -> list[tuple[importlib.metadata.EntryPoint, str, str]]:
    """The installed entry points of ``group`` by name, each with its distribution's name
    and version (also services/channel/plugins.py's)."""
    out = []
    for ep in sorted(importlib.metadata.entry_points(group=group), key=lambda e: e.name):
        dist = getattr(ep, "dist", None)
        out.append((ep, dist.metadata["Name"] if dist is not None else "?",
                    dist.version if dist is not None else ""))
    return out


def standard_library_problem(target: str) -> str | None:
    """Why a scenario may not name ``target`` ('package.module:Class'): a scenario file is
    input from anyone, and naming a module makes the run import it, so at least none of the
    standard library's (some act when imported)."""
    top = target.partition(":")[0].split(".")[0]
    if top in sys.stdlib_module_names or top.startswith("_"):
        return f"{top!r} is a standard-library module, not a plugin package"
    return None


def add_entry_points(out: dict, group: str, plugin_info, built_in_names) -> dict:
    """``out`` (the built-ins by name) with the entry points of ``group``, each made into
    an info by ``plugin_info(name, target, source, package, version)``. One that reuses a
    built-in's name, comes twice or is not a valid name is listed under "NAME (package)"
    with its error, and the first stays."""
    for ep, package, version in entry_points(group):
        info = plugin_info(ep.name, ep.value, "entry point", package, version)
        if ep.name in out or not NAME_RE.match(ep.name):
            why = ("a built-in's name" if ep.name in built_in_names
                   else "registered twice" if ep.name in out
                   else f"not a plugin name ({NAME_RE.pattern})")
            key = f"{ep.name} ({package})"
            out[key] = replace(info, name=key, error=f"entry point {ep.name!r}: {why}")
            continue
        if not TARGET_RE.match(ep.value):
            info = replace(info, error=f"entry point value {ep.value!r} is not 'package.module:Class'")
        out[ep.name] = info
    return out


def resolve(name: str, known: dict, plugin_info, error, what: str):
    """The info of ``name``: a registered one (``known``), or for 'package.module:Class' the
    class's (``plugin_info``); ``error(name, problem)`` otherwise, naming the usable ones."""
    if name in known:
        if known[name].error:
            raise error(name, known[name].error)
        return known[name]
    if len(name) <= 200 and TARGET_RE.match(name):
        refused = standard_library_problem(name)
        if refused:
            raise error(name, refused)
        top = name.partition(":")[0].split(".")[0]
        info = plugin_info(name, name, "scenario", top, _version_of(top))
        if info.error:
            raise error(name, info.error)
        return info
    usable_names = [n for n, info in known.items() if not info.error]
    raise error(name, "must be one of " + ", ".join(map(repr, usable_names))
                + f" (the registered {what}: cosim methods) or 'package.module:Class'")


@functools.cache
def methods() -> dict[str, MethodInfo]:
    """Every registered method by name: the built-ins, then the entry points' (sorted by
    name)."""
    return add_entry_points({m.name: m for m in BUILT_INS}, ENTRY_POINT_GROUP, _plugin_info,
                            BUILT_IN_NAMES)


def method(name: str) -> MethodInfo:
    """The method of a planner.method value: a registered name, or 'package.module:Class'."""
    return resolve(name, methods(), _plugin_info, UnknownMethod, "methods")


def usable() -> list[str]:
    return [n for n, m in methods().items() if not m.error]


def problem_of(lookup, name: str) -> str | None:
    """Why ``lookup(name)`` raises (UnknownPlugin), or None: a scenario key's check."""
    try:
        lookup(name)
    except UnknownPlugin as exc:
        return exc.problem
    return None


def problem(name: str) -> str | None:
    """Why ``name`` is not a usable planner.method, or None (the scenario's check)."""
    return problem_of(method, name)


def record(name: str) -> dict[str, str]:
    """What a run records of its method (trace metadata 'method', summary 'method_source'):
    name, label, role, class, and where it comes from (built-in, entry point or scenario;
    package and version)."""
    info = method(name).as_dict()
    return {k: str(info[k]) for k in ("name", "label", "role", "target", "source", "package",
                                      "version")}


def default_compare() -> list[str]:
    """The methods a compare runs unless told otherwise: those whose role is in
    DEFAULT_COMPARE_ROLES, in registry order."""
    return [n for n, m in methods().items() if not m.error and m.role in DEFAULT_COMPARE_ROLES]


def rank(name: str) -> int:
    """The place of ``name`` in every table: registry order (built-ins first), then the rest."""
    known = list(methods())
    return known.index(name) if name in known else len(known)


def order(names) -> list[str]:
    """``names`` in registry order (built-ins first), unregistered ones last as given."""
    return sorted(dict.fromkeys(names), key=rank)


class _FieldOf(Mapping):
    """name -> one field of its MethodInfo, for registered methods and 'package.module:Class'
    alike (``LABELS``, ``COLOURS``: what the tables and figures call and paint a method)."""

    def __init__(self, field_name: str):
        self._field = field_name

    def __getitem__(self, name: str) -> str:
        try:
            return getattr(method(name), self._field)
        except UnknownMethod:
            raise KeyError(name) from None

    def __iter__(self):
        return iter(usable())

    def __len__(self) -> int:
        return len(usable())


LABELS: Mapping[str, str] = _FieldOf("label")
COLOURS: Mapping[str, str] = _FieldOf("colour")
