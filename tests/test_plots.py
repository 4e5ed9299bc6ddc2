"""Figures from recorded traces (experiments/plots.py).

Real short runs of Scenario 1 (four service processes each, MCAP written) are plotted;
the vectorised LOS/CNR map is checked against the channel model's scalar functions.
"""

from __future__ import annotations

import math
import json
import os
import shutil
from pathlib import Path

import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from experiments import plots
from orchestrator.lockstep import Lockstep
from orchestrator.recorder import read_messages, read_metadata
from orchestrator.scenario import load_scenario
from services import protocol as p
from services.channel.model import cnr_dB, line_of_sight, path_gain_dB
from services.settings import ChannelSettings
from services.types import Obstacle
from tests.helpers import REPO

SCENARIO1 = REPO / "scenarios" / "scenario1.toml"


# ----------------------------------------------------------------------------- the CNR map

def _random_obstacles(rng, count):
    return [Obstacle(id=j, x_m=float(rng.uniform(0, 10)), y_m=float(rng.uniform(0, 10)),
                     vx_mps=0.0, vy_mps=0.0, radius_m=float(rng.uniform(0.1, 1.0)))
            for j in range(count)]


@pytest.mark.parametrize("bs", [(0.0, 0.0), (10.0, 0.0), (4.0, 6.0)])
def test_los_grid_matches_line_of_sight_on_random_points(bs):
    rng = np.random.default_rng(12345)
    for trial in range(20):
        obstacles = _random_obstacles(rng, int(rng.integers(0, 6)))
        xs = rng.uniform(-1, 11, 400)
        ys = rng.uniform(-1, 11, 400)
        # Special points: the base station itself (zero-length segment), the obstacle
        # centres (inside a disc), and points just behind each obstacle (in its shadow).
        extra = [bs] + [(o.x_m, o.y_m) for o in obstacles]
        for o in obstacles:
            dx, dy = o.x_m - bs[0], o.y_m - bs[1]
            extra.append((o.x_m + 0.5 * dx, o.y_m + 0.5 * dy))
        xs = np.concatenate([xs, [e[0] for e in extra]])
        ys = np.concatenate([ys, [e[1] for e in extra]])
        centres = np.array([(o.x_m, o.y_m) for o in obstacles]).reshape(-1, 2)
        radii = np.array([o.radius_m for o in obstacles])
        grid = plots.los_grid(xs, ys, bs, centres, radii)
        scalar = np.array([line_of_sight(float(x), float(y), bs, obstacles)
                           for x, y in zip(xs, ys)])
        assert grid.shape == xs.shape
        assert np.array_equal(grid, scalar), trial
        if obstacles:
            assert not scalar.all()  # the shadow points are NLOS: the test has teeth


def test_los_grid_2d_shape_and_absent_obstacles():
    xs, ys = np.meshgrid(np.linspace(0, 10, 7), np.linspace(0, 10, 5))
    centres = np.array([[5.0, 5.0], [np.nan, np.nan]])
    radii = np.array([0.5, 3.0])
    grid = plots.los_grid(xs, ys, (0.0, 0.0), centres, radii)
    assert grid.shape == (5, 7)
    # The NaN obstacle (absent at that step) blocks nothing; the real one blocks (10, 10).
    obstacles = [Obstacle(0, 5.0, 5.0, 0.0, 0.0, 0.5)]
    expected = np.array([[line_of_sight(float(x), float(y), (0.0, 0.0), obstacles)
                          for x, y in zip(rx, ry)] for rx, ry in zip(xs, ys)])
    assert np.array_equal(grid, expected)
    assert not grid[-1, -1]
    assert plots.los_grid(xs, ys, (0.0, 0.0), np.zeros((0, 2)), np.zeros(0)).all()


def test_expected_cnr_matches_channel_model():
    ch = ChannelSettings()
    rng = np.random.default_rng(3)
    xs, ys = rng.uniform(-0.05, 10, 300), rng.uniform(-0.05, 10, 300)
    xs[0], ys[0] = 0.0, 0.0                       # clamped distance
    los = rng.random(300) < 0.5
    got = plots.expected_cnr_dB(xs, ys, los, (0.0, 0.0), ch)
    want = [cnr_dB(path_gain_dB(math.hypot(x, y), bool(l), ch), 0.0, ch)
            for x, y, l in zip(xs, ys, los)]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    # docs/model.md sanity values (no fading): d = 5 m LOS 67.5 dB, NLOS 19.7 dB.
    np.testing.assert_allclose(plots.expected_cnr_dB(np.array([3.0, 3.0]), np.array([4.0, 4.0]),
                                                     np.array([True, False]), (0.0, 0.0), ch),
                               [67.53, 19.74], atol=0.01)


def test_snapshot_times():
    class R:
        def __init__(self, d):
            self.duration_s = d
    assert plots.snapshot_times([R(8.0), R(8.0)]) == [2.0, 4.0, 6.0, 8.0]
    # One run stuck until the time limit: three columns over the typical run, one at its end.
    times = plots.snapshot_times([R(12.0), R(12.0), R(40.0)])
    assert times == pytest.approx([4.0, 8.0, 12.0, 40.0])


# ----------------------------------------------------------------------------- real traces

@pytest.fixture(scope="module")
def traces(tmp_path_factory):
    """Short real runs of Scenario 1: two methods at psi = 500, and proposed at psi = 100."""
    root = tmp_path_factory.mktemp("plots")
    text = SCENARIO1.read_text()
    runs = {"compare/proposed": [("planner.method", "proposed")],
            "compare/motion": [("planner.method", "motion_baseline")],
            "psi100": [("planner.method", "proposed"), ("buffer.psi_Mbps", 100.0)]}
    from tests.conftest import _children_of
    before = set(_children_of(os.getpid()))
    for name, overrides in runs.items():
        scenario, _ = load_scenario(SCENARIO1, [("max_duration_s", 2.0), *overrides])
        Lockstep(scenario, text, root / name).run()
    left = set(_children_of(os.getpid())) - before
    assert not left, f"processes left behind: {left}"
    return root


def _check_png(path: Path, width: tuple[int, int], height: tuple[int, int]):
    assert path.is_file() and path.stat().st_size > 20_000, path
    image = mpimg.imread(path)
    h, w = image.shape[:2]
    assert width[0] <= w <= width[1] and height[0] <= h <= height[1], (path.name, w, h)
    # Not a blank canvas: a map, lines, text.
    assert image[..., :3].std() > 0.05


def test_plot_compare_directory(traces, tmp_path):
    compare = tmp_path / "compare"
    shutil.copytree(traces / "compare", compare)
    written = plots.plot_directory(compare)
    names = sorted(f.name for f in written)
    assert names == ["fig2_snapshots_scenario1_seed1.png", "fig3_timeseries_scenario1_seed1.png",
                     "fig5_energy_vs_time_scenario1.png", "fig7_energy_breakdown_scenario1.png"]
    assert all(path.parent == compare / "figures" for path in written)
    by_name = {f.name: f for f in written}
    _check_png(by_name["fig5_energy_vs_time_scenario1.png"], (700, 1100), (500, 800))
    # Its points are the runs' summaries, recomputed from the traces alone.
    for run_dir in ("proposed", "motion"):
        run = plots.load_run(compare / run_dir / "trace.mcap")
        recorded = json.loads((compare / run_dir / "summary.json").read_text())
        assert run.summary["total_energy_J"] == recorded["total_energy_J"]
        assert run.summary["duration_s"] == recorded["duration_s"]
    # Fig. 2: two rows (methods) x four columns; Fig. 3: three stacked panels.
    _check_png(by_name["fig2_snapshots_scenario1_seed1.png"], (1200, 2200), (700, 1300))
    _check_png(by_name["fig3_timeseries_scenario1_seed1.png"], (1100, 1800), (800, 1400))
    # Plotting again replaces the files and does not read the figures directory.
    assert sorted(f.name for f in plots.plot_directory(compare)) == names


def test_plot_single_run_directory(traces, tmp_path):
    single = tmp_path / "one"
    shutil.copytree(traces / "compare" / "proposed", single)
    written = plots.plot_directory(single)
    assert sorted(f.name for f in written) == ["fig2_snapshots_scenario1_seed1.png",
                                               "fig3_timeseries_scenario1_seed1.png"]
    _check_png(written[0], (1200, 2200), (350, 900))   # one row of snapshots


def test_plot_psi_sweep_at_any_depth(traces):
    # The root holds the comparison (one level down) and the psi = 100 run: three runs,
    # proposed at two psi values -> the Fig. 4 style figure appears too.
    written = plots.plot_directory(traces)
    names = sorted(f.name for f in written)
    assert names == ["fig2_snapshots_scenario1_seed1.png", "fig3_timeseries_scenario1_seed1.png",
                     "fig4_psi_scenario1_proposed_seed1.png", "fig5_energy_vs_time_scenario1.png",
                     "fig7_energy_breakdown_scenario1.png"]
    by_name = {f.name: f for f in written}
    _check_png(by_name["fig2_snapshots_scenario1_seed1.png"], (1200, 2200), (1000, 1800))
    _check_png(by_name["fig4_psi_scenario1_proposed_seed1.png"], (1200, 2200), (400, 900))


def test_runs_share_one_obstacle_history_and_labels(traces):
    runs = [plots.load_run(t) for t in plots.find_traces(traces)]
    (group,) = plots.group_runs(runs)
    assert (group.name, group.seed) == ("scenario1", 1)
    assert group.shared_world          # common random numbers: the same obstacles for all
    labels = [r.label for r in group.runs]
    assert labels == ["proposed, ψ = 100 Mbps", "proposed, ψ = 500 Mbps",
                      "motion baseline, ψ = 500 Mbps"]
    assert len({r.colour for r in group.runs}) == 3
    method, sweep = plots.sweep_runs(group)
    assert method == "proposed" and [r.psi_Mbps for r in sweep] == [100.0, 500.0]


def test_map_agrees_with_recorded_link(traces):
    """The map's LOS and expected CNR at the robot's position are what the channel saw."""
    trace = traces / "compare" / "motion" / "trace.mcap"
    run = plots.load_run(trace)
    run_id = read_metadata(trace)["run"]["run_id"]
    links = {m["step"]: m for key, _t, m in read_messages(trace)
             if p.topic_of(run_id, key) == p.CHANNEL_LINK}
    sc = run.scenario
    bs = sc.base_station.position
    for i, step in enumerate(run.steps):
        los = plots.los_grid(run.xy[i:i + 1, 0], run.xy[i:i + 1, 1], bs,
                             run.obstacles_xy[i], run.obstacle_radius_m)
        assert bool(los[0]) == links[step]["los"], step
        cnr = plots.expected_cnr_dB(run.xy[i:i + 1, 0], run.xy[i:i + 1, 1], los, bs, sc.channel)
        assert cnr[0] == pytest.approx(links[step]["path_gain_dB"] - sc.channel.noise_dBm,
                                       abs=1e-9)
    assert run.tx_power_W.shape == run.t_s.shape and np.isfinite(run.tx_power_W).all()


def test_lowest_seed_by_default(traces, tmp_path, no_leftover_processes):
    """Runs of two seeds: the default draws the lowest only; all_seeds draws both."""
    root = tmp_path / "seeds"
    shutil.copytree(traces / "compare" / "motion", root / "seed1")
    scenario, _ = load_scenario(SCENARIO1, [("max_duration_s", 0.5), ("seed", 2),
                                            ("planner.method", "motion_baseline")])
    Lockstep(scenario, SCENARIO1.read_text(), root / "seed2").run()
    assert sorted(f.name for f in plots.plot_directory(root)) == [
        "fig2_snapshots_scenario1_seed1.png", "fig3_timeseries_scenario1_seed1.png"]
    assert sorted(f.name for f in plots.plot_directory(root, all_seeds=True)) == [
        "fig2_snapshots_scenario1_seed1.png", "fig2_snapshots_scenario1_seed2.png",
        "fig3_timeseries_scenario1_seed1.png", "fig3_timeseries_scenario1_seed2.png"]


def test_no_trace_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no trace.mcap"):
        plots.plot_directory(tmp_path)


def test_offline_optimums_targets_do_not_label_a_run():
    class Run:
        def __init__(self, method, targets):
            self.method, self.psi_Mbps, self.directory = method, 500.0, Path(method)
            self.resolved = {"planner": {"method": method, "offline_arrival_s": targets[0],
                                         "offline_final_buffer_Mb": targets[1]},
                             "channel": {"power_policy": "report"}}
    runs = [Run("proposed", (0.0, 1e9)), Run("offline_optimum", (11.9, 182.0))]
    plots.label_runs(runs)
    assert [r.label for r in runs] == ["proposed", "clairvoyant reference"]


def test_energy_breakdown_stacks_the_runs_means_with_their_intervals(traces, tmp_path):
    """fig7: the bars drawn are the runs' own mean motion and communication energies, the
    interval is the Student-t one of the totals, and both policies get a panel."""
    runs = [plots.load_run(t) for t in plots.find_traces(traces / "compare")]
    # A second seed of each method under 'clip', made up from the first by scaling, so the
    # interval is defined: what is checked is the arithmetic and the drawing.
    import copy
    extra = []
    for run in runs:
        for scale in (0.9, 1.1):
            other = copy.copy(run)
            other.summary = {**run.summary, **{k: run.summary[k] * scale for k in
                                               ("motion_energy_J", "comm_energy_J", "total_energy_J")}}
            other.scenario = _with_policy(run.scenario, "clip")
            extra.append(other)
    breakdown = plots.energy_breakdown(runs + extra)
    assert set(breakdown) == {"report", "clip"}
    for method, row in breakdown["report"].items():
        mine = [r.summary for r in runs if r.method == method]
        assert row["n"] == len(mine) == 1 and math.isnan(row["ci_low"])
        assert row["motion_J"] == pytest.approx(mine[0]["motion_energy_J"])
        assert row["comm_J"] == pytest.approx(mine[0]["comm_energy_J"])
    for method, row in breakdown["clip"].items():
        base = next(r.summary for r in runs if r.method == method)
        assert row["n"] == 2 and row["total_J"] == pytest.approx(base["total_energy_J"])
        half = 12.706204736 * (0.1 * base["total_energy_J"] * math.sqrt(2)) / math.sqrt(2)
        assert (row["ci_low"], row["ci_high"]) == pytest.approx(
            (base["total_energy_J"] - half, base["total_energy_J"] + half), rel=1e-6)
    fig, axes = plt.subplots(1, 2)
    drawn = plots.draw_energy_breakdown(axes, breakdown)
    for policy, bars in drawn.items():
        for method, lower, upper in bars:
            row = breakdown[policy][method]
            assert lower.get_height() == pytest.approx(row["motion_J"])
            assert upper.get_y() == pytest.approx(row["motion_J"])
            assert upper.get_height() == pytest.approx(row["comm_J"])
        assert [t.get_text() for t in axes[list(drawn).index(policy)].get_xticklabels()] == \
            [plots.METHOD_NAMES.get(m, m) for m, _, _ in bars]
    plt.close(fig)
    path = plots.figure_energy_breakdown("short", runs + extra, tmp_path)
    assert path.name == "fig7_energy_breakdown_short.png" and path.stat().st_size > 20_000


def _with_policy(scenario, policy):
    from services.settings import Scenario
    d = scenario.to_dict()
    d["channel"]["power_policy"] = policy
    return Scenario.from_dict(d)


def test_fig3_has_a_rate_panel_and_shades_each_runs_nlos_spans(traces):
    """Fig. 3's content, not only its file: four panels; the rate panel draws each run's
    commanded and sent rate and R^P_max as recorded; every NLOS stretch of every run is
    shaded on every panel."""
    import dataclasses
    runs = [plots.load_run(t) for t in plots.find_traces(traces / "compare")]
    # The 2 s runs stay in LOS: give the first a known LOS pattern (two NLOS stretches, the
    # second running to the end) to check the spans and their shading.
    k = len(runs[0].los)
    pattern = np.ones(k)
    pattern[3:6] = 0.0
    pattern[k - 4:] = 0.0
    runs[0] = dataclasses.replace(runs[0], los=pattern)
    dt = runs[0].scenario.dt_s
    spans = [t for span in plots.nlos_spans(runs[0]) for t in span]
    assert spans == pytest.approx([3 * dt, 6 * dt, (k - 4) * dt, runs[0].t_s[-1] + dt])
    plots.label_runs(runs)
    group = plots.group_runs(runs)[0]
    fig = plots.draw_timeseries(group)
    axes = fig.axes[:4]
    assert [ax.get_ylabel() for ax in axes] == ["transmit power (W, log scale)", "rate (Mbps)",
                                                "buffer length (Mb)", "LOS status"]
    ax_r = axes[1]
    for run in group.runs:
        lines = {line.get_gid(): line for line in ax_r.get_lines() if line.get_gid()}
        for kind, values in (("sent", run.rate_sent_Mbps), ("cmd", run.rate_cmd_Mbps),
                             ("rmax", run.rate_max_power_Mbps)):
            line = lines[f"{kind}:{run.label}"]
            np.testing.assert_allclose(line.get_xdata(), run.t_s)
            np.testing.assert_allclose(line.get_ydata(), values)
        spans = plots.nlos_spans(run)
        assert spans == [(t0, t1) for t0, t1 in spans if t1 > t0]
        nlos_steps = int(np.sum(run.los == 0.0))
        assert sum(round((t1 - t0) / run.scenario.dt_s) for t0, t1 in spans) == nlos_steps
        for ax in axes:
            shaded = [patch for patch in ax.patches if patch.get_gid() == f"nlos:{run.label}"]
            assert len(shaded) == len(spans)
    plt.close(fig)


def test_fig2_merges_coinciding_paths_shows_the_base_station_and_marks_nlos_sending(traces):
    import dataclasses
    runs = [plots.load_run(t) for t in plots.find_traces(traces / "compare")]
    proposed = next(r for r in runs if r.method == "proposed")
    # The same path under 'clip' (as the two policies often drive), and NLOS sending at
    # steps 4 and 5 of the 'report' run.
    clip = dataclasses.replace(proposed, scenario=_with_policy(proposed.scenario, "clip"))
    los = np.ones(len(proposed.los))
    los[4:7] = 0.0
    sent = np.nan_to_num(proposed.rate_sent_Mbps).copy()
    sent[6] = 0.0
    report = dataclasses.replace(proposed, los=los, rate_sent_Mbps=sent)
    others = [r for r in runs if r.method != "proposed"]
    group_runs = [report, clip, *others]
    plots.label_runs(group_runs)
    rows = plots.distinct_rows(group_runs)
    assert len(rows) == 1 + len(others)
    assert rows[0][0] is report and "same path" in rows[0][1] and clip.label in rows[0][1]
    assert list(plots.nlos_sending(report)) == [4, 5]
    group = plots.group_runs(group_runs)[0]
    fig = plots.draw_snapshots(group, times_s=[report.t_s[-1]])
    axes = [ax for ax in fig.axes if ax.get_title().startswith("t = ")]
    assert len(axes) == len(rows)
    bx, by = group.scenario.base_station.position
    for ax in axes:
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert x0 < bx < x1 and y0 < by < y1   # strictly inside: the marker is whole
    marks = [line for line in axes[0].get_lines() if line.get_gid() == f"nlos_tx:{report.label}"]
    assert len(marks) == 1
    np.testing.assert_allclose(np.column_stack(marks[0].get_data()), report.xy[[4, 5]])
    assert rows[0][1].split(" (")[0].split(" = ")[0] in axes[0].get_ylabel().replace("\n", " ")
    plt.close(fig)


def test_fig3_keeps_the_fast_runs_wide_beside_a_slow_one(traces):
    """A run three times as long as the others must not squeeze them: the fastest run's end
    sits at 1 - TAIL_SHARE of the width, and the axis still reads in seconds."""
    import dataclasses
    runs = [plots.load_run(t) for t in plots.find_traces(traces / "compare")]
    slow = runs[1]
    k = len(slow.t_s)
    stretch = lambda a: np.concatenate([a, np.repeat(a[-1:], 2 * k)])  # noqa: E731
    dt = slow.scenario.dt_s
    runs[1] = dataclasses.replace(
        slow, t_s=np.concatenate([slow.t_s, slow.t_s[-1] + dt * np.arange(1, 2 * k + 1)]),
        **{name: stretch(getattr(slow, name)) for name in
           ("buffer_Mb", "lost_Mb", "los", "tx_power_W", "rate_cmd_Mbps", "rate_sent_Mbps",
            "rate_max_power_Mbps")},
        xy=np.concatenate([slow.xy, np.repeat(slow.xy[-1:], 2 * k, axis=0)]))
    plots.label_runs(runs)
    group = plots.group_runs(runs)[0]
    fast_end = min(r.duration_s for r in group.runs)
    assert plots.time_axis_knee(group.runs) == pytest.approx(fast_end)
    fig = plots.draw_timeseries(group)
    ax = fig.axes[3]
    fig.canvas.draw()
    x_axes = ax.transAxes.inverted().transform(ax.transData.transform((fast_end, 0.0)))[0]
    assert x_axes == pytest.approx(1.0 - plots.TAIL_SHARE, abs=0.01)
    assert ax.get_xlim() == pytest.approx((0.0, max(r.duration_s for r in group.runs) * 1.01 + dt))
    assert "compressed after" in ax.get_xlabel()
    plt.close(fig)
    # Runs of similar length keep a linear axis.
    assert plots.time_axis_knee([r for r in group.runs if r is not runs[1]] or group.runs[:1]) is None


def test_fig3_of_a_compare_is_one_figure_per_power_policy(traces, tmp_path):
    """Runs of both power policies (a compare) get one Fig. 3 each: twelve runs on one time
    axis were unreadable. Each figure holds its policy's runs, and the group keeps its own
    labels for the other figures."""
    import dataclasses
    runs = [plots.load_run(t) for t in plots.find_traces(traces / "compare")]
    clipped = [dataclasses.replace(r, directory=r.directory.with_name(r.directory.name + "-clip"),
                                   scenario=r.scenario.replace(channel=dataclasses.replace(
                                       r.scenario.channel, power_policy="clip")))
               for r in runs]
    group = plots.group_runs(runs + clipped)[0]
    labels_before = [r.label for r in group.runs]
    written = plots.figure_timeseries(group, tmp_path)
    assert [p.name for p in written] == ["fig3_timeseries_scenario1_seed1_clip.png",
                                         "fig3_timeseries_scenario1_seed1_report.png"]
    assert [r.label for r in group.runs] == labels_before
    for policy in ("clip", "report"):
        part = plots.Group(group.name, group.seed, [
            dataclasses.replace(r) for r in group.runs if r.scenario.channel.power_policy == policy])
        fig = plots.draw_timeseries(part)
        legend = [t.get_text() for t in fig.axes[1].get_legend().get_texts()]
        # One entry per run (its sent rate) and the two line styles, whatever the run count.
        assert len(legend) == len(runs) + 2 and all("power_policy" not in t for t in legend)
        assert f"'{policy}' policy" in fig.axes[0].get_title()
        plt.close(fig)
