"""Tools over many runs: batches, comparisons, sweeps, statistics, random scenarios,
figures and channel-trace import/export. They call down into orchestrator/ (one run)
and services/; nothing below imports them."""
