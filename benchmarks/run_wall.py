"""A whole run's wall time against the simulated time, start-up included (run by hand).

    .venv/bin/python benchmarks/run_wall.py [SCENARIO.toml] [--repeat R] [--solvers ipopt sqp_rti]

For each solver, R runs of the scenario (seed 1), interleaved:

- ``cosim run``: the command as a user types it, in a new process (interpreter start,
  imports, four service processes started and stopped, the trace written);
- ``pooled``: a run of a batch's service pool (orchestrator/pool.py) after its first run,
  i.e. what each further run of a `cosim compare` or `cosim sweep` costs a worker.

Prints the median wall time and the factor simulated time / wall time ("x real time").
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.lockstep import Lockstep  # noqa: E402
from orchestrator.pool import ServicePool  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--solvers", nargs="+", default=["ipopt", "sqp_rti"])
    args = parser.parse_args()
    cosim = Path(sys.executable).with_name("cosim")
    text = Path(args.scenario).read_text()
    print(f"{Path(args.scenario).name}, seed 1, {args.repeat} runs each (interleaved)")
    print(f"{'solver':>8} {'how':>10} {'steps':>6} {'simulated s':>12} {'wall s (median)':>16} "
          f"{'min':>6} {'max':>6} {'x real time':>12}")
    with tempfile.TemporaryDirectory() as tmp, ServicePool() as pool:
        for solver in args.solvers:
            overrides = [("seed", 1), ("planner.solver", solver)]
            scenario, _ = load_scenario(args.scenario, overrides)
            Lockstep(scenario, text, Path(tmp) / f"warm-{solver}", pool=pool).run()   # starts the pool
            walls: dict[str, list[float]] = {"cosim run": [], "pooled": []}
            steps = 0
            for r in range(args.repeat):
                started = time.perf_counter()
                subprocess.run([str(cosim), "run", args.scenario, "--seed", "1", "--set",
                                f"planner.solver={solver}", "--out", f"{tmp}/cli-{solver}-{r}"],
                               check=True, capture_output=True)
                walls["cosim run"].append(time.perf_counter() - started)
                started = time.perf_counter()
                result = Lockstep(scenario, text, Path(tmp) / f"pool-{solver}-{r}", pool=pool).run()
                walls["pooled"].append(time.perf_counter() - started)
                steps = result.summary["steps"]
            simulated = steps * scenario.dt_s
            for how, values in walls.items():
                med = float(np.median(values))
                print(f"{solver:>8} {how:>10} {steps:>6} {simulated:>12.1f} {med:>16.2f} "
                      f"{min(values):>6.2f} {max(values):>6.2f} {simulated / med:>12.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
