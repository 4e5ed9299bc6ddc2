"""Random streams keyed by (seed, step, purpose).

Every random draw of a run (obstacle noise, fading) comes from a generator seeded with
the run's seed, the step index and the purpose of the draw, never from a generator that
advances with the run. So every method sees the same draws for a seed (common random
numbers: comparisons are paired), and what one method does never shifts another draw.
"""

from __future__ import annotations


import numpy as np

# Purposes are fixed small integers: renaming a Python symbol must not change the draws.
OBSTACLE_NOISE = 1
FADING = 2


def stream(seed: int, step: int, purpose: int, index: int = 0) -> np.random.Generator:
    """A fresh generator for one (seed, step, purpose, index) cell."""
    if seed < 0 or step < 0:
        raise ValueError("seed and step must be non-negative")
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, step, purpose, index])))

