"""Planner and safety-filter cost against the number of people (run by hand).

    .venv/bin/python benchmarks/crowd_scaling.py [SCENARIO.toml] [--people 5 10 20 50]
        [--solvers ipopt sqp_rti] [--methods proposed motion_baseline] [--seed S] [--max-steps K]

Scenario 2 (default) with people added until it has the given number
(experiments/random_scenario.py ``with_crowd``: uniform in the workspace, uniform
headings, 0.1-0.4 m/s). Each row is one in-process closed loop (no transport), so the
planner sees the states its own commands produce; the times are the services' own
compute per step (their schedulers' measure, `<service>/bus/stats`), over the steps after
the first (step 0 is the cold solve). The outcome is printed beside the times: a planner
that is fast because it fails is not fast.

``--methods motion_baseline`` measures the same NLP without its communication terms (the
LOS indicator of every person, the rate and the buffer): the same collision constraints,
so its time is what the proposed method could reach if its shadow model cost nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from experiments.random_scenario import with_crowd  # noqa: E402
from orchestrator.inprocess import run_inprocess  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402
from services import protocol as p  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    parser.add_argument("--people", type=int, nargs="+", default=[5, 10, 20, 50])
    parser.add_argument("--solvers", nargs="+", default=["ipopt", "sqp_rti"])
    parser.add_argument("--methods", nargs="+", default=["proposed"])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop each run after this many steps (default: the scenario's)")
    args = parser.parse_args()
    base, _ = load_scenario(args.scenario, [("seed", args.seed)])
    print(f"{base.name}, seed {args.seed}, N = {base.planner.horizon}; per-step compute, steps 1..K")
    print(f"{'people':>6} {'method':>15} {'solver':>8} {'steps':>6} {'planner med':>12} {'p90':>7} {'p99':>7} "
          f"{'> 100 ms':>9} {'filter med':>11} {'p99':>6} {'goal':>5} {'coll.':>6} {'E [J]':>7} {'wall s':>7}")
    for n in args.people:
        crowd = with_crowd(base, n, seed=args.seed)
        for method, solver in ((m, s) for m in args.methods for s in args.solvers):
            sc = crowd.replace(planner=dataclasses.replace(crowd.planner, solver=solver, method=method))
            started = time.perf_counter()
            run = run_inprocess(sc, max_steps=args.max_steps)
            wall = time.perf_counter() - started
            planner = np.array([m["compute_ms"] for t, m in run.messages
                                if t == p.PLANNER_BUS_STATS])[1:]
            safety = np.array([m["compute_ms"] for t, m in run.messages
                               if t == p.SAFETY_BUS_STATS])[1:]
            s = run.summary
            print(f"{n:>6} {method:>15} {solver:>8} {len(planner):>6} {np.median(planner):>12.1f} "
                  f"{np.percentile(planner, 90):>7.1f} {np.percentile(planner, 99):>7.1f} "
                  f"{int((planner > 100).sum()):>9} {np.median(safety):>11.2f} "
                  f"{np.percentile(safety, 99):>6.2f} {str(s['reached_goal']):>5} "
                  f"{s['collisions']:>6} {s['total_energy_J']:>7.1f} {wall:>7.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
