"""Where the time of a whole `cosim run` goes, per 100 ms cycle (run by hand).

    .venv/bin/python benchmarks/run_split.py [SCENARIO.toml] [--method M] [--seed S] [--repeat R]
        [--set KEY=VALUE ...]      # e.g. --set planner.solver=sqp_rti

Runs the scenario in lockstep as `cosim run` does (four service processes over Zenoh on
loopback) and splits each cycle (tick published -> last message of the step received) into:
planner, safety filter and the other services (world + channel), from the compute time
each service's scheduler measures around its handlers (`<service>/bus/stats`); the
orchestrator's own work (tick, decode/validation of every message, MCAP recording:
`orchestrator/stats.overhead_ms`); and transport = cycle - services - orchestrator (Zenoh,
msgpack, process scheduling). Prints median / p90 / p99 over all steps but the first.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.lockstep import Lockstep  # noqa: E402
from orchestrator.recorder import read_messages  # noqa: E402
from orchestrator.scenario import load_scenario, parse_override  # noqa: E402
from services import protocol as p  # noqa: E402


def split(trace: Path, run_id: str) -> dict[str, list[float]]:
    per_step: dict[int, dict[str, dict]] = {}
    for key, _t, msg in read_messages(trace):
        per_step.setdefault(msg["step"], {})[p.topic_of(run_id, key)] = msg
    rows: dict[str, list[float]] = {k: [] for k in
                                    ("cycle", "planner", "safety", "world+channel", "orchestrator", "transport")}
    for step in sorted(per_step)[1:]:            # step 0 includes the cold solve
        m = per_step[step]
        cycle = m[p.ORCHESTRATOR_STATS]["cycle_ms"]
        planner = m[p.PLANNER_BUS_STATS]["compute_ms"]
        safety = m[p.SAFETY_BUS_STATS]["compute_ms"]
        others = m[p.WORLD_BUS_STATS]["compute_ms"] + m[p.CHANNEL_BUS_STATS]["compute_ms"]
        orch = m[p.ORCHESTRATOR_STATS]["overhead_ms"]
        rows["cycle"].append(cycle)
        rows["planner"].append(planner)
        rows["safety"].append(safety)
        rows["world+channel"].append(others)
        rows["orchestrator"].append(orch)
        rows["transport"].append(cycle - planner - safety - others - orch)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    parser.add_argument("--method", default="proposed")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=1, help="runs to pool (default 1)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="scenario override, as for `cosim run --set`")
    args = parser.parse_args()
    overrides = [("planner.method", args.method), ("seed", args.seed),
                 *(parse_override(s) for s in args.overrides)]
    scenario, _ = load_scenario(args.scenario, overrides)
    pooled: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            run_id = f"bench-split-{r}"
            result = Lockstep(scenario, Path(args.scenario).read_text(), Path(tmp) / str(r),
                              run_id=run_id).run()
            for k, v in split(result.trace_path, run_id).items():
                pooled.setdefault(k, []).extend(v)
    n = len(pooled["cycle"])
    median_cycle = float(np.median(pooled["cycle"]))
    print(f"{scenario.name} / {args.method} / seed {args.seed} / solver {scenario.planner.solver}"
          f"{' / ' + ' '.join(args.overrides) if args.overrides else ''}: {n} steps "
          f"(step 0 excluded), {args.repeat} run(s)")
    print(f"{'part':<14}{'median ms':>10}{'p90 ms':>9}{'p99 ms':>9}{'share of median cycle':>24}")
    for part, values in pooled.items():
        arr = np.asarray(values)
        med = float(np.median(arr))
        share = "" if part == "cycle" else f"{100 * med / median_cycle:.0f} %"
        print(f"{part:<14}{med:>10.2f}{np.percentile(arr, 90):>9.2f}{np.percentile(arr, 99):>9.2f}{share:>24}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
