"""What a run did, read from its recorded messages: NLOS regions, sending in them, detours.

The paper describes each method's behaviour in words (Sec. V-B/C: "transmits above 1 W in
NLOS", "empties the buffer ahead of each NLOS region", "detours laterally", "avoids all
NLOS regions by moving closer to the base station"). These functions turn a run's messages
(a trace, or the identical messages of an in-process run) into the figures those words
are checked against (tests/test_behaviours.py).

An *NLOS region* is a maximal run of consecutive applied steps whose link is NLOS; the
*approach* to a region is the second before it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

from orchestrator.metrics import group_by_step
from services import protocol as p
from services.settings import Scenario

APPROACH_S = 1.0


@dataclass(frozen=True)
class NlosRegion:
    first_step: int
    last_step: int
    tx_steps: int             # steps of the region with a rate sent > 0
    max_tx_power_W: float
    buffer_at_entry_Mb: float
    min_buffer_in_approach_Mb: float   # the lowest buffer over the second before entry

    @property
    def steps(self) -> int:
        return self.last_step - self.first_step + 1


@dataclass(frozen=True)
class RunBehaviour:
    regions: tuple[NlosRegion, ...]
    nlos_steps: int
    nlos_tx_steps: int
    max_lateral_offset_m: float        # farthest from the straight start-goal line
    max_lateral_offset_toward_bs_m: float   # the same, on the base station's side only
    min_bs_distance_m: float
    overflow_Mb: float


def analyse(scenario: Scenario, messages: Iterable[tuple[str, dict]]) -> RunBehaviour:
    steps = group_by_step(messages)
    states = {k: steps[k][p.WORLD_STATE] for k in steps if p.WORLD_STATE in steps[k]}
    final = max(states)
    applied = [k for k in sorted(steps) if k < final]
    links = {k: steps[k][p.CHANNEL_LINK] for k in applied}
    txs = {k: steps[k][p.CHANNEL_TX] for k in applied}
    approach = max(int(round(APPROACH_S / scenario.dt_s)), 1)

    regions, k_i = [], 0
    while k_i < len(applied):
        k = applied[k_i]
        if links[k]["los"]:
            k_i += 1
            continue
        j_i = k_i
        while j_i + 1 < len(applied) and not links[applied[j_i + 1]]["los"]:
            j_i += 1
        members = applied[k_i:j_i + 1]
        before = [states[m]["buffer_Mb"] for m in range(max(k - approach, 0), k + 1) if m in states]
        regions.append(NlosRegion(
            first_step=k, last_step=applied[j_i],
            tx_steps=sum(1 for m in members if txs[m]["rate_sent_Mbps"] > 0.0),
            max_tx_power_W=max(txs[m]["tx_power_W"] for m in members),
            buffer_at_entry_Mb=states[k]["buffer_Mb"],
            min_buffer_in_approach_Mb=min(before)))
        k_i = j_i + 1

    (sx, sy), (gx, gy) = scenario.robot.start[:2], scenario.robot.goal
    bx, by = scenario.base_station.position
    length = math.hypot(gx - sx, gy - sy) or 1.0
    nx, ny = -(gy - sy) / length, (gx - sx) / length    # unit normal to the path
    bs_side = math.copysign(1.0, (bx - sx) * nx + (by - sy) * ny)
    offsets = [((s["robot"]["x_m"] - sx) * nx + (s["robot"]["y_m"] - sy) * ny) * bs_side
               for s in states.values()]
    return RunBehaviour(
        regions=tuple(regions),
        nlos_steps=sum(r.steps for r in regions),
        nlos_tx_steps=sum(r.tx_steps for r in regions),
        max_lateral_offset_m=max(abs(o) for o in offsets),
        max_lateral_offset_toward_bs_m=max(max(offsets), 0.0),
        min_bs_distance_m=min(math.hypot(s["robot"]["x_m"] - bx, s["robot"]["y_m"] - by)
                              for s in states.values()),
        overflow_Mb=states[final]["lost_Mb"])
