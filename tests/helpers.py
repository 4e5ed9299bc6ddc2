"""What several test modules need: paths, one scenario builder, trace readers and the
wait for a run in another process to get going."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

from orchestrator.recorder import read_messages
from services import protocol as p
from services.settings import Scenario

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = REPO / "scenarios"


def scenario(start=(0.5, 5.0, 0.0), goal=(9.5, 5.0), obstacles=(), name: str = "test",
             robot: dict | None = None, **sections) -> Scenario:
    """A validated scenario from a few values; ``obstacles`` are tables of the scenario
    format, ``sections`` whole tables (``planner={"horizon": 20}``) or top-level keys."""
    return Scenario.from_dict({"name": name,
                               "robot": {"start": list(start), "goal": list(goal), **(robot or {})},
                               "obstacles": [dict(o) for o in obstacles], **sections})


def deterministic_messages(path: Path, run_id: str) -> list[tuple[str, int, dict]]:
    """(topic, log_time, message) of every non-stats message, run id stripped from the key."""
    return [(p.topic_of(run_id, key), t, msg) for key, t, msg in read_messages(path)
            if not p.is_stats(p.topic_of(run_id, key))]


def wait_for_trace(trace: Path, proc: subprocess.Popen, min_bytes: int = 20_000,
                   timeout_s: float = 120.0) -> None:
    """Until a run in ``proc`` has written a few steps to ``trace`` (the writer flushes
    every step); fails if the run ends or stalls first."""
    deadline = time.monotonic() + timeout_s
    while not (trace.exists() and trace.stat().st_size >= min_bytes):
        assert proc.poll() is None, f"the run ended first (exit code {proc.returncode})"
        assert time.monotonic() < deadline, f"{trace} did not grow to {min_bytes} bytes"
        time.sleep(0.05)


def rss_mb(pid: int | str = "self") -> float:
    """Resident memory of a process (VmRSS from /proc), MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def endless_scenario(folder: Path, steps: int, horizon: int = 15):
    """The short test layout with the goal moved 110 m away and the robot limited to
    0.01 m/s: a run of exactly ``steps`` steps (up to ~109,000, before it could reach the
    goal), for memory over run length."""
    from orchestrator.scenario import load_scenario
    from tests.conftest import SHORT_TOML
    path = folder / "long.toml"
    path.write_text(SHORT_TOML.format(seed=1, method="proposed", duration=steps * 0.1))
    return load_scenario(path, [("robot.v_max_mps", 0.01), ("robot.v_min_mps", -0.01),
                                ("workspace", [0.0, 120.0, 0.0, 10.0]), ("robot.goal", [110.0, 5.0]),
                                ("planner.horizon", horizon)])[0]
