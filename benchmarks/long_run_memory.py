"""Memory of every process over a long run (run by hand).

    .venv/bin/python benchmarks/long_run_memory.py [--steps 100000] [--every 10000]

A `cosim run` as the CLI makes it (four service processes over Zenoh, the orchestrator in
this process, the MCAP trace written), of a mission that cannot end early: the short test
layout with the robot limited to 0.01 m/s, so it runs for --steps steps. Prints each
process's resident memory (VmRSS from /proc) every --every steps, and at the end the
growth from the first checkpoint, per process. Issue 15's target: under 300 MB per process
for 100,000 steps, flat (within 10 %) from step 1,000 on.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.lockstep import Lockstep  # noqa: E402
from tests.helpers import endless_scenario, rss_mb  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--every", type=int, default=10_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scenario = endless_scenario(Path(tmp), args.steps)
        run = None
        rows: list[tuple[int, dict[str, float]]] = []
        started = time.perf_counter()

        def sample(step, _produced):
            if step % args.every == 0 or step == 1000:
                row = {"orchestrator": rss_mb(), **{n: rss_mb(pr.pid) for n, pr in run.procs.items()}}
                rows.append((step, row))
                rate = step / max(time.perf_counter() - started, 1e-9)
                print(f"step {step:7d}  " + "  ".join(f"{n} {v:6.1f} MB" for n, v in row.items())
                      + f"   ({rate:.0f} steps/s)", flush=True)

        run = Lockstep(scenario, "", Path(tmp) / "run", progress=sample)
        result = run.run()
        trace_mb = (Path(tmp) / "run" / "trace.mcap").stat().st_size / 1e6
    first = next(row for step, row in rows if step >= 1000)
    last = rows[-1][1]
    print(f"\n{result.summary['steps']} steps in {time.perf_counter() - started:.0f} s; "
          f"trace {trace_mb:.0f} MB")
    for name in last:
        print(f"{name:12s} step 1000: {first[name]:6.1f} MB   end: {last[name]:6.1f} MB   "
              f"growth {100 * (last[name] / first[name] - 1):+.1f} %")


if __name__ == "__main__":
    main()
