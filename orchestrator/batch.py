"""Many runs: run specifications, resumable execution, local pool or Dask cluster.

A run is identified by its *run key*: a hash of the resolved scenario (file + overrides +
seed, as the settings the services receive) and of the code version (a hash of every
Python source file of the services and the orchestrator). A run directory whose
summary.json carries the same run key is done and is not run again, so an interrupted
compare or sweep resumes where it stopped; a run that failed, or one from other code, is
run again. summary.json is written last and atomically, so a half-finished run never looks
finished.

Each run is a full multi-process ``cosim run`` (its own run id, its own free port), so
concurrent runs never share a Zenoh key. Runs execute in a local process pool, or on an
existing Dask distributed cluster (``cluster="tcp://HOST:8786"``) whose workers have this
package installed.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from orchestrator.scenario import load_scenario

_SOURCE_ROOTS = ("services", "orchestrator")


def code_version() -> str:
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for top in _SOURCE_ROOTS:
        for path in sorted((root / top).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def run_key(resolved: dict, version: str) -> str:
    blob = json.dumps({"scenario": resolved, "code": version}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:20]


def parse_seeds(text: str) -> list[int]:
    """'1-20', '3', '1,4,9', '1-5,10-12' -> sorted unique seeds."""
    seeds: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise ValueError(f"seeds {text!r}: write e.g. 1-20, 1,4,9 or 1-5,10") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"seeds {text!r}: need at least one non-negative seed")
    return sorted(seeds)


@dataclass(frozen=True)
class RunSpec:
    scenario_path: str
    overrides: tuple[tuple[str, object], ...]
    out_dir: str
    labels: dict = field(default_factory=dict, hash=False, compare=False)


def run_one(spec: RunSpec, version: str) -> dict:
    """Run (or reuse) one run; returns its summary with labels, run_key and status.

    Top-level and picklable: it runs in a pool process or on a Dask worker.
    """
    from orchestrator.lockstep import Lockstep, RunError, RunInterrupted
    scenario, resolved = load_scenario(spec.scenario_path, spec.overrides)
    key = run_key(resolved, version)
    out = Path(spec.out_dir)
    summary_path = out / "summary.json"
    if summary_path.exists():
        try:
            done = json.loads(summary_path.read_text())
            if done.get("run_key") == key and done.get("status") == "ok":
                return {**done, "reused": True}
        except (OSError, json.JSONDecodeError):
            pass
    text = Path(spec.scenario_path).read_text(encoding="utf-8")
    started = time.monotonic()
    base = {**spec.labels, "run_key": key, "code_version": version, "out_dir": str(out),
            "overrides": {k: v for k, v in spec.overrides}}
    try:
        result = Lockstep(scenario, text, out).run()
        summary = {**result.summary, **base, "status": "ok"}
    except RunInterrupted:
        raise   # Ctrl-C: stop the batch, do not go on with the next run
    except RunError as exc:
        summary = {**base, "scenario": scenario.name, "method": scenario.planner.method,
                   "seed": scenario.seed, "status": "failed", "error": str(exc)}
    summary["wall_s"] = time.monotonic() - started
    out.mkdir(parents=True, exist_ok=True)
    tmp = summary_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, summary_path)
    return {**summary, "reused": False}


def execute(specs: Sequence[RunSpec], jobs: int | None = None, cluster: str | None = None,
            on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Run every spec; results in the order of ``specs``."""
    version = code_version()
    results: list[dict | None] = [None] * len(specs)
    if cluster:
        from dask.distributed import Client, as_completed
        with Client(cluster) as client:
            futures = {client.submit(run_one, spec, version, pure=False): i
                       for i, spec in enumerate(specs)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                if on_done:
                    on_done(results[futures[fut]])
        return results  # type: ignore[return-value]
    jobs = max(1, jobs or os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        pending: dict[Future, int] = {}
        todo: Iterable[int] = iter(range(len(specs)))
        # Submit lazily, at most `jobs` at a time, so that Ctrl-C leaves no queue behind.
        for i in todo:
            pending[pool.submit(run_one, specs[i], version)] = i
            if len(pending) >= jobs:
                break
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                results[i] = fut.result()
                if on_done:
                    on_done(results[i])
                nxt = next(todo, None)
                if nxt is not None:
                    pending[pool.submit(run_one, specs[nxt], version)] = nxt
    return results  # type: ignore[return-value]
