"""Shared fixtures: paths, the paper's scenarios and a short scenario for process tests."""

from __future__ import annotations

import os
import signal

import pytest

from orchestrator.scenario import load_scenario
from tests.helpers import SCENARIOS


@pytest.fixture
def scenario1():
    return load_scenario(SCENARIOS / "scenario1.toml")[0]


@pytest.fixture
def scenario2():
    return load_scenario(SCENARIOS / "scenario2.toml")[0]


SHORT_TOML = """
name = "short"
dt_s = 0.1
max_duration_s = {duration}
seed = {seed}

[robot]
start = [0.5, 5.0, 0.0]
goal = [9.5, 5.0]

[base_station]
position = [0.0, 0.0]

[[obstacles]]
position = [2.0, 2.8]
velocity = [0.0, 0.25]

[[obstacles]]
position = [3.0, 6.0]
velocity = [0.0, -0.2]

[planner]
method = "{method}"
horizon = 15
"""


@pytest.fixture
def short_scenario_file(tmp_path):
    """Write a short (a few seconds) scenario; returns a factory (seed, method, duration)."""
    def make(seed: int = 1, method: str = "proposed", duration: float = 2.5, name: str = "short.toml"):
        path = tmp_path / name
        path.write_text(SHORT_TOML.format(seed=seed, method=method, duration=duration))
        return path
    return make


def live_processes() -> list[tuple[int, int, int]]:
    """(pid, parent pid, session id) of every live (not zombie) process, from /proc."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            out.append((int(entry), int(fields[1]), int(fields[3])))
    return out


def command_line(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode()[:200]
    except OSError:
        return "?"


def _children_of(pid: int) -> list[int]:
    """Every live descendant of pid (from /proc), to check that nothing is left behind."""
    children: dict[int, list[int]] = {}
    for child, parent, _sid in live_processes():
        children.setdefault(parent, []).append(child)
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


@pytest.fixture
def no_leftover_processes():
    """Fails the test if it leaves a child process of the test runner alive."""
    before = set(_children_of(os.getpid()))
    yield
    # multiprocessing's resource tracker: one per test runner, started by the first spawned
    # worker pool (experiments/batch.py) and meant to live as long as the runner.
    left = [pid for pid in _children_of(os.getpid()) if pid not in before
            and "multiprocessing.resource_tracker" not in command_line(pid)]
    names = {pid: command_line(pid) for pid in left}
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left behind: {names}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """No test skips itself into green: a skip (a parameter set that came out empty, a
    missing file, pytest.skip) is reported as a failure, in CI and everywhere else."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = f"{item.nodeid} skipped itself ({reason}); this suite allows no skips"


# Tests that start OS processes (services, a `cosim` command, a Dask cluster): slower, and
# what `pytest -m "not process"` leaves out for a quick run of the unit tests.
PROCESS_MODULES = {"test_lockstep", "test_faults", "test_deploy", "test_batch_interrupt",
                   "test_cli_input", "test_hostile_bus", "test_memory", "test_live", "test_pool"}
PROCESS_FIXTURES = {"no_leftover_processes", "traces"}   # traces: test_plots' recorded runs


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1]
        if module in PROCESS_MODULES or PROCESS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.process)
