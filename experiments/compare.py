"""`cosim compare`: the three methods on the same seeds, under both power conventions.

Every (method, power policy, seed) is one run. A clip run whose report twin never met the
power limit is not repeated: its trace is written from the twin's identical messages
(experiments/policy_twin.py; `--run-every-policy` runs it). Energies are reported under
``report`` (the paper's convention: a baseline may need more than 1 W, and that energy
counts); lost data under ``clip`` (the radio obeys P_max and what it cannot send stays in
the buffer, overflowing it). Final buffer and drain energy sit next to the energies so
that no method looks good by arriving full. Fading makes fixed-rate NLOS energy
heavy-tailed, so every figure has its median next to its mean.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Sequence

from experiments import stats
from experiments.batch import RunSpec
from services import methods as planner_methods
from services.settings import DEFAULT_METHODS

POLICIES = ("report", "clip")

# (summary field, label, unit, power policy it is read under)
TABLE_ROWS = (
    ("motion_energy_J", "motion energy", "J", "report"),
    ("comm_energy_J", "communication energy", "J", "report"),
    ("idle_energy_J", "idle energy", "J", "report"),
    ("total_energy_J", "total energy", "J", "report"),
    ("energy_floor_at_arrival_J", "floor at its arrival (no run then spends less)", "J", "report"),
    ("comm_energy_expected_J", "comm. energy, no fading", "J", "report"),
    ("duration_s", "time to goal", "s", "report"),
    ("sent_Mb", "delivered by arrival", "Mb", "report"),
    ("energy_per_delivered_Gb_J", "energy per delivered Gb", "J", "report"),
    ("final_buffer_Mb", "final buffer", "Mb", "report"),
    ("drain_energy_J", "drain energy", "J", "report"),
    ("power_violations", "power violations (steps)", "", "report"),
    ("nlos_tx_steps", "NLOS transmit steps", "", "report"),
    ("reverse_m", "driven in reverse", "m", "report"),
    ("slow_away_s", "below 0.1 m/s mid-course", "s", "report"),
    ("collisions", "collision steps", "", "report"),
    ("cbf_interventions", "CBF interventions", "", "report"),
    ("solve_ms.median", "solve time (median per run)", "ms", "report"),
    ("lost_Mb", "lost data (clip)", "Mb", "clip"),
    ("total_energy_J", "total energy (clip)", "J", "clip"),
)

CSV_FIELDS = ("scenario", "method", "power_policy", "seed", "status", "reached_goal", "steps",
              "duration_s", "motion_energy_J", "comm_energy_J", "idle_energy_J", "total_energy_J",
              "energy_floor_J", "energy_floor_at_arrival_J",
              "comm_energy_expected_J", "sent_Mb", "energy_per_delivered_Gb_J", "lost_Mb",
              "final_buffer_Mb", "drain_energy_J", "max_buffer_Mb", "min_buffer_Mb",
              "power_violations", "max_tx_power_W", "nlos_steps", "nlos_tx_steps",
              "reverse_m", "slow_away_s", "min_clearance_m", "collisions", "cbf_interventions", "deadline_misses",
              "solve_ms_median", "solve_ms_p95", "solve_ms_max", "planner_status", "out_dir", "derived_from")


def _field(summary: dict, name: str):
    value = summary
    for part in name.split("."):
        value = value.get(part) if isinstance(value, dict) else None
    return value


def plan(scenario_path: str, seeds: Sequence[int], out: Path, methods: Sequence[str] = DEFAULT_METHODS,
         policies: Sequence[str] = POLICIES, extra: Sequence[tuple[str, object]] = (),
         label: str | None = None, from_twins: bool = True) -> list[RunSpec]:
    """The runs of a compare, method by method, 'report' before 'clip'. ``from_twins``: a
    clip run may be written from its report twin (experiments/policy_twin.py)."""
    specs = []
    for method in methods:
        for policy in policies:
            for seed in seeds:
                runs = out / "runs" / label if label else out / "runs"
                run_dir = runs / f"{method}-{policy}-s{seed}"
                twin_dir = runs / f"proposed-{policy}-s{seed}"   # offline_optimum's, energy_nmpc's targets
                report_dir = runs / f"{method}-report-s{seed}"
                from_report = from_twins and policy == "clip" and "report" in policies
                specs.append(RunSpec(
                    scenario_path=str(scenario_path),
                    overrides=(*extra, ("planner.method", method), ("channel.power_policy", policy),
                               ("seed", seed)),
                    out_dir=str(run_dir),
                    labels={"method": method, "power_policy": policy, "seed": seed,
                            **({"family": label} if label else {})},
                    # its default run takes its arrival (and delivery) from the proposed run's
                    targets_from=str(twin_dir) if planner_methods.method(method).needs_targets else "",
                    policy_twin=str(report_dir) if from_report else ""))
    return specs


def aggregate(results: Sequence[dict], methods: Sequence[str] = DEFAULT_METHODS) -> dict:
    ok = [r for r in results if r.get("status") == "ok"]
    by = lambda m, pol: sorted((r for r in ok if r["method"] == m and r["power_policy"] == pol),
                               key=lambda r: (r.get("family", ""), r["seed"]))
    table: dict = {}
    for method in methods:
        table[method] = {}
        for name, _label, _unit, policy in TABLE_ROWS:
            values = [_field(r, name) for r in by(method, policy)]
            table[method][f"{name}@{policy}"] = stats.estimate(
                [v for v in values if v is not None]).as_dict()
        runs = by(method, "report")
        table[method]["reached_goal"] = sum(1 for r in runs if r["reached_goal"])
        table[method]["runs"] = len(runs)
    reductions: dict = {}
    if "proposed" in methods:
        proposed = {(r.get("family", ""), r["seed"]): r for r in by("proposed", "report")}
        for baseline in (m for m in planner_methods.order(methods) if m != "proposed"):
            base = {(r.get("family", ""), r["seed"]): r for r in by(baseline, "report")}
            pairs = sorted(set(proposed) & set(base))
            red = stats.paired_reductions_percent(
                [proposed[s]["total_energy_J"] for s in pairs], [base[s]["total_energy_J"] for s in pairs])
            worse = [list(s) for s, r in zip(pairs, red) if r < 0]
            reductions[baseline] = {**stats.estimate(red).as_dict(), "per_seed": red,
                                    "pairs": [list(s) for s in pairs], "proposed_worse_in": worse}
    failed = [{k: r.get(k) for k in ("method", "power_policy", "seed", "family", "error")}
              for r in results if r.get("status") != "ok"]
    return {"table": table, "reductions": reductions, "failed": failed}


def _fmt(e: dict, digits: int = 1) -> str:
    if e["n"] == 0 or e["mean"] is None or math.isnan(e["mean"]):
        return "-"
    mean, med = e["mean"], e["median"]
    fmt = (lambda v: f"{v:.{digits}f}") if abs(mean) < 1e4 else (lambda v: f"{v:.3g}")
    if math.isnan(e["ci_low"]):
        return f"{fmt(mean)} (med {fmt(med)})"
    return f"{fmt(mean)} ± {fmt(e['ci_high'] - mean)} (med {fmt(med)})"


def format_table(agg: dict, title: str, methods: Sequence[str] = DEFAULT_METHODS) -> str:
    rows = [["metric (mean ± 95% CI, median)", *methods]]
    for name, label, unit, policy in TABLE_ROWS:
        digits = 0 if unit in ("", "Mb") else (2 if unit == "ms" else 1)
        cells = [f"{label}" + (f" [{unit}]" if unit else "")]
        cells += [_fmt(agg["table"][m][f"{name}@{policy}"], digits) for m in methods]
        rows.append(cells)
    rows.append(["reached goal (runs)", *[f"{agg['table'][m]['reached_goal']}/{agg['table'][m]['runs']}"
                                        for m in methods]])
    # 34 / 30 characters, wider where a cell needs it: columns never run into each other.
    widths = [max(34 if i == 0 else 30, *(len(str(r[i])) + 2 for r in rows))
              for i in range(1 + len(methods))]
    line = lambda cells: "".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()
    out = [title, line(rows[0]), "-" * (sum(widths) - 4)]
    out += [line(r) for r in rows[1:]]
    for baseline, red in agg["reductions"].items():
        worse = f"; proposed worse in {len(red['proposed_worse_in'])} run(s)" if red["proposed_worse_in"] else \
            "; proposed better in every run"
        if red["n"]:
            ci = "" if math.isnan(red["ci_low"]) else f", 95% CI [{red['ci_low']:.1f}, {red['ci_high']:.1f}]"
            out.append(f"total-energy reduction vs {baseline}: {red['mean']:.1f} %{ci}, "
                       f"median {red['median']:.1f} % over {red['n']} paired seeds{worse}")
    if agg["failed"]:
        out.append(f"FAILED runs: {len(agg['failed'])}: " + "; ".join(
            f"{f['method']}/{f['power_policy']}/seed {f['seed']}: {str(f['error']).splitlines()[0]}"
            for f in agg["failed"][:5]))
    return "\n".join(out)


def write_outputs(out: Path, results: Sequence[dict], agg: dict, meta: dict,
                  front: dict | None = None) -> tuple[Path, Path]:
    """compare.csv, compare.json and compare.md; with ``front`` (compare --pareto) the
    matched-arrival table in compare.md and the matched comparison in compare.json."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / "compare.csv", out / "compare.json"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=("family",) + CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for r in results:
            row = dict(r)
            for q in ("median", "p95", "max"):
                row[f"solve_ms_{q}"] = _field(r, f"solve_ms.{q}")
            writer.writerow(row)
    extra = {"matched": front["matched"]} if front else {}
    json_path.write_text(json.dumps({**meta, **agg, **extra, "runs": list(results)}, indent=2,
                                    default=str) + "\n")
    markdown = format_markdown(agg, planner_methods.order(agg["table"]))
    if front:
        from experiments.pareto import format_matched_markdown
        from experiments.plots import METHOD_NAMES
        markdown += "\n" + format_matched_markdown(front["matched"], METHOD_NAMES)
    (out / "compare.md").write_text(markdown)
    return csv_path, json_path


def format_markdown(agg: dict, methods: Sequence[str]) -> str:
    """The table of format_table as Markdown (compare.md), ready for a report: one row per
    metric, one column per method, then the paired reductions."""
    def cell(e: dict, digits: int) -> str:
        text = _fmt(e, digits)
        return text.replace("±", "\u00b1")
    head = "| metric (mean \u00b1 95% CI, median) | " + " | ".join(methods) + " |"
    lines = [head, "|---" * (len(methods) + 1) + "|"]
    for name, label, unit, policy in TABLE_ROWS:
        digits = 0 if unit in ("", "Mb") else (2 if unit == "ms" else 1)
        lines.append(f"| {label}" + (f" [{unit}]" if unit else "") + " | "
                     + " | ".join(cell(agg["table"][m][f"{name}@{policy}"], digits) for m in methods)
                     + " |")
    lines.append("| reached goal (runs) | " + " | ".join(
        f"{agg['table'][m]['reached_goal']}/{agg['table'][m]['runs']}" for m in methods) + " |")
    lines.append("")
    for baseline, red in agg["reductions"].items():
        if red["n"]:
            ci = "" if math.isnan(red["ci_low"]) else f" [{red['ci_low']:.1f}, {red['ci_high']:.1f}]"
            lines.append(f"- total-energy reduction vs {baseline}: {red['mean']:.1f} %{ci}, median "
                         f"{red['median']:.1f} %, proposed worse in {len(red['proposed_worse_in'])} "
                         f"of {red['n']} paired seeds")
    return "\n".join(lines) + "\n"
