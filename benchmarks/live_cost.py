"""What `cosim run --live` costs a lockstep run (run by hand).

    .venv/bin/python benchmarks/live_cost.py [SCENARIO.toml] [--repeat R]

Runs the scenario (default Scenario 2, seed 1, proposed method) in lockstep as `cosim run`
does, R times each way, interleaved: without the live view, with it and nobody connected,
and with it and a Foxglove WebSocket client subscribed to every channel (the test's client,
tests/test_live.py). Prints the median wall time of the step loop (first tick to last
message, from orchestrator/stats cycle_ms summed) and of the whole run, and their ratios
to the run without the live view.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.lockstep import Lockstep  # noqa: E402
from orchestrator.recorder import read_messages  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402
from services import protocol as p  # noqa: E402
from tests.test_live import Viewer  # noqa: E402


def one(scenario, folder: Path, mode: str) -> tuple[float, float]:
    viewer = None
    run = None

    def join(step, _produced):
        nonlocal viewer
        if step == 0 and mode == "client":
            viewer = Viewer(run.live.port)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and len(viewer.subscribed) < 19:
                time.sleep(0.02)
            time.sleep(0.3)

    run = Lockstep(scenario, "", folder, live_port=0 if mode != "off" else None, progress=join)
    started = time.perf_counter()
    result = run.run()
    whole = time.perf_counter() - started
    if viewer is not None:
        viewer.close()
    loop_ms = sum(m["cycle_ms"] for k, _t, m in read_messages(result.trace_path)
                  if k.endswith(p.ORCHESTRATOR_STATS) and m["step"] > 0)
    return loop_ms / 1e3, whole


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    scenario, _ = load_scenario(args.scenario)
    times: dict[str, list[tuple[float, float]]] = {"off": [], "on": [], "client": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeat):
            for mode in times:
                times[mode].append(one(scenario, Path(tmp) / f"{mode}-{r}", mode))
                print(f"repeat {r} {mode:6s}: loop {times[mode][-1][0]:.2f} s, run {times[mode][-1][1]:.2f} s",
                      flush=True)
    base_loop = statistics.median(t[0] for t in times["off"])
    base_run = statistics.median(t[1] for t in times["off"])
    for mode, rows in times.items():
        loop = statistics.median(t[0] for t in rows)
        whole = statistics.median(t[1] for t in rows)
        print(f"{mode:6s} loop median {loop:.2f} s (x{loop / base_loop:.3f})   "
              f"run median {whole:.2f} s (x{whole / base_run:.3f})")


if __name__ == "__main__":
    main()
