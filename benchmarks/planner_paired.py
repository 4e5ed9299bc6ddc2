"""Two planner set-ups timed on the same observations, step by step (run by hand).

    .venv/bin/python benchmarks/planner_paired.py [SCENARIO.toml] --b KEY=VALUE [--b ...]
        [--a KEY=VALUE ...] [--seeds 1 2 3] [--set KEY=VALUE ...]

The closed loop (in-process, orchestrator/inprocess.py) is driven by planner A, the
scenario with the --a overrides. At every step planner B, the scenario with the --b
overrides, solves the same observation right after A, from its own warm start, so both see
the same states, obstacles and machine load: the ratio of their solve times per step is
far steadier on a shared 2-core VM than two separate runs (whose medians drift by 10-20 %
with the load). Prints, over the warm steps of all seeds (each seed's first step is the
cold solve), each set-up's median / p90 / p99 solve time and mean iterations, and the
median and quartiles of the per-step ratio B / A. B's plans are not applied, so B's
closed-loop energy is not measured here (benchmarks/planner_speed.py does that).

Example: `--b planner.jit=true` (compiled functions against the SX virtual machine).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.inprocess import run_inprocess  # noqa: E402
from orchestrator.scenario import load_scenario, parse_override  # noqa: E402
from services import protocol as p  # noqa: E402
from services.planner.nmpc import NmpcPlanner  # noqa: E402
from services.registry import build_component  # noqa: E402


def paired_run(path: str, seed: int, common: list[str], a: list[str], b: list[str]):
    """(solve_ms A, solve_ms B, iterations A, iterations B) per warm step of one seed."""
    def scenario(extra):
        sets = [parse_override(s) for s in [f"seed={seed}", *common, *extra]]
        return load_scenario(path, sets)[0]

    sc_a, sc_b = scenario(a), scenario(b)
    components = [build_component(name, sc_a) for name in p.SERVICES]
    planner_a = next(c for c in components if c.name == "planner").planner
    planner_b = NmpcPlanner(sc_b)
    rows: list[tuple[float, float, int, int]] = []
    solve_a = planner_a.make_step

    def make_step(obs):
        out_a = solve_a(obs)
        out_b = planner_b.make_step(obs)
        rows.append((out_a.solve_ms, out_b.solve_ms, out_a.iterations, out_b.iterations))
        return out_a

    planner_a.make_step = make_step
    run_inprocess(sc_a, components=components)
    return rows[1:]                      # step 0: both cold


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    ap.add_argument("--a", action="append", default=[], metavar="KEY=VALUE",
                    help="override of set-up A (drives the loop); default: the scenario")
    ap.add_argument("--b", action="append", default=[], metavar="KEY=VALUE", required=True,
                    help="override of set-up B")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--set", dest="common", action="append", default=[], metavar="KEY=VALUE",
                    help="override for both set-ups")
    args = ap.parse_args()
    rows = np.array([r for seed in args.seeds
                     for r in paired_run(args.scenario, seed, args.common, args.a, args.b)])
    ms_a, ms_b, it_a, it_b = rows.T
    label_a = " ".join(args.a) or "scenario as is"
    label_b = " ".join(args.b)
    print(f"scenario {args.scenario}; seeds {args.seeds}; common {' '.join(args.common) or 'none'}; "
          f"{len(rows)} warm steps")
    print(f"{'set-up':40s} {'median':>7s} {'p90':>7s} {'p99':>7s} {'it mean':>8s}")
    for label, ms, its in ((f"A: {label_a}", ms_a, it_a), (f"B: {label_b}", ms_b, it_b)):
        print(f"{label[:40]:40s} {np.median(ms):7.2f} {np.percentile(ms, 90):7.2f} "
              f"{np.percentile(ms, 99):7.2f} {its.mean():8.2f}")
    ratio = ms_b / ms_a
    q1, q2, q3 = np.percentile(ratio, [25, 50, 75])
    print(f"per-step ratio B / A: median {q2:.3f} (quartiles {q1:.3f}, {q3:.3f})")


if __name__ == "__main__":
    main()
