"""Per-step solve time of the NMPC planner in closed loop, per method and horizon (by hand).

    .venv/bin/python benchmarks/planner_closed_loop.py [SCENARIO.toml] [--horizons 30 40]
        [--methods proposed motion_baseline comm_baseline] [--seed S] [--set KEY=VALUE ...]

Default: scenario 2 (base station at (10, 0), five moving people), horizons 30 and 40, all
three methods. Each run is the whole in-process closed loop (orchestrator/inprocess.py:
world, channel, planner, safety filter; no transport), so the planner sees the states its
own commands (after the filter) produce. The time is PlannerOutput.solve_ms, the
wall-clock of the solver call alone (planner/stats.solve_ms). Step 0 is the cold solve
and is reported on its own; the statistics are over the warm-started steps 1..K. The
iteration counts, the solver failures (fallback commands) and the run's outcome are
printed next to the times: a fast planner that fails or wanders is not a fast planner.

For the references beyond the paper, "step0" is their planning before the run:
best_fixed_rate's grid search and offline_optimum's whole-mission solve (its targets, from
an in-process proposed run, are outside the planner and in wall_s only); their later steps
are a pure-pursuit rollout and a table lookup. rate_only's time is its two NMPC solves.

The VM's latency spikes make maxima irreproducible; compare medians and p90.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.inprocess import run_inprocess  # noqa: E402
from orchestrator.scenario import load_scenario, parse_override  # noqa: E402
from services import protocol as p  # noqa: E402
from services.settings import METHODS  # noqa: E402



def closed_loop_with_solver_stats(path: str, sets: list[str]):
    """One in-process closed loop; returns (result, solve_ms, iterations, statuses), the
    last three per step.

    Shared with benchmarks/planner_speed.py."""
    scenario, _ = load_scenario(path, [parse_override(s) for s in sets])
    solve_ms: list[float] = []
    iterations: list[int] = []
    statuses: list[str] = []

    def on_step(step: int, produced: dict) -> None:
        stats = produced.get(p.PLANNER_STATS)
        if stats is not None:
            solve_ms.append(stats["solve_ms"])
            iterations.append(stats["iterations"])
            statuses.append(stats["status"])

    return run_inprocess(scenario, on_step=on_step), solve_ms, iterations, statuses


def run(path: str, method: str, horizon: int, seed: int | None, overrides: list[str]) -> dict:
    sets = [f"planner.method={method}", f"planner.horizon={horizon}", *overrides]
    if seed is not None:
        sets.append(f"seed={seed}")
    t0 = time.perf_counter()
    result, solve_ms, iterations, _ = closed_loop_with_solver_stats(path, sets)
    wall_s = time.perf_counter() - t0
    warm = np.asarray(solve_ms[1:]) if len(solve_ms) > 1 else np.asarray([np.nan])
    its = np.asarray(iterations[1:]) if len(iterations) > 1 else np.asarray([0])
    s = result.summary
    return {
        "method": method, "N": horizon, "steps": len(solve_ms), "step0_ms": solve_ms[0],
        "step0_it": iterations[0], "median": float(np.median(warm)),
        "p90": float(np.percentile(warm, 90)), "p99": float(np.percentile(warm, 99)),
        "max": float(warm.max()), "it_median": float(np.median(its)), "it_max": int(its.max()),
        "failures": s["planner_failures"], "goal": s["reached_goal"], "T_s": s["duration_s"],
        "energy_J": s["total_energy_J"], "lost_Mb": s["lost_Mb"],
        "nlos_tx": s["nlos_tx_steps"], "collisions": s["collisions"], "wall_s": wall_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    ap.add_argument("--horizons", type=int, nargs="+", default=[30, 40])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="scenario override, as for cosim run")
    args = ap.parse_args()

    print(f"scenario {args.scenario}; solve time of the planner per step [ms], "
          "statistics over the warm steps 1..K")
    header = (f"{'method':16s} {'N':>3s} {'steps':>5s} | {'step0':>7s} {'it0':>4s} | "
              f"{'median':>6s} {'p90':>6s} {'p99':>6s} {'max':>6s} | {'it med':>6s} {'it max':>6s} "
              f"{'fail':>4s} | {'goal':>4s} {'T [s]':>5s} {'E [J]':>7s} {'lost':>5s} "
              f"{'NLOS tx':>7s} {'coll':>4s}")
    print(header)
    print("-" * len(header))
    for horizon in args.horizons:
        for method in args.methods:
            r = run(args.scenario, method, horizon, args.seed, args.overrides)
            print(f"{r['method']:16s} {r['N']:3d} {r['steps']:5d} | {r['step0_ms']:7.1f} "
                  f"{r['step0_it']:4d} | {r['median']:6.1f} {r['p90']:6.1f} {r['p99']:6.1f} "
                  f"{r['max']:6.1f} | {r['it_median']:6.1f} {r['it_max']:6d} {r['failures']:4d} | "
                  f"{'yes' if r['goal'] else 'NO':>4s} {r['T_s']:5.1f} {r['energy_J']:7.1f} "
                  f"{r['lost_Mb']:5.1f} {r['nlos_tx']:7d} {r['collisions']:4d}", flush=True)


if __name__ == "__main__":
    main()
