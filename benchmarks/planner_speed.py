"""Planner speed per solver mode and horizon, over seeds, with the closed-loop outcome (by hand).

    .venv/bin/python benchmarks/planner_speed.py [SCENARIO.toml] [--modes ipopt sqp_rti]
        [--horizons 40] [--seeds 1 2 ... 20] [--method proposed] [--jit] [--set KEY=VALUE ...]

Default: scenario 2, the proposed method, N = 40, seeds 1..20, modes ipopt (converged
interior point) and sqp_rti (one Gauss-Newton SQP step with HPIPM per decision). Each run is
the whole in-process closed loop (orchestrator/inprocess.py). The time is
PlannerOutput.solve_ms (the solver call alone); step 0 (the cold, converged Ipopt solve of
every mode) is excluded, the statistics pool the warm steps of all seeds. Iterations are
Ipopt iterations (ipopt) or HPIPM iterations summed over the SQP steps (sqp_rti). With --jit
the functions are compiled (once per problem, cached; the build is before the loop and is
not timed). Next to the times: failures (fallback commands), for sqp_rti the steps whose QP
HPIPM solved only on its retry from a smaller barrier (retry) and those it did not solve, which
Ipopt solved instead (QP->NLP, with energy_nmpc's steps that lowered no merit; both
included in the times), mean total energy, collisions,
power violations (steps above P_max), lost data and NLOS transmissions, summed or averaged
over the seeds, and the ratio of the median to the paper's PANOC times (34 ms at N = 30,
55 ms at N = 40). The machine's load average is printed: on a shared 2-core VM the
per-step times scale with it; compare medians and p90, maxima are not reproducible.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

sys.path.insert(0, str(Path(__file__).resolve().parent))
from planner_closed_loop import closed_loop_with_solver_stats  # noqa: E402
from services.settings import METHODS  # noqa: E402

PAPER_MS = {30: 34.0, 40: 55.0}
MODES = ("ipopt", "sqp_rti")


def run(path: str, mode: str, horizon: int, seed: int, method: str, jit: bool,
        overrides: list[str]) -> dict:
    sets = [f"planner.method={method}", f"planner.horizon={horizon}", f"planner.solver={mode}",
            f"planner.jit={'true' if jit else 'false'}", f"seed={seed}", *overrides]
    result, solve_ms, iterations, statuses = closed_loop_with_solver_stats(path, sets)
    s = result.summary
    return {"ms": solve_ms[1:], "it": iterations[1:], "failures": s["planner_failures"],
            # real-time iteration: steps whose QP needed HPIPM's retry, and steps whose QP
            # failed and were solved by Ipopt instead
            "retries": sum(st == "rti_retry" for st in statuses[1:]),
            # (or, energy_nmpc, whose step lowered no merit: 'rti_no_descent:ipopt:...')
            "fallbacks": sum(":ipopt:" in st for st in statuses[1:]),
            "energy": s["total_energy_J"], "collisions": s["collisions"],
            "power_viol": s["power_violations"], "lost": s["lost_Mb"],
            "nlos": s["nlos_tx_steps"], "goal": s["reached_goal"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    ap.add_argument("--horizons", type=int, nargs="+", default=[40])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 21)))
    ap.add_argument("--method", default="proposed",
                    choices=METHODS)
    ap.add_argument("--jit", action="store_true", help="compiled functions (cached build)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="scenario override, as for cosim run")
    args = ap.parse_args()

    load0 = os.getloadavg()
    print(f"scenario {args.scenario}; method {args.method}; seeds {args.seeds[0]}.."
          f"{args.seeds[-1]} ({len(args.seeds)}); jit {args.jit}; "
          f"overrides {' '.join(args.overrides) or 'none'}; load average at start "
          f"{load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} ({os.cpu_count()} cores)")
    print("solve time per step [ms] over the warm steps of all seeds; energy etc. per run")
    header = (f"{'mode':8s} {'N':>3s} | {'median':>6s} {'p90':>6s} {'p99':>6s} {'max':>6s} | "
              f"{'it med':>6s} {'it p99':>6s} {'fail':>4s} {'retry':>5s} {'QP->NLP':>7s} | "
              f"{'E mean [J]':>10s} {'E sd':>6s} "
              f"{'coll':>4s} {'P viol':>6s} {'lost Mb':>7s} {'NLOS tx':>7s} {'goal':>5s} | "
              f"{'paper/median':>12s}")
    print(header)
    print("-" * len(header))
    for horizon in args.horizons:
        for mode in args.modes:
            runs = [run(args.scenario, mode, horizon, seed, args.method, args.jit,
                        args.overrides) for seed in args.seeds]
            ms = np.concatenate([r["ms"] for r in runs])
            its = np.concatenate([r["it"] for r in runs])
            energy = np.array([r["energy"] for r in runs])
            paper = PAPER_MS.get(horizon)
            ratio = f"{paper / np.median(ms):12.1f}" if paper else f"{'-':>12s}"
            print(f"{mode:8s} {horizon:3d} | {np.median(ms):6.2f} {np.percentile(ms, 90):6.2f} "
                  f"{np.percentile(ms, 99):6.2f} {ms.max():6.1f} | {np.median(its):6.0f} "
                  f"{np.percentile(its, 99):6.0f} {sum(r['failures'] for r in runs):4d} "
                  f"{sum(r['retries'] for r in runs):5d} {sum(r['fallbacks'] for r in runs):7d} | "
                  f"{energy.mean():10.2f} {energy.std():6.2f} "
                  f"{sum(r['collisions'] for r in runs):4d} "
                  f"{sum(r['power_viol'] for r in runs):6d} "
                  f"{sum(r['lost'] for r in runs):7.3f} {sum(r['nlos'] for r in runs):7d} "
                  f"{sum(bool(r['goal']) for r in runs):2d}/{len(runs):<2d} | {ratio}",
                  flush=True)
    load1 = os.getloadavg()
    print(f"load average at end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")


if __name__ == "__main__":
    main()
