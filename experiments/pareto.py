"""`cosim compare --pareto`: every method's energy against its time to goal.

Time is free in the paper's evaluation (the Pioneer motion energy vanishes at rest), so a
method that arrives later can look cheaper for that reason alone. Each method therefore
has a documented time knob, swept here over values whose arrivals span the fastest and the
slowest arrival any method reaches in the paper's scenarios (about 9 s to 52 s):

    method                              knob (scenario key)                  values
    proposed, motion_baseline,          planner.reference_speed_mps          NMPC_SPEEDS_MPS
      comm_baseline, rate_only
    best_fixed_rate                     planner.fixed_rate_arrival_cap_s     ARRIVALS_S, the
                                                                             proposed run's arrival
    offline_optimum                     planner.offline_arrival_s            ARRIVALS_S (its
                                                                             default: the proposed run's)

The default operating point of each method is its run in the compare itself (knob value:
the scenario's reference speed, best_fixed_rate's cap max_duration_s, offline_optimum's
arrival = the proposed run's). The front runs are planned after the compare's own runs,
because two knobs take values from the proposed run of the same seed: best_fixed_rate's
arrival-matched cap, and offline_optimum's delivery target (the proposed run's final
buffer and lost data, at every arrival). They run under the 'report' power policy only
(the energies of the compare's tables).

What is written: ``pareto.csv`` (one row per run, the columns of ``CSV_FIELDS``), the
matched-arrival table of compare.md (``matched``), and the front figure
(experiments/plots.py ``figure_front``).

The matched comparison, per seed: a method's energy at the proposed run's arrival time
T_p is that of its cheapest knob run arriving no later than T_p (a run, never an
interpolation between runs; none if every run of the method arrives later); at matched
delivery, what that run delivered less than the proposed run is added at the drain
energy's rate. The references have a run at T_p itself (best_fixed_rate's matched cap,
offline_optimum's default); the NMPC methods have their knob runs only, so theirs is the
best of those that arrive in time.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from experiments import stats
from experiments.batch import RunSpec
from orchestrator.scenario import load_scenario
from services import methods as planner_methods

NMPC_METHODS = ("proposed", "motion_baseline", "comm_baseline", "rate_only")
NMPC_SPEEDS_MPS = (0.2, 0.3, 0.45, 0.6, 0.8, 1.0, 1.2)
ARRIVALS_S = (9.0, 11.0, 13.0, 16.0, 20.0, 25.0, 32.0, 42.0, 52.0)
KNOBS = {**{m: "planner.reference_speed_mps" for m in NMPC_METHODS},
         "best_fixed_rate": "planner.fixed_rate_arrival_cap_s",
         "offline_optimum": "planner.offline_arrival_s",
         "energy_nmpc": "planner.energy_arrival_s"}
POLICY = "report"

CSV_FIELDS = ("method", "knob", "knob_value", "seed", "power_policy", "duration_s",
              "total_energy_J", "delivered_Mb", "reached_goal",
              # beyond the required columns: what each row rests on
              "scenario", "default", "motion_energy_J", "comm_energy_J", "idle_energy_J",
              "energy_floor_at_arrival_J", "lost_Mb", "nlos_tx_steps", "collisions",
              "status", "out_dir")


def default_knob(method: str, scenario, proposed_summary: dict | None) -> float:
    """The knob value of the method's default run in the compare."""
    if method in NMPC_METHODS:
        return scenario.planner.reference_speed_mps
    if method == "best_fixed_rate":
        cap = scenario.planner.fixed_rate_arrival_cap_s
        return min(cap, scenario.max_duration_s) if cap > 0 else scenario.max_duration_s
    if method in ("offline_optimum", "energy_nmpc"):   # the proposed run's arrival
        return proposed_summary["duration_s"] if proposed_summary else math.nan
    raise ValueError(f"no time knob for method {method!r}")


#: `--matched`: the arrival targets of energy_nmpc and offline_optimum besides the proposed
#: run's own, this much earlier (s), so that a run arriving a little after its target
#: still leaves one that arrives in time.
MATCHED_LEADS_S = (0.25, 0.5, 1.0)


def plan(scenario_path: str, seeds: Sequence[int], out: Path, methods: Sequence[str],
         compare_results: Sequence[dict], extra: Sequence[tuple[str, object]] = (),
         matched_only: bool = False) -> list[RunSpec]:
    """The front's runs beyond the compare's own (module docstring), under 'report'.

    ``matched_only`` (`compare --matched`): only the runs that can be a method's value in the
    matched-arrival table, i.e. that arrive by the proposed run's time T_p: the NMPC methods'
    faster reference speeds (none for the proposed method itself), best_fixed_rate's cap at
    T_p (its search's cheapest plan arriving by then), and arrival targets T_p minus
    MATCHED_LEADS_S; a fraction of the front's runs, and no front figure."""
    scenario, _ = load_scenario(scenario_path, extra)
    proposed = {r["seed"]: r for r in compare_results if r.get("status") == "ok"
                and r["method"] == "proposed" and r["power_policy"] == POLICY}
    specs = []
    for method in methods:
        if method not in KNOBS:
            continue
        for seed in seeds:
            p = proposed.get(seed)
            if method in NMPC_METHODS:
                own = default_knob(method, scenario, p)
                values = [v for v in NMPC_SPEEDS_MPS if not math.isclose(v, own)
                          and (not matched_only or (v > own and method != "proposed"))]
            elif method == "best_fixed_rate":
                values = [] if matched_only else [v for v in ARRIVALS_S if v < scenario.max_duration_s]
                if p is not None and p["reached_goal"]:
                    values.append(round(p["duration_s"], 6))   # arriving with the proposed run
            else:   # offline_optimum, energy_nmpc: arrival targets
                if p is None or not p["reached_goal"]:
                    continue   # no delivery target to hold the reference to
                if matched_only:
                    values = [round(p["duration_s"] - lead, 6) for lead in MATCHED_LEADS_S
                              if p["duration_s"] - lead > 0]
                else:
                    values = [v for v in ARRIVALS_S if v <= scenario.max_duration_s
                              and not math.isclose(v, p["duration_s"])]
            targets = () if method != "offline_optimum" else (
                ("planner.offline_final_buffer_Mb", p["final_buffer_Mb"]),
                ("planner.offline_lost_Mb", p["lost_Mb"]))
            for value in sorted(set(values)):
                specs.append(RunSpec(
                    scenario_path=str(scenario_path),
                    overrides=(*extra, ("planner.method", method), ("channel.power_policy", POLICY),
                               ("seed", seed), (KNOBS[method], value), *targets),
                    out_dir=str(out / "pareto" / "runs" / f"{method}-{_knob_slug(method)}{value:g}-s{seed}"),
                    labels={"method": method, "power_policy": POLICY, "seed": seed,
                            "knob": KNOBS[method], "knob_value": value}))
    return specs


def _knob_slug(method: str) -> str:
    return {"planner.reference_speed_mps": "vref", "planner.fixed_rate_arrival_cap_s": "cap",
            "planner.offline_arrival_s": "arrive", "planner.energy_arrival_s": "arrive"}[KNOBS[method]]


def rows(scenario_path: str, compare_results: Sequence[dict], front_results: Sequence[dict],
         extra: Sequence[tuple[str, object]] = ()) -> list[dict]:
    """One row per run of the front: the compare's default runs (under 'report') and the
    knob runs."""
    scenario, _ = load_scenario(scenario_path, extra)
    proposed = {r["seed"]: r for r in compare_results if r.get("status") == "ok"
                and r["method"] == "proposed" and r["power_policy"] == POLICY}
    out = []
    for r in compare_results:
        if r.get("status") != "ok" or r["power_policy"] != POLICY or r["method"] not in KNOBS:
            continue
        out.append(_row(r, default_knob(r["method"], scenario, proposed.get(r["seed"])), True))
    for r in front_results:
        if r.get("status") == "ok":
            out.append(_row(r, r["knob_value"], False))
    return sorted(out, key=lambda row: (planner_methods.rank(row["method"]), row["method"],
                                        row["seed"], row["knob_value"]))


def _row(r: dict, knob_value: float, default: bool) -> dict:
    return {"scenario": r.get("scenario", ""), "method": r["method"], "knob": KNOBS[r["method"]],
            "knob_value": knob_value,
            "seed": r["seed"], "power_policy": r["power_policy"], "duration_s": r["duration_s"],
            "total_energy_J": r["total_energy_J"], "delivered_Mb": r["sent_Mb"],
            "reached_goal": r["reached_goal"], "default": default,
            "motion_energy_J": r["motion_energy_J"], "comm_energy_J": r["comm_energy_J"],
            "idle_energy_J": r.get("idle_energy_J", 0.0),
            "energy_floor_at_arrival_J": r.get("energy_floor_at_arrival_J"),
            "lost_Mb": r["lost_Mb"], "nlos_tx_steps": r["nlos_tx_steps"],
            "collisions": r["collisions"], "status": r.get("planner_status") or "",
            "out_dir": r.get("out_dir", "")}


def write_csv(path: Path, table: Sequence[dict]) -> Path:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(table)
    return path


def read_csv(path: Path) -> list[dict]:
    def number(text: str):
        try:
            return float(text)
        except ValueError:
            return text
    with open(path, newline="") as f:
        out = []
        for row in csv.DictReader(f):
            row = {k: number(v) if k not in ("scenario", "method", "knob", "power_policy", "status", "out_dir")
                   else v for k, v in row.items()}
            for flag in ("reached_goal", "default"):
                row[flag] = str(row[flag]) == "True"
            row["seed"] = int(row["seed"])
            out.append(row)
        return out


# ----------------------------------------------------------------------------- fronts

def efficient(points: Sequence[dict], x: str, more_is_better: bool = False) -> list[dict]:
    """The rows that no other row beats on both ``x`` (time to goal: less is better;
    delivered data with ``more_is_better``) and total energy, ordered from the best x."""
    sign = -1.0 if more_is_better else 1.0
    out: list[dict] = []
    for r in sorted(points, key=lambda r: (sign * r[x], r["total_energy_J"])):
        if not out or r["total_energy_J"] < out[-1]["total_energy_J"]:
            out.append(r)
    return out


def front_at(points: Sequence[dict], x: str, at: float, more_is_better: bool = False,
             keys: Sequence[str] = ("total_energy_J",)) -> dict[str, float]:
    """The front of ``points`` at ``x`` = ``at``: the cheapest run that arrives no later
    (``more_is_better``: that delivers at least as much), its ``keys``; NaN if no run does.
    A run, not an interpolation between runs: every value is one a plan achieved."""
    sign = -1.0 if more_is_better else 1.0
    fits = [r for r in points if sign * r[x] <= sign * at + 1e-9]
    if not fits:
        return {k: math.nan for k in keys}
    best = min(fits, key=lambda r: (r["total_energy_J"], sign * r[x]))
    return {k: float(best[k]) for k in keys}


def drain_J_per_Mb(scenario) -> float:
    """The energy to send one Mb at the goal at the hardware rate in the expected LOS
    channel there (the summary's drain energy, per Mb)."""
    from services.channel.model import cnr_dB, path_gain_dB, required_power_W
    ch, bs = scenario.channel, scenario.base_station.position
    gx, gy = scenario.robot.goal
    cnr = cnr_dB(path_gain_dB(math.hypot(gx - bs[0], gy - bs[1]), True, ch), 0.0, ch)
    return required_power_W(ch.rate_max_Mbps, cnr, ch) / ch.rate_max_Mbps if ch.rate_max_Mbps > 0 else math.inf


def matched_per_seed(table: Sequence[dict], method: str, drain_per_Mb: float = 0.0) -> dict[int, dict]:
    """Per seed with a proposed default run and a run of ``method`` that reached the goal:
    the method's energy at the proposed run's arrival time (its cheapest run arriving no
    later; inf if none), what that run delivered, and its energy at matched delivery too
    (what it delivered less than the proposed run sent at ``drain_per_Mb``)."""
    proposed = {r["seed"]: r for r in table if r["method"] == "proposed" and r["default"]}
    out = {}
    for seed, p in sorted(proposed.items()):
        mine = [r for r in table if r["method"] == method and r["seed"] == seed and r["reached_goal"]]
        if not mine:
            continue
        then = front_at(mine, "duration_s", p["duration_s"], keys=("total_energy_J", "delivered_Mb"))
        short = max(p["delivered_Mb"] - then["delivered_Mb"], 0.0)
        out[seed] = {"energy_at_arrival_J": then["total_energy_J"],
                     "delivered_at_arrival_Mb": then["delivered_Mb"],
                     "energy_at_delivery_J": then["total_energy_J"] + short * drain_per_Mb}
    return out


def matched(table: Sequence[dict], methods: Sequence[str], drain_per_Mb: float = 0.0) -> dict:
    """Per method, over the seeds with a proposed default run: the front's energy at the
    proposed run's arrival time (module docstring) and what it has delivered then; the
    same energy at matched delivery too, i.e. with the energy to send at the goal what it
    delivered less than the proposed run (``drain_per_Mb``: drain_J_per_Mb); and the
    proposed run's saving against the latter, paired by seed."""
    proposed = {r["seed"]: r for r in table if r["method"] == "proposed" and r["default"]}
    out: dict = {"seeds": sorted(proposed), "methods": {}}
    for method in methods:
        at_time, at_data, delivered, saving = [], [], [], []
        for seed, v in sorted(matched_per_seed(table, method, drain_per_Mb).items()):
            e_d = v["energy_at_delivery_J"]
            at_time.append(v["energy_at_arrival_J"])
            delivered.append(v["delivered_at_arrival_Mb"])
            at_data.append(e_d)
            saving.append(100.0 * (1.0 - proposed[seed]["total_energy_J"] / e_d)
                          if math.isfinite(e_d) else math.nan)
        finite = lambda xs: [x for x in xs if math.isfinite(x)]  # noqa: E731
        out["methods"][method] = {
            "energy_at_arrival_J": stats.estimate(finite(at_time)).as_dict(),
            "energy_at_delivery_J": stats.estimate(finite(at_data)).as_dict(),
            "delivered_at_arrival_Mb": stats.estimate(finite(delivered)).as_dict(),
            "proposed_saving_at_arrival_percent": stats.estimate(finite(saving)).as_dict(),
            "per_seed_energy_at_arrival_J": at_time, "per_seed_energy_at_delivery_J": at_data,
            "seeds": len(at_time), "seeds_without_value": len(at_time) - len(finite(at_time)),
            "cheaper_than_proposed": sum(1 for s in saving if math.isfinite(s) and s < 0)}
    out["floor_at_arrival_J"] = stats.estimate(
        [p["energy_floor_at_arrival_J"] for p in proposed.values()
         if isinstance(p.get("energy_floor_at_arrival_J"), float)]).as_dict()
    out["proposed"] = {
        "duration_s": stats.estimate([p["duration_s"] for p in proposed.values()]).as_dict(),
        "total_energy_J": stats.estimate([p["total_energy_J"] for p in proposed.values()]).as_dict(),
        "delivered_Mb": stats.estimate([p["delivered_Mb"] for p in proposed.values()]).as_dict()}
    return out


def mean_front(table: Sequence[dict], method: str) -> list[dict]:
    """Per knob value of ``method``: mean and 95 % CI of time to goal and energy over the
    seeds, whether it is the default, and how many runs reached the goal. The per-seed
    arrival-matched cap of best_fixed_rate is pooled as one point ("matched")."""
    mine = [r for r in table if r["method"] == method]
    p_time = {r["seed"]: r["duration_s"] for r in table if r["method"] == "proposed" and r["default"]}
    groups: dict = {}
    for r in mine:
        key = "matched" if (method == "best_fixed_rate" and not r["default"]
                            and math.isclose(r["knob_value"], p_time.get(r["seed"], math.nan))) \
            else ("default" if r["default"] else r["knob_value"])
        groups.setdefault(key, []).append(r)
    out = []
    for key, runs in groups.items():
        reached = [r for r in runs if r["reached_goal"]]
        t = stats.estimate([r["duration_s"] for r in reached])
        e = stats.estimate([r["total_energy_J"] for r in reached])
        out.append({"knob_value": key if isinstance(key, str) else float(key),
                    "knob_mean": float(np.mean([r["knob_value"] for r in runs])),
                    "default": key == "default", "runs": len(runs), "reached": len(reached),
                    "duration": t.as_dict(), "energy": e.as_dict()})
    return sorted(out, key=lambda g: (math.inf if math.isnan(g["duration"]["mean"]) else g["duration"]["mean"]))


def dominating_point(table: Sequence[dict], method: str) -> dict | None:
    """A point of ``method``'s mean front that arrives no later than the proposed method's
    default run and spends no more (then no idle power makes the proposed method better)."""
    proposed = [r for r in table if r["method"] == "proposed" and r["default"] and r["reached_goal"]]
    if not proposed:
        return None
    t_p = float(np.mean([r["duration_s"] for r in proposed]))
    e_p = float(np.mean([r["total_energy_J"] for r in proposed]))
    for g in mean_front(table, method):
        if g["reached"] and g["duration"]["mean"] <= t_p and g["energy"]["mean"] <= e_p:
            return g
    return None


def break_even_idle_W(table: Sequence[dict], method: str) -> tuple[float, float] | None:
    """The idle powers P at which the proposed method's default run beats every point of
    ``method``'s mean front once each point pays P x its time: the interval [lo, hi] of
    P >= 0 (hi may be inf), or None if there is none. On the means over the seeds."""
    proposed = [r for r in table if r["method"] == "proposed" and r["default"] and r["reached_goal"]]
    if not proposed:
        return None
    t_p = float(np.mean([r["duration_s"] for r in proposed]))
    e_p = float(np.mean([r["total_energy_J"] for r in proposed]))
    lo, hi = 0.0, math.inf
    for g in mean_front(table, method):
        t, e = g["duration"]["mean"], g["energy"]["mean"]
        if not (math.isfinite(t) and math.isfinite(e)):
            continue
        if t > t_p:
            lo = max(lo, (e_p - e) / (t - t_p))
        elif t < t_p:
            hi = min(hi, (e - e_p) / (t_p - t))
        elif e < e_p:
            return None
    return (lo, hi) if lo <= hi else None


def format_matched_markdown(m: dict, names: dict[str, str] | None = None) -> str:
    """compare.md's matched-arrival table."""
    names = names or {}
    p = m["proposed"]

    def cell(e: dict, digits: int = 1) -> str:
        if not e["n"]:
            return "-"
        ci = "" if math.isnan(e["ci_low"]) else f" \u00b1 {e['ci_high'] - e['mean']:.{digits}f}"
        return f"{e['mean']:.{digits}f}{ci}"

    lines = [f"Matched arrival and delivery (the knob runs of `--pareto` or `--matched`, 'report'; {len(m['seeds'])} seeds): "
             f"the proposed method arrives at {p['duration_s']['mean']:.1f} s with "
             f"{p['delivered_Mb']['mean']:.0f} Mb delivered and spends {p['total_energy_J']['mean']:.1f} J.",
             "",
             "| method | energy at the proposed arrival [J] | delivered then [Mb] | "
             "energy at the proposed arrival and delivery [J] | proposed method's saving there [%] "
             "| seeds where it is cheaper than proposed |",
             "|---|---|---|---|---|---|"]
    for method, row in m["methods"].items():
        missing = (f" ({row['seeds_without_value']} seeds without a run arriving by then)"
                   if row["seeds_without_value"] else "")
        lines.append(f"| {names.get(method, method)} | {cell(row['energy_at_arrival_J'])}{missing} | "
                     f"{cell(row['delivered_at_arrival_Mb'], 0)} | {cell(row['energy_at_delivery_J'])} | "
                     f"{cell(row['proposed_saving_at_arrival_percent'])} | "
                     f"{row['cheaper_than_proposed']} of {row['seeds']} |")
    if m["floor_at_arrival_J"]["n"]:
        lines += ["", f"No run arriving at the proposed method's time can spend less than "
                      f"{cell(m['floor_at_arrival_J'])} J (energy_floor_at_arrival_J, orchestrator/floor.py). "
                      "A method's value is its cheapest knob run arriving no later than the proposed "
                      "run (a method with none has no value). At matched delivery, what that run "
                      "delivered less than the proposed run is sent at the goal (the drain "
                      "energy's rule: hardware rate, expected LOS channel)."]
    return "\n".join(lines) + "\n"
