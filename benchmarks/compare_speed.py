"""The same `cosim compare` at two revisions, in one sitting (run by hand).

    .venv/bin/python benchmarks/compare_speed.py [--base REV] [--head REV] [--seeds 1-2]
        [--repeat R] [SCENARIO.toml]

Each revision is checked out into a temporary git worktree and its compare is run as a
user types it (``cosim compare SCENARIO --seeds ... --out DIR``, a new output directory
every time so that no finished run is reused), with this checkout's virtual environment
and the worktree first on PYTHONPATH, so that the orchestrator and every service process
import that revision's code. The two revisions alternate, R times, so that a change in the
machine's load falls on both.

Prints per revision the median wall time of the whole command, its runs and the wall time
per run (in case the two revisions' compares run different sets of methods), then the
ratio base / head. The default base, 234a63d, is the last commit before issue 17's work
began (its "today": new service processes for every run, the offline bound repeating the
proposed run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ISSUE_17_BASE = "234a63d"


def _worktree(rev: str, where: Path) -> Path:
    known = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--verify", "-q", f"{rev}^{{commit}}"],
                           capture_output=True)
    if known.returncode != 0:
        raise SystemExit(f"compare_speed: {rev!r} is not a commit of {REPO}")
    path = where / rev.replace("/", "_")
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q", str(path), rev],
                   check=True)
    return path


def _compare(tree: Path, scenario: str, seeds: str, out: Path) -> tuple[float, int]:
    """Wall seconds of one compare at ``tree`` and the number of runs it made."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-c",
                           "import sys; from cosim.cli import main; sys.exit(main())",
                           "compare", scenario, "--seeds", seeds, "--out", str(out)],
                          cwd=tree, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"compare at {tree.name} failed (exit {done.returncode}):\n"
                         + done.stderr[-2000:])
    runs = len(list((out / "runs").glob("*/summary.json")))
    return wall, runs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/scenario1.toml",
                        help="scenario path inside each revision (default scenarios/scenario1.toml)")
    parser.add_argument("--base", default=ISSUE_17_BASE,
                        help=f"the earlier revision (default {ISSUE_17_BASE}, before issue 17)")
    parser.add_argument("--head", default="HEAD", help="the later revision (default HEAD)")
    parser.add_argument("--seeds", default="1-2")
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()
    walls: dict[str, list[float]] = {args.base: [], args.head: []}
    runs: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp_text:
        tmp = Path(tmp_text)
        trees: dict[str, Path] = {}
        try:
            for rev in walls:
                trees[rev] = _worktree(rev, tmp)
            for r in range(args.repeat):
                for rev, tree in trees.items():
                    wall, n = _compare(tree, args.scenario, args.seeds, tmp / f"out-{r}-{tree.name}")
                    walls[rev].append(wall)
                    runs[rev] = n
                    print(f"  repeat {r + 1}, {rev}: {wall:.1f} s, {n} runs", flush=True)
        finally:
            for tree in trees.values():
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)],
                               check=False)
    print(f"cosim compare {args.scenario} --seeds {args.seeds}, {args.repeat} time(s) each, alternating")
    print(f"{'revision':>10} {'runs':>5} {'wall s (median)':>16} {'s per run':>10}")
    median = {rev: float(np.median(w)) for rev, w in walls.items()}
    for rev in walls:
        print(f"{rev:>10} {runs[rev]:>5} {median[rev]:>16.1f} {median[rev] / max(runs[rev], 1):>10.2f}")
    per_run = {rev: median[rev] / max(runs[rev], 1) for rev in walls}
    print(f"base / head: {median[args.base] / median[args.head]:.2f} (whole command), "
          f"{per_run[args.base] / per_run[args.head]:.2f} (per run)")
    print(json.dumps({"walls_s": walls, "runs": runs}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
