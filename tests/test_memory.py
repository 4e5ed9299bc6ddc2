"""Memory does not grow with run length (issue 15): every process of a real 6,000-step run
has the same resident memory at step 6,000 as at step 1,000, within 10 %.

The orchestrator keeps no message for the summary (orchestrator/metrics.py
SummaryBuilder keeps a few numbers per step); the services prune what they hold per step.
"""

from __future__ import annotations

from orchestrator.lockstep import Lockstep
from tests.helpers import endless_scenario, rss_mb


def test_every_process_has_flat_memory_from_step_1000_to_6000(tmp_path, no_leftover_processes):
    # A short horizon: every process runs the same code per step whatever its length, and
    # the planner's share of the 6,000 steps shrinks (the suite's 15 minutes on 2 cores).
    scenario = endless_scenario(tmp_path, 6000, horizon=5)
    run = None
    rss: dict[int, dict[str, float]] = {}

    def sample(step, _produced):
        if step in (1000, 6000):
            rss[step] = {"orchestrator": rss_mb(), **{n: rss_mb(pr.pid) for n, pr in run.procs.items()}}

    run = Lockstep(scenario, "", tmp_path / "run", progress=sample)
    result = run.run()
    assert result.summary["steps"] == 6000 and not result.summary["reached_goal"]
    for name, at_1000 in rss[1000].items():
        assert rss[6000][name] <= 1.10 * at_1000, (name, rss)
