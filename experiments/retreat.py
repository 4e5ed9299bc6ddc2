"""`cosim retreat`: is reversing a method's own cheapest plan? A measured search.

Issue 14 asks that no run reverse more than 0.3 m unless a measured search shows that
this is the method's cheapest plan. This module makes that search. A run is replayed in
process (the messages of `cosim run`); at every *onset* of a reverse segment, the step k
at which the planner commands v_0 < 0 after a command v >= 0, the horizon problem it has
just solved is solved again with reversing forbidden,

    min_w J(w; z_k, obstacles_k)   s.t. the NMPC's constraints and v_j >= 0, j = 0..N-1,

cold, from seven starts (NmpcPlanner.forward_starts: the chosen plan with its speeds
clipped at 0, the planner's own cold start, standing still, creeping, driving straight,
arcs to either side). ``J`` is the method's own objective: for the communication baseline the
paper's tracking and input terms plus delta P_T at R = psi. The best of those solves
against the chosen plan's J,

    ratio = min_starts J_forward / J_chosen,

says what not reversing would have cost the method at that moment, in its own terms
(ratio > 1: reversing was the cheaper plan; < 1: the planner had settled in a worse local
optimum than a forward plan). The power share of J_forward says why (a shadow ahead at
R = psi). A search over starts bounds, it does not prove: a forward plan cheaper than all
of these may exist.

The same search runs at every onset of a *slow* stretch mid-course (a command with
0 <= v_0 < 0.1 m/s after one with |v| >= 0.1 m/s, farther than 0.5 m from start and goal:
orchestrator/metrics.py's "below 0.1 m/s mid-course"), with v_j >= 0.1 m/s instead: is
stopping or creeping the method's cheapest plan there?

Each run also keeps the series the figure needs (`cosim plot DIR`: the robot's bearing
from the base station beside every person's shadow, with the reverse segments marked).
"""

from __future__ import annotations

import json
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from orchestrator.inprocess import run_inprocess
from orchestrator.metrics import NEAR_ENDPOINT_M, SLOW_SPEED_MPS, group_by_step
from orchestrator.scenario import load_scenario
from services import protocol as p
from services.planner.nmpc import REVERSE_BELOW_MPS
from services.registry import build_component
from services.settings import Scenario

#: A forward plan whose summed collision slack exceeds this enters a safety disc (m^2).
COLLISION_SLACK_M2 = 1e-6
#: Runs reversing more than this, or slower than 0.1 m/s mid-course for longer than that,
#: are past issue 14's limits.
REVERSE_LIMIT_M = 0.3
SLOW_LIMIT_S = 3.0


@dataclass(frozen=True)
class Onset:
    kind: str                 # 'reverse' (searched with v >= 0) or 'slow' (v >= SLOW_SPEED_MPS)
    step: int
    x_m: float
    y_m: float
    chosen_J: float           # the method's objective at the plan it chose (reversing)
    chosen_tracking_J: float  # its tracking and input terms
    chosen_power_J: float     # its delta sum P_T part (the rest: slack penalties)
    forward_J: float          # the best forward-only plan of the starts (nan: none solved)
    forward_tracking_J: float
    forward_power_J: float
    forward_collision_slack_m2: float   # its summed collision slack (0: clear of everyone)
    forward_start: str        # the start it came from
    forward_solved: int       # starts whose forward-only solve succeeded

    @property
    def ratio(self) -> float:
        return self.forward_J / self.chosen_J if self.chosen_J > 0 else math.nan


@dataclass(frozen=True)
class RunRetreat:
    scenario: str
    method: str
    seed: int
    reverse_m: float
    slow_away_s: float
    duration_s: float
    reached_goal: bool
    nlos_tx_steps: int
    onsets: tuple[Onset, ...]
    series: dict              # per applied step: t, robot x/y, v, los; people x/y/r


def _search(planner, obs, kind: str) -> Onset:
    floor = 0.0 if kind == "reverse" else SLOW_SPEED_MPS
    chosen = planner.last_solution.copy()
    chosen_J, chosen_tracking, chosen_power = planner.objective(obs, chosen)
    best = planner.best_moving_plan(obs, chosen, floor)
    if best is None:
        J = tracking = power = slack = math.nan
    else:
        J, tracking, power = planner.objective(obs, best.w)
        slack = _collision_slack(planner, best.w)
    return Onset(kind=kind, step=obs.step, x_m=obs.pose.x_m, y_m=obs.pose.y_m, chosen_J=chosen_J,
                 chosen_tracking_J=chosen_tracking, chosen_power_J=chosen_power,
                 forward_J=J, forward_tracking_J=tracking, forward_power_J=power,
                 forward_collision_slack_m2=slack, forward_start=best.start if best else "none",
                 forward_solved=best.solved if best else 0)


def _collision_slack(planner, w: np.ndarray) -> float:
    """Sum over stages of the collision slack s_col,j (m^2 into some safety disc)."""
    lay = planner.layout
    if "collision" not in lay.slacks:
        return 0.0
    return float(sum(max(lay.slack(lay.control(w, j), "collision"), 0.0) for j in range(lay.N)))


def analyse_run(scenario: Scenario) -> RunRetreat:
    """The run of ``scenario`` in process, with the forward-only search at every onset."""
    components = [build_component(name, scenario) for name in p.SERVICES]
    planner = next(c for c in components if c.name == "planner").planner
    if not hasattr(planner, "resolve"):
        raise ValueError(f"planner.method = {scenario.planner.method!r}: the search re-solves "
                         f"an NMPC's horizon problem (proposed, motion_baseline, comm_baseline)")
    onsets: list[Onset] = []
    make_step = planner.make_step

    (sx, sy), (gx, gy) = scenario.robot.start[:2], scenario.robot.goal

    def observed(obs, *args, **kwargs):
        out = make_step(obs, *args, **kwargs)
        v, v_last = out.command.v_mps, obs.last_command.v_mps
        x, y = obs.pose.x_m, obs.pose.y_m
        mid_course = (math.hypot(x - sx, y - sy) > NEAR_ENDPOINT_M
                      and math.hypot(x - gx, y - gy) > NEAR_ENDPOINT_M)
        if planner.last_solution is None:
            return out
        if v < REVERSE_BELOW_MPS <= v_last:
            onsets.append(_search(planner, obs, "reverse"))
        elif mid_course and REVERSE_BELOW_MPS <= v < SLOW_SPEED_MPS <= abs(v_last):
            onsets.append(_search(planner, obs, "slow"))
        return out

    planner.make_step = observed
    run = run_inprocess(scenario, components=components)
    s = run.summary
    return RunRetreat(scenario=scenario.name, method=scenario.planner.method, seed=scenario.seed,
                      reverse_m=float(s["reverse_m"]), slow_away_s=float(s["slow_away_s"]),
                      duration_s=float(s["duration_s"]),
                      reached_goal=bool(s["reached_goal"]), nlos_tx_steps=int(s["nlos_tx_steps"]),
                      onsets=tuple(onsets), series=_series(scenario, run.messages))


def _series(scenario: Scenario, messages) -> dict:
    steps = group_by_step(messages)
    applied = [k for k in sorted(steps) if p.WORLD_STATE in steps[k] and p.SAFETY_COMMAND in steps[k]]
    st = [steps[k][p.WORLD_STATE] for k in applied]
    return {
        "t_s": [s["t_s"] for s in st],
        "x_m": [s["robot"]["x_m"] for s in st],
        "y_m": [s["robot"]["y_m"] for s in st],
        "v_mps": [steps[k][p.SAFETY_COMMAND]["v_mps"] for k in applied],
        "los": [bool(steps[k][p.CHANNEL_LINK]["los"]) for k in applied],
        "people_x_m": [[o["x_m"] for o in s["obstacles"]] for s in st],
        "people_y_m": [[o["y_m"] for o in s["obstacles"]] for s in st],
        "people_r_m": [o.radius_m for o in scenario.obstacles],
        "base_station": list(scenario.base_station.position),
        "start": list(scenario.robot.start[:2]),
        "goal": list(scenario.robot.goal),
        "blocking_margin_m": scenario.planner.blocking_margin_m,
    }


def _analyse_job(job: tuple[str, list, int]) -> dict:
    path, overrides, seed = job
    scenario, _ = load_scenario(path, [*overrides, ("seed", seed)])
    return to_dict(analyse_run(scenario))


def to_dict(r: RunRetreat) -> dict:
    """JSON-ready: NaN (no forward plan solved) becomes None."""
    d = asdict(r)
    d["onsets"] = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                    for k, v in dict(asdict(o), ratio=o.ratio).items()} for o in r.onsets]
    return d


def finite(value) -> bool:
    return value is not None and math.isfinite(value)


def analyse(paths: Sequence[str], seeds: Sequence[int], overrides: Sequence[tuple] = (),
            jobs: int = 1, on_done: Callable[[dict], None] | None = None) -> list[dict]:
    """Every (scenario file, seed), ``jobs`` at a time (spawned processes: a CasADi run per
    process). Results in (path, seed) order."""
    work = [(str(path), list(overrides), seed) for path in paths for seed in seeds]
    if jobs <= 1:
        results = []
        for job in work:
            results.append(_analyse_job(job))
            if on_done:
                on_done(results[-1])
        return results
    results: list[dict | None] = [None] * len(work)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_analyse_job, job): i for i, job in enumerate(work)}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            if on_done:
                on_done(results[futures[future]])
    return [r for r in results if r is not None]


def table(results: Sequence[dict]) -> list[dict]:
    """One row per scenario: how many runs reverse, and what the search found at their onsets."""
    rows = []
    for name, kind in ((n, k) for n in dict.fromkeys(r["scenario"] for r in results)
                       for k in ("reverse", "slow")):
        runs = [r for r in results if r["scenario"] == name]
        onsets = [o for r in runs for o in r["onsets"] if o["kind"] == kind]
        ratios = np.array([o["ratio"] for o in onsets if finite(o["ratio"])])
        share = np.array([o["forward_power_J"] / o["forward_J"] for o in onsets
                          if finite(o["forward_J"]) and o["forward_J"] > 0])
        rows.append({
            "scenario": name, "method": runs[0]["method"], "kind": kind, "runs": len(runs),
            # Runs past issue 14's limits: > 0.3 m reversed, or > 3 s slow mid-course.
            "runs_over_limit": (sum(r["reverse_m"] > REVERSE_LIMIT_M for r in runs) if kind == "reverse"
                                else sum(r["slow_away_s"] > SLOW_LIMIT_S for r in runs)),
            "mean": float(np.mean([r["reverse_m" if kind == "reverse" else "slow_away_s"]
                                   for r in runs])),
            "onsets": len(onsets),
            "onsets_unsolved": sum(1 for o in onsets if not finite(o["forward_J"])),
            "forward_in_safety_disc": sum(1 for o in onsets if finite(o["forward_J"])
                                          and o["forward_collision_slack_m2"] > COLLISION_SLACK_M2),
            "forward_dearer": int(np.sum(ratios > 1.0)),
            "ratio_median": float(np.median(ratios)) if len(ratios) else math.nan,
            "ratio_min": float(np.min(ratios)) if len(ratios) else math.nan,
            "forward_power_share_median": float(np.median(share)) if len(share) else math.nan,
        })
    return rows


def format_table(rows: Sequence[dict]) -> str:
    head = (f"{'scenario':<12} {'method':<15} {'onset':<8} {'runs over limit':>15} {'mean':>9} "
            f"{'onsets':>6} {'fwd dearer':>10} {'median ratio':>12} {'min ratio':>9} "
            f"{'fwd power share':>15} {'fwd hits a disc':>15}")
    lines = [head]
    for r in rows:
        unit = "m rev." if r["kind"] == "reverse" else "s slow"
        lines.append(f"{r['scenario']:<12} {r['method']:<15} {r['kind']:<8} "
                     f"{r['runs_over_limit']:>9}/{r['runs']:<5} {r['mean']:>5.2f} {unit:<4}"
                     f"{r['onsets']:>6} "
                     f"{r['forward_dearer']:>4}/{r['onsets'] - r['onsets_unsolved']:<5} "
                     f"{r['ratio_median']:>12.2f} {r['ratio_min']:>9.2f} "
                     f"{r['forward_power_share_median']:>15.2f} {r['forward_in_safety_disc']:>15}")
    return "\n".join(lines)


def write(path: Path, results: Sequence[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"kind": "retreat", "runs": list(results)}, indent=1))
    return path


def read(path: Path) -> list[dict]:
    data = json.loads(Path(path).read_text())
    if data.get("kind") != "retreat":
        raise ValueError(f"{path}: not a `cosim retreat` result (kind {data.get('kind')!r})")
    return data["runs"]
