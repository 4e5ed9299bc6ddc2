"""`cosim sweep`: a grid over any scenario keys x methods x seeds, one CSV row per run.

``--grid buffer.psi_Mbps=100,500,1000`` gives one axis; several ``--grid`` options make
the product. Values are read as TOML (numbers, booleans, arrays in brackets) or bare
strings. A run already done with the same scenario, overrides, seed and code version is
not run again (experiments/batch.py), so an interrupted sweep resumes.
"""

from __future__ import annotations

import csv
import itertools
import re
import tomllib
from pathlib import Path
from typing import Sequence

from experiments.batch import RunSpec
from experiments.compare import CSV_FIELDS, _field


def parse_grid(text: str) -> tuple[str, list]:
    """'buffer.psi_Mbps=100,500,1000' -> ('buffer.psi_Mbps', [100, 500, 1000])."""
    if "=" not in text:
        raise ValueError(f"--grid {text!r}: write section.key=v1,v2,...")
    key, raw = text.split("=", 1)
    key = key.strip()
    # Split on commas outside brackets, so array values ([1, 2],[3, 4]) stay whole.
    parts = [p.strip() for p in re.split(r",(?![^\[]*\])", raw) if p.strip()]
    if not key or not parts:
        raise ValueError(f"--grid {text!r}: write section.key=v1,v2,...")
    values = []
    for part in parts:
        try:
            values.append(tomllib.loads(f"v = {part}")["v"])
        except tomllib.TOMLDecodeError:
            values.append(part)
    return key, values


def _slug(value) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(value)).strip("_") or "x"


def plan(scenario_path: str, grid: Sequence[tuple[str, list]], methods: Sequence[str],
         seeds: Sequence[int], out: Path, extra: Sequence[tuple[str, object]] = ()) -> list[RunSpec]:
    keys = [k for k, _ in grid]
    specs = []
    for combo in itertools.product(*(values for _, values in grid)):
        point = dict(zip(keys, combo))
        point_dir = "__".join(f"{_slug(k)}={_slug(v)}" for k, v in point.items()) or "base"
        for method in methods:
            for seed in seeds:
                specs.append(RunSpec(
                    scenario_path=str(scenario_path),
                    overrides=(*extra, *point.items(), ("planner.method", method), ("seed", seed)),
                    out_dir=str(out / "runs" / point_dir / f"{method}-s{seed}"),
                    labels={"method": method, "seed": seed, "grid": point},
                    targets_from=str(out / "runs" / point_dir / f"proposed-s{seed}")
                    if method == "offline_optimum" else ""))
    return specs


def write_csv(path: Path, grid_keys: Sequence[str], results: Sequence[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[*grid_keys, *CSV_FIELDS, "reused"],
                                extrasaction="ignore")
        writer.writeheader()
        for r in results:
            row = {**r, **{k: r.get("grid", {}).get(k) for k in grid_keys}}
            for q in ("median", "p95", "max"):
                row[f"solve_ms_{q}"] = _field(r, f"solve_ms.{q}")
            writer.writerow(row)
    return path
