"""One solver thread per process: the four services share two cores, and a solver's
result must not depend on how many threads its BLAS happens to start. The variables are
read when a library loads its BLAS (CasADi's Ipopt plugin at its first nlpsol), so they
are set before that: in the environment of every service process the orchestrator
starts, and by the planner before it builds its solvers (for in-process runs)."""

from __future__ import annotations

import os

SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def single_threaded_env(base: dict | None = None) -> dict:
    """``base`` (default: this process's environment) with one thread per library."""
    return {**(os.environ if base is None else base), **SINGLE_THREAD_ENV}


def use_one_thread() -> None:
    """This process: one thread per library, unless the caller's environment says otherwise."""
    for name, value in SINGLE_THREAD_ENV.items():
        os.environ.setdefault(name, value)
