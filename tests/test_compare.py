"""compare / sweep / random families: arithmetic on fixed inputs, and real batches."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time

import pytest

from experiments import compare, random_scenario, stats, sweep
from tests.helpers import SCENARIOS
from experiments.batch import code_version, execute, parse_seeds, run_key
from services.settings import METHODS, Scenario, ScenarioError


def test_estimate_hand_computed():
    e = stats.estimate([1.0, 2.0, 3.0, 4.0])
    # mean 2.5, s = sqrt(5/3) = 1.29099, t_{0.975,3} = 3.18245: half width 2.05426
    assert e.mean == 2.5 and e.median == 2.5
    assert e.std == pytest.approx(1.290994, rel=1e-6)
    assert (e.ci_low, e.ci_high) == pytest.approx((2.5 - 2.054260, 2.5 + 2.054260), rel=1e-5)
    one = stats.estimate([7.0])
    assert one.mean == 7.0 and math.isnan(one.ci_low)
    assert stats.estimate([]).n == 0


def test_paired_reduction_hand_computed():
    red = stats.paired_reductions_percent([80.0, 90.0], [100.0, 100.0])
    assert red == pytest.approx([20.0, 10.0])
    e = stats.estimate(red)
    # mean 15, s = 7.0711, t_{0.975,1} = 12.7062: half width 63.531
    assert e.mean == pytest.approx(15.0)
    assert e.ci_high - e.mean == pytest.approx(63.531, rel=1e-4)


def _summary(method, policy, seed, total, lost=0.0):
    return {"status": "ok", "method": method, "power_policy": policy, "seed": seed,
            "total_energy_J": total, "motion_energy_J": total - 1.0, "comm_energy_J": 1.0,
            "duration_s": 10.0, "final_buffer_Mb": 100.0, "drain_energy_J": 0.1,
            "power_violations": 0, "nlos_tx_steps": 0, "collisions": 0, "cbf_interventions": 2,
            "solve_ms": {"median": 5.0, "p95": 8.0, "max": 9.0}, "lost_Mb": lost,
            "reached_goal": True}


def test_aggregate_pairs_by_seed_and_flags_worse_runs():
    results = []
    for seed, (p_, m_, c_) in {1: (100.0, 200.0, 110.0), 2: (120.0, 150.0, 100.0), 3: (90.0, 300.0, 95.0)}.items():
        results += [_summary("proposed", "report", seed, p_), _summary("motion_baseline", "report", seed, m_),
                    _summary("comm_baseline", "report", seed, c_)]
        results += [_summary(m, "clip", seed, 1.0, lost=10.0 * seed) for m in METHODS]
    results.append({"status": "failed", "method": "proposed", "power_policy": "clip", "seed": 9,
                    "error": "service 'planner' stopped"})
    agg = compare.aggregate(results)
    red = agg["reductions"]
    assert red["motion_baseline"]["per_seed"] == pytest.approx([50.0, 20.0, 70.0])
    assert red["motion_baseline"]["mean"] == pytest.approx(140.0 / 3)
    assert red["comm_baseline"]["per_seed"] == pytest.approx([100 / 11, -20.0, 100 * 5 / 95])
    assert red["comm_baseline"]["proposed_worse_in"] == [["", 2]]
    assert agg["table"]["proposed"]["lost_Mb@clip"]["mean"] == pytest.approx(20.0)
    assert agg["table"]["proposed"]["total_energy_J@report"]["median"] == 100.0
    assert len(agg["failed"]) == 1
    text = compare.format_table(agg, "t")
    assert "proposed worse in 1 run(s)" in text and "FAILED runs: 1" in text
    md = compare.format_markdown(agg, ["proposed", "motion_baseline", "comm_baseline"]).splitlines()
    assert md[0] == "| metric (mean \u00b1 95% CI, median) | proposed | motion_baseline | comm_baseline |"
    total = next(line for line in md if line.startswith("| total energy [J]"))
    assert total.split(" | ")[1].startswith("103.3 \u00b1")   # (100 + 120 + 90) / 3
    assert "- total-energy reduction vs comm_baseline: " in "\n".join(md)
    assert "proposed worse in 1 of 3 paired seeds" in "\n".join(md)


def test_seed_and_grid_parsing():
    assert parse_seeds("1-3,7,5-6") == [1, 2, 3, 5, 6, 7]
    for bad in ("", "3-1", "a", "-2", "1,,2", "1-2-3", "99999999999999999999"):
        with pytest.raises(ValueError):
            parse_seeds(bad)
    # A typo's range is refused before it is expanded (it would take minutes and gigabytes).
    with pytest.raises(ValueError, match="more than 100,000 seeds"):
        parse_seeds("1-99999999999")
    # A refusal raised in a batch's worker crosses back to the parent whole.
    import pickle
    error = pickle.loads(pickle.dumps(ScenarioError("seed", -1, "at least 0", "s.toml")))
    assert (error.key, error.value, error.allowed, error.source) == ("seed", -1, "at least 0", "s.toml")
    assert sweep.parse_grid("buffer.psi_Mbps=100,500,1000") == ("buffer.psi_Mbps", [100, 500, 1000])
    assert sweep.parse_grid("robot.goal=[9, 5],[9, 6]") == ("robot.goal", [[9, 5], [9, 6]])
    assert sweep.parse_grid("planner.method=proposed,comm_baseline")[1] == ["proposed", "comm_baseline"]
    with pytest.raises(ValueError):
        sweep.parse_grid("buffer.psi_Mbps")


def test_run_key_depends_on_scenario_and_code():
    v = code_version()
    assert run_key({"seed": 1}, v) == run_key({"seed": 1}, v)
    assert run_key({"seed": 1}, v) != run_key({"seed": 2}, v)
    assert run_key({"seed": 1}, v) != run_key({"seed": 1}, "other-code")


def test_random_family_is_valid_and_reproducible(tmp_path):
    from services.channel.model import point_segment_distance
    for seed in range(1, 21):
        data = random_scenario.draw(seed)
        assert data == random_scenario.draw(seed)
        sc = random_scenario.write(seed, tmp_path / f"r{seed}.toml")
        from orchestrator.scenario import load_scenario
        assert load_scenario(tmp_path / f"r{seed}.toml")[0] == sc == Scenario.from_dict(data)
        assert 3 <= len(sc.obstacles) <= 6
        # Every obstacle's shadow lies on the reference path at some time (an NLOS region).
        (sx, sy, _), (gx, gy) = sc.robot.start, sc.robot.goal
        length = math.dist((sx, sy), (gx, gy))
        v = sc.planner.reference_speed_mps
        bs = sc.base_station.position
        for o in sc.obstacles:
            blocked = False
            for k in range(int(length / v / 0.1)):
                s = v * k * 0.1 / length
                px, py = sx + s * (gx - sx), sy + s * (gy - sy)
                ox, oy = o.position[0] + o.velocity[0] * k * 0.1, o.position[1] + o.velocity[1] * k * 0.1
                blocked |= point_segment_distance(ox, oy, px, py, *bs) < o.radius_m
            assert blocked, (seed, o)


def test_a_crowd_keeps_the_scenario_and_adds_valid_people():
    from orchestrator.scenario import load_scenario
    base, _ = load_scenario(SCENARIOS / "scenario2.toml")
    crowd = random_scenario.with_crowd(base, 50, seed=3)
    assert crowd == random_scenario.with_crowd(base, 50, seed=3) != random_scenario.with_crowd(base, 50, seed=4)
    assert len(crowd.obstacles) == 50 and crowd.obstacles[:len(base.obstacles)] == base.obstacles
    assert crowd.replace(obstacles=base.obstacles, name=base.name) == base
    x_lo, x_hi, y_lo, y_hi = base.workspace
    for o in crowd.obstacles[len(base.obstacles):]:
        assert x_lo <= o.position[0] <= x_hi and y_lo <= o.position[1] <= y_hi
        assert min(math.dist(o.position, base.robot.start[:2]), math.dist(o.position, base.robot.goal)) >= 1.5
        assert 0.1 - 1e-3 <= math.hypot(*o.velocity) <= 0.4 + 1e-3


@pytest.mark.process
def test_two_seed_compare_end_to_end(short_scenario_file, tmp_path, no_leftover_processes):
    path = short_scenario_file(duration=1.0)
    out = tmp_path / "cmp"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "compare", str(path), "--seeds", "1-2",
                           "--methods", "proposed", "motion_baseline", "--jobs", "2", "--out", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = list(csv.DictReader(open(out / "compare.csv")))
    assert len(rows) == 2 * 2 * 2  # methods x policies x seeds
    assert {(r["method"], r["power_policy"], r["seed"]) for r in rows} == {
        (m, p, s) for m in ("proposed", "motion_baseline") for p in ("report", "clip") for s in ("1", "2")}
    data = json.loads((out / "compare.json").read_text())
    red = data["reductions"]["motion_baseline"]
    assert red["n"] == 2 and len(red["per_seed"]) == 2
    by = {(r["method"], r["power_policy"], int(r["seed"])): float(r["total_energy_J"]) for r in rows}
    for i, seed in enumerate(red["pairs"]):
        s = seed[1]
        assert red["per_seed"][i] == pytest.approx(
            100 * (1 - by[("proposed", "report", s)] / by[("motion_baseline", "report", s)]))
    assert "total-energy reduction vs motion_baseline" in proc.stdout
    # A clip run whose report twin never met the power limit is written from it (the
    # proposed method's, here): the same figures, and it says so.
    derived = [r for r in rows if r["derived_from"]]
    assert {(r["method"], r["power_policy"]) for r in derived} >= {("proposed", "clip")}
    for r in derived:
        twin = next(t for t in rows if t["out_dir"] == r["derived_from"])
        assert (twin["method"], twin["power_policy"], twin["seed"]) == (r["method"], "report", r["seed"])
        assert float(r["total_energy_J"]) == float(twin["total_energy_J"])
    assert f"{len(derived)} clip runs written from their report twins" in proc.stdout
    assert "8 runs (0 reused from an earlier compare, 0 failed)" in proc.stdout
    assert "compare.md" in proc.stdout.splitlines()[-1]
    # stderr is a pipe: plain progress lines, no bar redrawn in place
    assert re.search(r"^compare short: 8/8 runs done \(0 failed\)", proc.stderr, re.M), proc.stderr
    assert "\r" not in proc.stderr


@pytest.mark.process
def test_interrupted_sweep_resumes_without_repeating_runs(short_scenario_file, tmp_path,
                                                          no_leftover_processes):
    path = short_scenario_file(duration=0.5)
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "cosim.cli", "sweep", str(path), "--grid",
           "buffer.psi_Mbps=100,300,500,700", "--jobs", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and len(list(out.rglob("summary.json"))) < 1:
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)          # Ctrl-C: the whole process group
    proc.communicate(timeout=60)
    finished = {p: p.stat().st_mtime_ns for p in out.rglob("summary.json")}
    assert 1 <= len(finished) < 4
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    for p, mtime in finished.items():
        assert p.stat().st_mtime_ns == mtime     # not run again
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert sorted(float(r["buffer.psi_Mbps"]) for r in rows) == [100, 300, 500, 700]
    assert sum(r["reused"] == "True" for r in rows) == len(finished)
    assert f"{len(finished)} reused" in done.stdout


@pytest.fixture
def resource_tracker():
    """multiprocessing's resource tracker lives as long as this interpreter once dask starts
    it; start it before the leftover check takes its snapshot, so only our processes count."""
    from multiprocessing import resource_tracker as rt
    rt.ensure_running()


@pytest.mark.process
def test_sweep_on_a_local_dask_cluster(short_scenario_file, tmp_path, resource_tracker,
                                       no_leftover_processes):
    from dask.distributed import LocalCluster
    path = short_scenario_file(duration=0.3)
    specs = sweep.plan(str(path), [("buffer.psi_Mbps", [100, 900])], ["proposed"], [1], tmp_path / "dask")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        results = execute(specs, cluster=cluster.scheduler_address)
    assert [r["status"] for r in results] == ["ok", "ok"]
    assert [r["psi_Mbps"] for r in results] == [100, 900]


def test_sweep_reductions_are_paired_by_seed_within_each_grid_point():
    from experiments import reductions
    from tests.helpers import scenario
    near = scenario(base_station={"position": [0.0, 0.0]})
    far = scenario(base_station={"position": [-5.0, -5.0]})
    points = {reductions.point_key({"base_station.position": [0.0, 0.0]}): near,
              reductions.point_key({"base_station.position": [-5.0, -5.0]}): far}
    energy = {("near", "proposed"): [100.0, 90.0], ("near", "motion_baseline"): [200.0, 100.0],
              ("far", "proposed"): [100.0, 100.0], ("far", "motion_baseline"): [125.0, 400.0]}
    results = []
    for where, bs in (("near", [0.0, 0.0]), ("far", [-5.0, -5.0])):
        for method in ("proposed", "motion_baseline"):
            for seed, e in zip((1, 2), energy[(where, method)]):
                results.append({"status": "ok", "method": method, "seed": seed,
                                "total_energy_J": e, "grid": {"base_station.position": bs},
                                "reverse_m": 0.5 * seed if method == "proposed" else 9.0,
                                "nlos_tx_steps": seed, "duration_s": 10.0 + seed})
    results.append({"status": "failed", "method": "proposed", "seed": 3,
                    "grid": {"base_station.position": [0.0, 0.0]}})
    rows = {r["point"]: r for r in reductions.paired(results, points)}
    near_row = rows[reductions.point_key({"base_station.position": [0.0, 0.0]})]
    far_row = rows[reductions.point_key({"base_station.position": [-5.0, -5.0]})]
    assert near_row["mean"] == pytest.approx((50.0 + 10.0) / 2) and near_row["n"] == 2
    assert far_row["mean"] == pytest.approx((20.0 + 75.0) / 2)
    assert near_row["bs_path_distance_m"] == pytest.approx(math.hypot(5.0, 5.0))
    assert far_row["bs_path_distance_m"] == pytest.approx(math.hypot(10.0, 10.0))
    assert near_row["scenario"] == "test" and near_row["proposed_worse_in"] == 0
    # What the proposed method did there: means over the paired seeds.
    assert near_row["proposed_reverse_m"] == pytest.approx(0.75)
    assert near_row["proposed_nlos_tx_steps"] == pytest.approx(1.5)
    assert near_row["proposed_duration_s"] == pytest.approx(11.5) == near_row["baseline_duration_s"]


def test_reduction_figure_plots_the_csv_means_and_the_papers_numbers(tmp_path):
    import matplotlib.pyplot as plt

    from experiments import plots, reductions
    rows = []
    for bs, d, k, mean in (([0.0, 0.0], 7.07, 7, 40.0), ([-2.5, -2.5], 10.6, 7, 55.0),
                           ([0.0, 0.0], 7.07, 20, 30.0), ([-2.5, -2.5], 10.6, 20, 45.0)):
        rows.append({"scenario": "scenario1", "baseline": "motion_baseline",
                     "point": {"base_station.position": bs, "channel.nlos_K_dB": k},
                     "bs_path_distance_m": d, "n": 5, "mean": mean, "ci_low": mean - 5,
                     "ci_high": mean + 5, "median": mean, "proposed_worse_in": 0})
    path = reductions.write_csv(tmp_path / "sweep_reductions.csv",
                                [{**r, "point": reductions.point_key(r["point"])} for r in rows])
    fig, ax = plt.subplots()
    plotted = plots.draw_reductions(ax, reductions.read_csv(path))
    k7 = plotted["scenario1 vs motion baseline (nlos_K_dB = 7), n = 5"]
    assert list(k7[0]) == [7.07, 10.6] and list(k7[1]) == [40.0, 55.0]
    k20 = plotted["scenario1 vs motion baseline (nlos_K_dB = 20), n = 5"]
    assert list(k20[1]) == [30.0, 45.0]
    # The paper's two Scenario 1 numbers, at the distance of scenarios/scenario1.toml.
    star = plotted["paper, scenario1: 37.3 % vs motion baseline"]
    assert star[1][0] == 37.3 and star[0][0] == pytest.approx(math.hypot(5.0, 5.0))
    assert "paper, scenario1: 13.2 % vs communication baseline" in plotted
    assert "distance from the base station" in ax.get_xlabel()
    assert "reduction" in ax.get_ylabel()
    plt.close(fig)
    assert plots.plot_directory(tmp_path, out=tmp_path / "f")[0].name == \
        "fig6_reduction_vs_distance_scenario1.png"


def test_front_figure_draws_each_methods_mean_front_its_default_and_the_floor(tmp_path):
    import matplotlib.pyplot as plt

    from experiments import pareto, plots
    rows = []
    for seed in (1, 2):
        for knob, t, e, default in ((0.4, 25.0, 139.0, False), (0.8, 12.0, 141.0, True),
                                    (1.2, 9.0, 150.0, False)):
            rows.append({"scenario": "scenario1", "method": "proposed", "knob": pareto.KNOBS["proposed"],
                         "knob_value": knob, "seed": seed, "power_policy": "report", "duration_s": t,
                         "total_energy_J": e + seed, "delivered_Mb": 500.0 * t, "reached_goal": True,
                         "default": default, "energy_floor_at_arrival_J": 128.0 + 100.0 / t})
        for cap, t, e in ((12.0, 12.0, 131.0), (60.0, 52.0, 128.4)):
            rows.append({"scenario": "scenario1", "method": "best_fixed_rate",
                         "knob": pareto.KNOBS["best_fixed_rate"], "knob_value": cap, "seed": seed,
                         "power_policy": "report", "duration_s": t, "total_energy_J": e,
                         "delivered_Mb": 500.0 * t, "reached_goal": True, "default": cap == 60.0,
                         "energy_floor_at_arrival_J": 128.0 + 100.0 / t})
    path = pareto.write_csv(tmp_path / "pareto.csv", rows)
    table = pareto.read_csv(path)
    assert len(table) == len(rows) and table[0]["reached_goal"] is True
    fig, ax = plt.subplots()
    drawn = plots.draw_front(ax, table)
    assert [g["duration"]["mean"] for g in drawn["proposed"]] == [9.0, 12.0, 25.0]
    assert [g["energy"]["mean"] for g in drawn["proposed"]] == [151.5, 142.5, 140.5]
    assert [g["default"] for g in drawn["best_fixed_rate"]] == [False, True]
    labels = [h.get_label() for h in ax.get_legend().legend_handles]
    assert any("floor" in label for label in labels)
    plt.close(fig)
    assert plots.plot_directory(tmp_path, out=tmp_path / "f")[0].name == "fig9_energy_time_front_scenario1.png"


@pytest.mark.process
def test_pareto_compare_writes_the_fronts_the_figure_and_the_matched_table(short_scenario_file, tmp_path,
                                                                          no_leftover_processes):
    """`compare --pareto` on a short crossing, two methods: every knob value of each method is
    run after the compare (best_fixed_rate's arrival-matched cap among them), and the fronts
    are matched at the proposed run's arrival."""
    from experiments import pareto
    path = short_scenario_file(duration=14.0)
    out = tmp_path / "cmp"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "compare", str(path), "--seeds", "1",
                           "--methods", "proposed", "best_fixed_rate", "--pareto", "--jobs", "2",
                           "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    with open(out / "pareto.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header[:9] == ["method", "knob", "knob_value", "seed", "power_policy", "duration_s",
                          "total_energy_J", "delivered_Mb", "reached_goal"]
    table = pareto.read_csv(out / "pareto.csv")
    proposed = next(r for r in table if r["method"] == "proposed" and r["default"])
    speeds = sorted(r["knob_value"] for r in table if r["method"] == "proposed")
    assert speeds == sorted(pareto.NMPC_SPEEDS_MPS)
    caps = sorted(r["knob_value"] for r in table if r["method"] == "best_fixed_rate")
    assert caps == sorted([9.0, 11.0, 13.0, 14.0, round(proposed["duration_s"], 6)])
    assert all(r["power_policy"] == "report" for r in table)
    # The arrival-matched fixed-rate run arrives no later than the proposed run.
    matched_run = next(r for r in table if r["method"] == "best_fixed_rate" and not r["default"]
                       and r["knob_value"] == pytest.approx(proposed["duration_s"]))
    assert matched_run["duration_s"] <= proposed["duration_s"] + 1e-9
    assert (out / "figures" / "fig9_energy_time_front_short.png").stat().st_size > 10_000
    markdown = (out / "compare.md").read_text()
    assert "Matched arrival and delivery" in markdown and "| best fixed rate |" in markdown
    data = json.loads((out / "compare.json").read_text())
    energy = data["matched"]["methods"]["best_fixed_rate"]["energy_at_arrival_J"]["mean"]
    in_time = [r["total_energy_J"] for r in table if r["method"] == "best_fixed_rate"
               and r["duration_s"] <= proposed["duration_s"] + 1e-9]
    assert energy == pytest.approx(min(in_time)) and energy <= matched_run["total_energy_J"]
    assert "pareto.csv" in proc.stdout


def test_matched_plans_only_the_runs_that_can_arrive_by_the_proposed_runs_time(tmp_path):
    """`compare --matched`: best_fixed_rate capped at the proposed arrival T_p, energy_nmpc
    and offline_optimum targeting T_p minus the leads, the other NMPC methods only faster,
    the proposed method no knob run; --pareto's full set is a superset."""
    from experiments import pareto
    path = str(SCENARIOS / "scenario2.toml")
    compare_results = [{"status": "ok", "method": "proposed", "power_policy": "report", "seed": 1,
                        "reached_goal": True, "duration_s": 12.8, "final_buffer_Mb": 600.0,
                        "lost_Mb": 0.0}]
    methods = ["proposed", "motion_baseline", "best_fixed_rate", "energy_nmpc", "offline_optimum"]

    def knobs(specs):
        return sorted((s.labels["method"], s.labels["knob_value"]) for s in specs)

    matched = knobs(pareto.plan(path, [1], tmp_path, methods, compare_results, matched_only=True))
    assert matched == sorted([("motion_baseline", 1.0), ("motion_baseline", 1.2),
                              ("best_fixed_rate", 12.8),
                              *((m, round(12.8 - lead, 6)) for m in ("energy_nmpc", "offline_optimum")
                                for lead in pareto.MATCHED_LEADS_S)])
    full = knobs(pareto.plan(path, [1], tmp_path, methods, compare_results))
    assert ("best_fixed_rate", 12.8) in full and len(full) > 3 * len(matched) // 2


def test_matched_and_pareto_are_refused_together(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "compare",
                           str(SCENARIOS / "scenario2.toml"), "--pareto", "--matched",
                           "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "not both" in proc.stderr
