"""Figures of recorded runs, from their MCAP traces alone (the paper's Figs. 2, 3 and 4).

    plot_directory(DIR) -> [PNG paths]          (or: python -m experiments.plots DIR)

``DIR`` is one run directory or any directory holding run directories at any depth (a
comparison of methods, a psi sweep, several seeds). Every ``trace.mcap`` below it is read
(settings from its ``scenario`` metadata, the rest from its messages), the runs are grouped
by scenario name and seed, and the figures go to ``DIR/figures/``:

``fig2_snapshots_<scenario>_seed<S>.png`` (paper Fig. 2)
    One row per run variant (method, and psi or other settings where the runs differ;
    variants of one method whose paths coincide, e.g. the two power policies, share a row),
    one column per snapshot time. Each panel: the expected CNR of the workspace at that
    time as the channel model sees it (path loss only, no fading; LOS/NLOS from the true
    obstacle positions at that time against the base station), the obstacles (red discs of
    ``radius_m``), their safety discs (black circles of ``safety.r_safe_m``), their paths so
    far (red dashed), the base station, start (white dot), goal (black dot), the straight
    reference path (black dashed) and the robot's trajectory so far, with a red cross where
    it sent data in NLOS. The view always includes the base station.
``fig3_timeseries_<scenario>_seed<S>.png`` (paper Fig. 3)
    Transmit power (log scale, P_max drawn; zero power drawn at a floor, said in the
    legend), rate (commanded, sent, R^P_max), buffer length (0 and L_max drawn) and LOS
    status over time, all variants on one time axis; each variant's NLOS stretches shaded
    in its colour on every panel. Runs of both power policies (a compare): one figure per
    policy, ``..._seed<S>_report.png`` and ``..._seed<S>_clip.png``.
``fig4_psi_<scenario>_<method>_seed<S>.png`` (paper Fig. 4), only when the runs of one
    method differ in ``buffer.psi_Mbps``: that method's trajectories for every psi on the
    same snapshot panels, over the CNR map of each snapshot time, legend by psi.
``fig5_energy_vs_time_<scenario>.png``, ``fig7_energy_breakdown_<scenario>.png``, when a
    scenario has runs of two or more methods: energy against time to goal per run, and
    per method the mean motion and communication energy stacked, with the 95 % interval
    of the total, one panel per power policy. ``fig6``: a sweep's paired reductions.
``fig8_retreat_<scenario>.png``, from a ``cosim retreat`` result (``retreat.json``): the
    robot's bearing from the base station beside every person's shadow (lowest seed) with
    the reverse segments marked, and, over all seeds, what not reversing would have cost
    the method at each reverse onset (see draw_retreat).

By default only the lowest seed of each scenario is drawn (``all_seeds=True``: every seed).
Snapshot times default to evenly spaced times over the runs' durations (``times_s`` to
choose them).

The obstacles' motion does not depend on the robot and their noise is drawn from streams
keyed by the seed (common random numbers), so all runs of a scenario and seed share one
obstacle history; the figures check this and, if it does not hold (e.g. runs whose
obstacle settings differ), draw every run with its own obstacles and say so.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import matplotlib

matplotlib.use("Agg")  # no display: figures are files

import matplotlib.colors  # noqa: E402
import matplotlib.image  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patheffects  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from experiments import reductions  # noqa: E402
from orchestrator import metrics  # noqa: E402
from orchestrator.recorder import read_messages, read_metadata  # noqa: E402
from services import methods as planner_methods  # noqa: E402
from services import protocol as p  # noqa: E402
from services.channel import physics  # noqa: E402
from services.settings import ChannelSettings, Scenario  # noqa: E402

# Labels and colours of every method, plugins' included (services/methods.py: the built-ins'
# colours are distinct on the viridis map, dark purple .. yellow, and in the line plots).
METHOD_NAMES = planner_methods.LABELS
METHOD_COLOURS = planner_methods.COLOURS
VARIANT_COLOURS = ("#ff7f0e", "#00e5ff", "#ff4fd8", "#a0ff40", "#ffffff", "#ffd700",
                   "#c8a2ff", "#ff9e9e")
LINESTYLES = ("-", (0, (5, 2)), (0, (5, 2, 1, 2)), (0, (1.5, 1.5)))
GRID_N = 150
DPI = 110
CNR_CMAP = "viridis"


# ----------------------------------------------------------------------------- the channel map

# The LOS test and the expected CNR over grids of points (services/channel/physics.py).
los_grid = physics.los_grid


def expected_cnr_dB(xs: np.ndarray, ys: np.ndarray, los: np.ndarray,
                    bs: tuple[float, float], ch: ChannelSettings) -> np.ndarray:
    """Expected CNR (path loss, no fading), vectorised ``cnr_dB(path_gain_dB(d, los), 0)``."""
    d = np.hypot(np.asarray(xs) - bs[0], np.asarray(ys) - bs[1])
    return physics.path_gain_dB_array(d, los, ch) - ch.noise_dBm


def cnr_map(scenario: Scenario, obstacles_xy: np.ndarray, radii: np.ndarray,
            n: int = GRID_N) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """(n x n expected CNR on the workspace's cell centres, imshow extent)."""
    x0, x1, y0, y1 = scenario.workspace
    xs = x0 + (np.arange(n) + 0.5) * (x1 - x0) / n
    ys = y0 + (np.arange(n) + 0.5) * (y1 - y0) / n
    gx, gy = np.meshgrid(xs, ys)                          # row = y, column = x
    bs = scenario.base_station.position
    los = los_grid(gx, gy, bs, obstacles_xy, radii)
    return expected_cnr_dB(gx, gy, los, bs, scenario.channel), (x0, x1, y0, y1)


# ----------------------------------------------------------------------------- reading traces

@dataclass
class RunTrace:
    """One recorded run, as arrays over its world/state steps."""
    directory: Path
    run_id: str
    scenario: Scenario
    resolved: dict
    steps: np.ndarray
    t_s: np.ndarray
    xy: np.ndarray                 # (K, 2) robot position
    buffer_Mb: np.ndarray
    lost_Mb: np.ndarray            # cumulative
    obstacle_ids: list[int]
    obstacles_xy: np.ndarray       # (K, M, 2), NaN where an obstacle is absent
    obstacle_radius_m: np.ndarray  # (M,)
    los: np.ndarray                # (K,) 1.0 / 0.0, NaN where channel/link is missing
    tx_power_W: np.ndarray         # (K,) NaN where channel/tx is missing
    rate_cmd_Mbps: np.ndarray      # (K,) channel/tx, NaN where missing
    rate_sent_Mbps: np.ndarray
    rate_max_power_Mbps: np.ndarray
    summary: dict                  # orchestrator/metrics.py's summary, from the trace
    label: str = ""
    colour: str = "#ffffff"
    linestyle: str = "-"

    @property
    def method(self) -> str:
        return self.scenario.planner.method

    @property
    def psi_Mbps(self) -> float:
        return self.scenario.buffer.psi_Mbps

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def reached_goal(self) -> bool:
        gx, gy = self.scenario.robot.goal
        x, y = self.xy[-1]
        return math.hypot(x - gx, y - gy) <= self.scenario.robot.goal_tolerance_m

    def index_at(self, t_s: float) -> int:
        """The last step at or before t_s (the final one if the run ended earlier)."""
        return max(0, int(np.searchsorted(self.t_s, t_s + 1e-9, side="right")) - 1)

    def outcome(self) -> str:
        text = (f"goal at {self.duration_s:.1f} s" if self.reached_goal
                else f"goal not reached by {self.duration_s:.1f} s")
        if self.lost_Mb[-1] > 0.0:
            text += f", lost {self.lost_Mb[-1]:.3g} Mb"
        return text


def find_traces(directory: Path) -> list[Path]:
    """The traces below ``directory``, but those of a compare's energy-time fronts
    (DIR/pareto/: drawn from pareto.csv, fig9) and of its figures."""
    directory = Path(directory)
    skip = (directory / "figures", directory / "pareto")
    return sorted(path for path in directory.rglob("trace.mcap")
                  if not any(s in path.parents for s in skip))


def load_run(trace: Path) -> RunTrace:
    trace = Path(trace)
    meta = read_metadata(trace)
    run_id = meta["run"]["run_id"]
    resolved = json.loads(meta["scenario"]["resolved_json"])
    scenario = Scenario.from_dict(resolved)
    states: dict[int, dict] = {}
    links: dict[int, dict] = {}
    txs: dict[int, dict] = {}
    wanted = {p.WORLD_STATE: states, p.CHANNEL_LINK: links, p.CHANNEL_TX: txs}
    messages = []
    for key, _log_time, msg in read_messages(trace):
        topic = p.topic_of(run_id, key)
        messages.append((topic, msg))
        table = wanted.get(topic)
        if table is not None:
            table[msg["step"]] = msg
    if not states:
        raise ValueError(f"{trace}: no {p.WORLD_STATE} message")
    steps = np.array(sorted(states))
    ordered = [states[k] for k in steps]
    ids = sorted({o["id"] for s in ordered for o in s["obstacles"]})
    column = {oid: j for j, oid in enumerate(ids)}
    obstacles = np.full((len(steps), len(ids), 2), np.nan)
    radius = np.zeros(len(ids))
    for i, s in enumerate(ordered):
        for o in s["obstacles"]:
            j = column[o["id"]]
            obstacles[i, j] = (o["x_m"], o["y_m"])
            radius[j] = o["radius_m"]
    nan = float("nan")
    return RunTrace(
        directory=trace.parent, run_id=run_id, scenario=scenario, resolved=resolved,
        steps=steps, t_s=np.array([s["t_s"] for s in ordered]),
        xy=np.array([(s["robot"]["x_m"], s["robot"]["y_m"]) for s in ordered]),
        buffer_Mb=np.array([s["buffer_Mb"] for s in ordered]),
        lost_Mb=np.array([s["lost_Mb"] for s in ordered]),
        obstacle_ids=ids, obstacles_xy=obstacles, obstacle_radius_m=radius,
        los=np.array([float(links[k]["los"]) if k in links else nan for k in steps]),
        tx_power_W=np.array([txs[k]["tx_power_W"] if k in txs else nan for k in steps]),
        rate_cmd_Mbps=np.array([txs[k]["rate_cmd_Mbps"] if k in txs else nan for k in steps]),
        rate_sent_Mbps=np.array([txs[k]["rate_sent_Mbps"] if k in txs else nan for k in steps]),
        rate_max_power_Mbps=np.array([txs[k]["rate_max_power_Mbps"] if k in txs else nan for k in steps]),
        summary=metrics.summarize(scenario, messages))


def _flatten(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        out = {}
        for i, v in enumerate(value):
            out.update(_flatten(v, f"{prefix}{i}."))
        return out
    return {prefix[:-1]: json.dumps(value)}


def _fmt_number(value: float) -> str:
    return f"{value:g}"


def label_runs(runs: list[RunTrace]) -> None:
    """Order the runs of one group and give each a label, colour and line style.

    The label names the method, psi where it varies in the group, and any other setting
    that differs; runs that still look alike get their directory name.
    """
    runs.sort(key=lambda r: (planner_methods.rank(r.method),
                             r.psi_Mbps, str(r.directory)))
    flat = [_flatten(r.resolved) for r in runs]
    keys = sorted(set().union(*flat))
    # offline_optimum's targets follow from the proposed run: not a setting of their own.
    ignore = {"name", "seed", "planner.method", "buffer.psi_Mbps", "planner.offline_arrival_s",
              "planner.offline_final_buffer_Mb"}
    differing = [k for k in keys if k not in ignore
                 and len({f.get(k, "(unset)") for f in flat}) > 1]
    psi_varies = len({r.psi_Mbps for r in runs}) > 1
    labels = []
    for r, f in zip(runs, flat):
        parts = [METHOD_NAMES.get(r.method, r.method)]
        if psi_varies:
            parts.append(f"ψ = {_fmt_number(r.psi_Mbps)} Mbps")
        # At most three other settings, so a label stays one line.
        extra = [f"{k}={f.get(k, '(unset)')}" for k in differing]
        parts.extend(extra[:3] + (["..."] if len(extra) > 3 else []))
        labels.append(", ".join(parts))
    counts: dict[str, int] = {}
    for text in labels:
        counts[text] = counts.get(text, 0) + 1
    for r, text in zip(runs, labels):
        r.label = text if counts[text] == 1 else f"{text} [{r.directory.name}]"
    # One colour per method when each method appears once (the same colours in every
    # figure), else one colour per variant; the line style (Fig. 3) tells runs apart too.
    methods = [r.method for r in runs]
    per_method = len(set(methods)) == len(methods) and all(m in METHOD_COLOURS for m in methods)
    for k, r in enumerate(runs):
        r.colour = METHOD_COLOURS[r.method] if per_method else VARIANT_COLOURS[k % len(VARIANT_COLOURS)]
        r.linestyle = LINESTYLES[k % len(LINESTYLES)]


@dataclass
class Group:
    """The runs of one scenario and seed, and the obstacle history they share."""
    name: str
    seed: int
    runs: list[RunTrace]
    world: RunTrace = field(init=False)       # the longest run: the obstacle history
    shared_world: bool = field(init=False)    # every run saw the same obstacles

    def __post_init__(self):
        label_runs(self.runs)
        self.world = max(self.runs, key=lambda r: len(r.steps))
        self.shared_world = all(_same_world(self.world, r) for r in self.runs)

    @property
    def scenario(self) -> Scenario:
        return self.world.scenario

    def obstacles_at(self, run: RunTrace, t_s: float) -> tuple[np.ndarray, np.ndarray, int]:
        """(obstacle history up to t (i+1, M, 2), radii, i) for drawing ``run`` at t."""
        source = self.world if self.shared_world else run
        i = source.index_at(t_s)
        return source.obstacles_xy[:i + 1], source.obstacle_radius_m, i


def _map_channel(scenario: Scenario) -> ChannelSettings:
    """The channel settings the CNR map depends on (not the power policy)."""
    return dataclasses.replace(scenario.channel, power_policy="report")


def _same_world(a: RunTrace, b: RunTrace) -> bool:
    if (a.obstacle_ids != b.obstacle_ids
            or a.scenario.base_station.position != b.scenario.base_station.position
            or a.scenario.workspace != b.scenario.workspace
            or _map_channel(a.scenario) != _map_channel(b.scenario)
            or not np.allclose(a.obstacle_radius_m, b.obstacle_radius_m)):
        return False
    n = min(len(a.steps), len(b.steps))
    return bool(np.array_equal(a.steps[:n], b.steps[:n])
                and np.allclose(a.obstacles_xy[:n], b.obstacles_xy[:n], atol=1e-9,
                                equal_nan=True))


def group_runs(runs: Iterable[RunTrace]) -> list[Group]:
    by_key: dict[tuple[str, int], list[RunTrace]] = {}
    for r in runs:
        by_key.setdefault((r.scenario.name, r.scenario.seed), []).append(r)
    return [Group(name, seed, rs) for (name, seed), rs in sorted(by_key.items())]


# ----------------------------------------------------------------------------- drawing helpers

def snapshot_times(runs: Sequence[RunTrace], count: int = 4) -> list[float]:
    """``count`` times spread over the runs (the paper's successive snapshots).

    Evenly spaced up to the longest run, unless the longest run is much longer than the
    typical one (a run stuck until the time limit): then the first ``count - 1`` spread
    over the median duration and the last one is the end of the longest run, so that the
    typical runs are not all finished by the second column.
    """
    ends = np.array([r.duration_s for r in runs])
    longest, typical = float(ends.max()), float(np.median(ends))
    if longest <= 0.0:
        return [0.0]
    if count > 1 and longest > 1.25 * typical and typical > 0.0:
        return [typical * (i + 1) / (count - 1) for i in range(count - 1)] + [longest]
    return [longest * (i + 1) / count for i in range(count)]


def _round_time(t: float, dt: float) -> float:
    return round(round(t / dt) * dt, 6)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "run"


def _draw_map(ax, image: np.ndarray, extent, norm) -> matplotlib.image.AxesImage:
    return ax.imshow(image, origin="lower", extent=extent, cmap=CNR_CMAP, norm=norm,
                     interpolation="nearest", aspect="equal")


def _draw_scene(ax, scenario: Scenario, history: np.ndarray, radii: np.ndarray) -> None:
    """Everything but the robot: obstacles, safety discs, their paths, BS, start, goal, ref."""
    x0, x1, y0, y1 = scenario.workspace
    sx, sy = scenario.robot.start[:2]
    gx, gy = scenario.robot.goal
    ax.plot([sx, gx], [sy, gy], color="black", linestyle="--", linewidth=1.2, zorder=3)
    now = history[-1]
    if history.shape[1]:
        for j in range(history.shape[1]):
            ax.plot(history[:, j, 0], history[:, j, 1], color="red", linestyle="--",
                    linewidth=1.1, zorder=4)
        present = ~np.isnan(now[:, 0])
        ax.add_collection(PatchCollection(
            [Circle(tuple(c), r) for c, r in zip(now[present], radii[present])],
            facecolor="red", edgecolor="darkred", linewidth=0.8, zorder=5))
        r_safe = scenario.safety.r_safe_m
        ax.add_collection(PatchCollection(
            [Circle(tuple(c), r_safe) for c in now[present]],
            facecolor="none", edgecolor="black", linewidth=1.2, zorder=5))
    bx, by = scenario.base_station.position
    ax.plot([bx], [by], marker="^", markersize=11, color="white", markeredgecolor="black",
            markeredgewidth=1.2, linestyle="none", zorder=8, clip_on=False)
    ax.plot([sx], [sy], marker="o", markersize=8, color="white", markeredgecolor="black",
            linestyle="none", zorder=7)
    ax.plot([gx], [gy], marker="o", markersize=8, color="black", markeredgecolor="white",
            linestyle="none", zorder=7)
    # The base station may sit on the workspace's edge or outside it: keep it in view.
    margin = 0.04 * max(x1 - x0, y1 - y0)
    ax.set_xlim(min(x0, bx - margin), max(x1, bx + margin))
    ax.set_ylim(min(y0, by - margin), max(y1, by + margin))
    ax.set_aspect("equal")


def _outline(width: float) -> list:
    return [patheffects.withStroke(linewidth=width + 1.0, foreground="black")]


def nlos_sending(run: RunTrace) -> np.ndarray:
    """Step indices at which the run sent data without line of sight."""
    return np.flatnonzero((run.los == 0.0) & (np.nan_to_num(run.rate_sent_Mbps) > 0.0))


def _draw_robot(ax, run: RunTrace, i: int, width: float = 2.2, zorder: float = 6) -> None:
    ax.plot(run.xy[:i + 1, 0], run.xy[:i + 1, 1], color=run.colour, linewidth=width,
            zorder=zorder, path_effects=_outline(width), solid_capstyle="round")
    sending = nlos_sending(run)
    sending = sending[sending <= i]
    if sending.size:   # where it transmitted in NLOS, up to now
        ax.plot(run.xy[sending, 0], run.xy[sending, 1], marker="x", markersize=6, color="red",
                markeredgewidth=1.6, linestyle="none", zorder=zorder + 0.4, gid=f"nlos_tx:{run.label}")
    ax.plot([run.xy[i, 0]], [run.xy[i, 1]], marker="o", markersize=6.5, color=run.colour,
            markeredgecolor="black", linestyle="none", zorder=zorder + 0.5)


def distinct_rows(runs: Sequence[RunTrace]) -> list[tuple[RunTrace, str]]:
    """The runs of Fig. 2, one row per distinct path: runs of the same method whose paths
    coincide (the 'clip' and 'report' power policies often drive the same path) share a
    row, labelled with both."""
    rows: list[tuple[RunTrace, list[str]]] = []
    for run in runs:
        for first, labels in rows:
            if first.method == run.method and first.xy.shape == run.xy.shape \
                    and np.allclose(first.xy, run.xy, atol=1e-9):
                labels.append(run.label)
                break
        else:
            rows.append((run, [run.label]))
    return [(first, " = ".join(labels) + (" (same path)" if len(labels) > 1 else ""))
            for first, labels in rows]


def _scene_legend_handles(scenario: Scenario) -> list:
    return [
        Line2D([], [], color="black", linestyle="--", label="reference path (straight)"),
        Line2D([], [], marker="o", color="white", markeredgecolor="black", linestyle="none",
               markersize=8, label="start"),
        Line2D([], [], marker="o", color="black", linestyle="none", markersize=8,
               label="goal"),
        Line2D([], [], marker="^", color="white", markeredgecolor="black", linestyle="none",
               markersize=10, label="base station"),
        Line2D([], [], marker="o", color="red", markeredgecolor="darkred", linestyle="none",
               markersize=9, label="obstacle (blocking disc)"),
        Line2D([], [], marker="o", color="none", markeredgecolor="black", linestyle="none",
               markersize=12, label=f"safety disc r_safe = {scenario.safety.r_safe_m:g} m"),
        Line2D([], [], color="red", linestyle="--", label="obstacle path so far"),
    ]


def _cnr_norm(maps: Iterable[np.ndarray]) -> matplotlib.colors.Normalize:
    values = np.concatenate([m.ravel() for m in maps])
    return matplotlib.colors.Normalize(vmin=float(np.floor(values.min() / 10) * 10),
                                       vmax=float(np.ceil(values.max() / 10) * 10))


CNR_LABEL = "expected CNR (dB): path loss only, no fading"


def _map_note(scenario: Scenario) -> str:
    bx, by = scenario.base_station.position
    return (f"Background: expected CNR at each point as the channel model sees it at that "
            f"time (LOS/NLOS against the base station at ({bx:g}, {by:g}) from the obstacles' "
            f"positions then; noise {scenario.channel.noise_dBm:g} dBm). "
            f"Dark wedges are the obstacles' NLOS shadows.")


# ----------------------------------------------------------------------------- Fig. 2

def figure_snapshots(group: Group, out: Path, times_s: Sequence[float] | None = None) -> Path:
    fig = draw_snapshots(group, times_s)
    path = out / f"fig2_snapshots_{_slug(group.name)}_seed{group.seed}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def draw_snapshots(group: Group, times_s: Sequence[float] | None = None):
    """Fig. 2: one row per distinct path (distinct_rows), one column per snapshot time."""
    rows = distinct_rows(group.runs)
    runs = [run for run, _ in rows]
    row_labels = [label for _, label in rows]
    sc = group.scenario
    times = [_round_time(t, sc.dt_s) for t in (times_s or snapshot_times(runs))]
    cache: dict[tuple, np.ndarray] = {}
    cells = []
    for run in runs:
        row = []
        for t in times:
            history, radii, i_world = group.obstacles_at(run, t)
            key = (id(group.world) if group.shared_world else id(run), i_world)
            if key not in cache:
                cache[key] = cnr_map(run.scenario, history[-1], radii)[0]
            row.append((history, radii, cache[key], run.index_at(t)))
        cells.append(row)
    norm = _cnr_norm(cache.values())
    extent = tuple(sc.workspace)
    n_rows, n_cols = len(runs), len(times)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(3.3 * n_cols + 1.4, 3.3 * n_rows + 1.9),
                             squeeze=False, sharex=True, sharey=True, layout="constrained")
    image = None
    for r, (run, row) in enumerate(zip(runs, cells)):
        for c, (t, (history, radii, grid, i)) in enumerate(zip(times, row)):
            ax = axes[r, c]
            image = _draw_map(ax, grid, extent, norm)
            _draw_scene(ax, run.scenario, history, radii)
            _draw_robot(ax, run, i)
            title = f"t = {t:.1f} s"
            if t > run.duration_s + 1e-9:
                title += f" (run ended {run.duration_s:.1f} s)"
            ax.set_title(title, fontsize=9.5)
            if r == n_rows - 1:
                ax.set_xlabel("x (m)")
            if c == 0:   # wrapped, so that long labels do not run into the next row
                ax.set_ylabel(f"{_wrap(row_labels[r], 30)}\ny (m)", fontsize=9)
    fig.colorbar(image, ax=axes, label=CNR_LABEL, shrink=min(1.0, 0.5 + 0.15 * n_rows),
                 aspect=30)
    robots = [Line2D([], [], color=run.colour, linewidth=2.2, path_effects=_outline(2.2),
                     marker="o", markevery=[-1], markeredgecolor="black",
                     label=f"robot: {label} ({run.outcome()})") for run, label in rows]
    if any(nlos_sending(run).size for run in runs):
        robots.append(Line2D([], [], marker="x", color="red", markeredgewidth=1.6, linestyle="none",
                             label="sent data in NLOS here"))
    fig.legend(handles=robots + _scene_legend_handles(sc), loc="outside lower center",
               ncol=3, fontsize=8.5, frameon=False)
    note = "" if group.shared_world else "  [runs saw different obstacles: each row its own]"
    fig.suptitle(f"{group.name}, seed {group.seed}: trajectories at successive times "
                 f"(Fig. 2 style){note}\n{_wrap(_map_note(sc), 120)}", fontsize=10.5)
    return fig


def _wrap(text: str, width: int) -> str:
    return "\n".join(textwrap.wrap(text, width))


# ----------------------------------------------------------------------------- Fig. 3

def power_floor_W(runs: Sequence[RunTrace]) -> float:
    """A decade below the smallest positive power: only zero power sits on the floor."""
    powers = np.concatenate([r.tx_power_W[np.isfinite(r.tx_power_W)] for r in runs])
    positive = powers[powers > 0.0]
    if positive.size == 0:
        return 1e-9
    return float(10.0 ** (math.floor(math.log10(positive.min())) - 1))


def nlos_spans(run: RunTrace) -> list[tuple[float, float]]:
    """(start, end) times of each stretch of consecutive NLOS steps of a run (a step lasts
    from its time to the next step's)."""
    spans, start = [], None
    t_end = np.append(run.t_s[1:], run.t_s[-1] + run.scenario.dt_s)
    for t0, t1, los in zip(run.t_s, t_end, run.los):
        if los == 0.0 and start is None:
            start = t0
        if los != 0.0 and start is not None:
            spans.append((float(start), float(t0)))
            start = None
        last = t1
    if start is not None:
        spans.append((float(start), float(last)))
    return spans


def figure_timeseries(group: Group, out: Path) -> list[Path]:
    """Fig. 3 of the group, one figure per power policy when its runs have both (a compare:
    twelve runs on one time axis were unreadable); the file names then end in the policy."""
    policies = sorted({r.scenario.channel.power_policy for r in group.runs})
    parts = [(group, "")] if len(policies) == 1 else [
        # Copies: a Group labels and colours its runs, and the group's other figures keep theirs.
        (Group(group.name, group.seed, [dataclasses.replace(r) for r in group.runs
                                        if r.scenario.channel.power_policy == policy]), f"_{policy}")
        for policy in policies]
    written = []
    for part, suffix in parts:
        fig = draw_timeseries(part)
        path = out / f"fig3_timeseries_{_slug(group.name)}_seed{group.seed}{suffix}.png"
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
        written.append(path)
    return written


#: With runs of very different lengths, the time after the fastest run's end gets at most
#: this share of Fig. 3's width (compressed), so the fast runs keep the rest.
TAIL_SHARE = 0.35


def time_axis_knee(runs: Sequence[RunTrace]) -> float | None:
    """Where Fig. 3's time axis starts to be compressed: the fastest run's end, when the
    time after it would take more than TAIL_SHARE of a linear axis; None otherwise."""
    shortest = min(r.duration_s for r in runs)
    longest = max(r.duration_s for r in runs)
    return shortest if shortest > 0 and (longest - shortest) > TAIL_SHARE * longest else None


def draw_timeseries(group: Group):
    """Fig. 3: transmit power, rate (commanded, sent and R^P_max), buffer and LOS over time,
    every run of the group on the same time axis, each run's NLOS spans shaded in its colour
    on every panel. Returns the figure (axes: power, rate, buffer, LOS)."""
    runs = group.runs
    sc = group.scenario
    floor = power_floor_W(runs)
    fig, (ax_p, ax_r, ax_b, ax_l) = plt.subplots(
        4, 1, figsize=(13.0, 11.5), sharex=True, layout="constrained",
        gridspec_kw={"height_ratios": (1.4, 1.2, 1.2, 0.8)})
    n = len(runs)
    for run in runs:   # behind everything: where each run had no line of sight
        for t0, t1 in nlos_spans(run):
            for ax in (ax_p, ax_r, ax_b, ax_l):
                ax.axvspan(t0, t1, color=run.colour, alpha=0.12, linewidth=0, zorder=0,
                           gid=f"nlos:{run.label}")
    # Coinciding lines (the fixed-rate baselines hold the same buffer, share LOS steps):
    # earlier runs are drawn wider and below, so every run stays visible as a stripe.
    # (At most ~5 px wider in all, however many runs: wider bands hide the steps.)
    widen = min(0.9, 3.6 / max(n - 1, 1))
    widths = [1.4 + widen * (n - 1 - k) for k in range(n)]
    # LOS: 1/0 per step; runs also offset slightly.
    offsets = (np.arange(n) - (n - 1) / 2) * (0.05 if n > 1 else 0.0)
    for k, (run, width, off) in enumerate(zip(runs, widths, offsets)):
        style = dict(color=run.colour, linestyle=run.linestyle, linewidth=width, zorder=2 + k,
                     path_effects=[patheffects.withStroke(linewidth=width + 1.0,
                                                          foreground="#333333")])
        power = np.where(run.tx_power_W > floor, run.tx_power_W, floor)
        # Solid in the power panel: dashes break up a step line that changes every step.
        ax_p.step(run.t_s, power, where="post", label=f"{run.label}\n({run.outcome()})",
                  **{**style, "linestyle": "-"})
        ax_r.step(run.t_s, run.rate_sent_Mbps, where="post", label=f"{run.label}: sent",
                  **{**style, "linestyle": "-"}, gid=f"sent:{run.label}")
        # In the run's colour too, but in the legend once for all runs (styles below).
        ax_r.step(run.t_s, run.rate_cmd_Mbps, where="post", label="_commanded",
                  color=run.colour, linestyle="--", linewidth=1.2, zorder=20 + k,
                  gid=f"cmd:{run.label}")
        ax_r.step(run.t_s, run.rate_max_power_Mbps, where="post", label="_rmax",
                  color=run.colour, linestyle=":", linewidth=1.2, zorder=20 + k,
                  gid=f"rmax:{run.label}")
        ax_b.plot(run.t_s, run.buffer_Mb, label=run.label, **style)
        ax_l.step(run.t_s, run.los + off, where="post", label=run.label, **style)
    p_max = sorted({r.scenario.channel.p_max_W for r in runs})
    for value in p_max:
        ax_p.axhline(value, color="red", linestyle="--", linewidth=1.3,
                     label=f"power limit P_max = {value:g} W")
    ax_p.axhline(floor, color="grey", linestyle=":", linewidth=1.2,
                 label=f"floor {floor:.0e} W: zero power\n(not sending) is drawn here")
    ax_p.set_yscale("log")
    ax_p.set_ylabel("transmit power (W, log scale)")
    ax_p.set_title("transmit power (channel/tx: power the commanded rate needs at the realised "
                   f"CNR, '{sc.channel.power_policy}' policy)", fontsize=10)
    ax_p.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax_p.grid(True, which="major", alpha=0.3)
    top = max(float(np.nanmax(np.concatenate([r.rate_cmd_Mbps, r.rate_sent_Mbps]))) for r in runs)
    ax_r.set_ylim(0.0, max(top, 1.0) * 1.25)   # R^P_max in LOS is far above: clipped at the top
    ax_r.set_ylabel("rate (Mbps)")
    ax_r.set_title("rate (channel/tx): commanded (dashed), sent (solid), R^P_max at the realised "
                   "CNR (dotted; above the top in LOS); shaded: each run's NLOS steps", fontsize=10)
    styles = [Line2D([], [], color="#333333", linestyle="--", linewidth=1.2,
                     label="commanded (each run's colour)"),
              Line2D([], [], color="#333333", linestyle=":", linewidth=1.2,
                     label="R^P_max: the most P_max can send")]
    handles, _labels = ax_r.get_legend_handles_labels()
    ax_r.legend(handles=handles + styles, fontsize=7.5, loc="upper left",
                bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax_r.grid(True, alpha=0.3)
    for value in sorted({r.scenario.buffer.max_Mb for r in runs}):
        ax_b.axhline(value, color="red", linestyle="--", linewidth=1.3,
                     label=f"capacity L_max = {value:g} Mb")
    ax_b.axhline(0.0, color="black", linestyle="--", linewidth=1.0, label="empty (0 Mb)")
    ax_b.set_ylabel("buffer length (Mb)")
    psis = sorted({r.psi_Mbps for r in runs})
    ax_b.set_title("buffer length (world/state), incoming rate ψ = "
                   + ", ".join(_fmt_number(v) for v in psis) + " Mbps", fontsize=10)
    ax_b.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax_b.grid(True, alpha=0.3)
    ax_l.set_yticks([0, 1], ["NLOS (0)", "LOS (1)"])
    ax_l.set_ylim(-0.35, 1.35)
    ax_l.set_ylabel("LOS status")
    ax_l.set_title("LOS status (channel/link)" + ("; lines offset slightly so that they do "
                                                    "not hide each other" if n > 1 else ""),
                   fontsize=10)
    ax_l.legend(fontsize=8.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    ax_l.set_xlabel("time (s)")
    ax_l.grid(True, alpha=0.3)
    t_end = max(r.duration_s for r in runs) * 1.01 + sc.dt_s
    ax_l.set_xlim(0.0, t_end)
    knee = time_axis_knee(runs)
    if knee is not None:
        # Slow runs would squeeze the fast ones into a corner: time runs linearly up to the
        # fastest run's end and is compressed after it, to TAIL_SHARE of the width.
        t0 = knee
        slope = (t_end - t0) / t0 * (1.0 - TAIL_SHARE) / TAIL_SHARE   # > 1: compressed
        forward = lambda t: np.where(t <= t0, t, t0 + (t - t0) / slope)  # noqa: E731
        inverse = lambda u: np.where(u <= t0, u, t0 + (u - t0) * slope)  # noqa: E731
        for ax in (ax_p, ax_r, ax_b, ax_l):
            ax.set_xscale("function", functions=(forward, inverse))
            ax.axvline(t0, color="#555555", linestyle=":", linewidth=1.0)
        ax_l.set_xlim(0.0, t_end)
        ax_l.set_xlabel(f"time (s); compressed after {t0:.1f} s (dotted line, the fastest run's "
                        "end) so that the fast runs keep most of the width")
    fig.suptitle(f"{group.name}, seed {group.seed}: transmit power, rate, buffer and LOS over "
                 "time (Fig. 3 style; lines end when a run ends)", fontsize=11)
    return fig


# ----------------------------------------------------------------------------- Fig. 4

def sweep_runs(group: Group, method: str = "proposed") -> tuple[str, list[RunTrace]]:
    """(method, one run per psi) of the group's psi sweep; [] when there is none.

    ``method`` if its runs differ in psi, else the method with the most psi values. Among
    several runs of one psi (other settings differ), the first in the group's order.
    """
    by_method: dict[str, dict[float, RunTrace]] = {}
    for run in group.runs:
        by_method.setdefault(run.method, {}).setdefault(run.psi_Mbps, run)
    if len(by_method.get(method, {})) < 2:
        candidates = [m for m, runs in by_method.items() if len(runs) >= 2]
        if not candidates:
            return method, []
        method = max(candidates, key=lambda m: (len(by_method[m]), -planner_methods.rank(m)))
    chosen = by_method[method]
    return method, [chosen[psi] for psi in sorted(chosen)]


def figure_psi(group: Group, out: Path, method: str = "proposed",
               times_s: Sequence[float] | None = None) -> Path | None:
    method, runs = sweep_runs(group, method)
    if not runs:
        return None
    sc = group.scenario
    times = [_round_time(t, sc.dt_s) for t in (times_s or snapshot_times(runs))]
    # The obstacles of the sweep's longest run (the same for every run when shared_world).
    world = group.world if group.shared_world else max(runs, key=lambda r: len(r.steps))
    maps = []
    for t in times:
        i = world.index_at(t)
        maps.append((world.obstacles_xy[:i + 1], world.obstacle_radius_m,
                     cnr_map(world.scenario, world.obstacles_xy[i], world.obstacle_radius_m)[0]))
    norm = _cnr_norm(m[2] for m in maps)
    n_cols = len(times)
    widths = [2.0 + 1.3 * (len(runs) - 1 - k) for k in range(len(runs))]
    fig, axes = plt.subplots(1, n_cols, figsize=(3.5 * n_cols + 1.4, 5.6), squeeze=False,
                             sharey=True, layout="constrained")
    image = None
    for c, (t, (history, radii, grid)) in enumerate(zip(times, maps)):
        ax = axes[0, c]
        image = _draw_map(ax, grid, tuple(sc.workspace), norm)
        _draw_scene(ax, world.scenario, history, radii)
        # Overlaid trajectories coincide at first: earlier ones wider and below.
        for k, run in enumerate(runs):
            _draw_robot(ax, run, run.index_at(t), width=widths[k], zorder=6 + 0.1 * k)
        ax.set_title(f"t = {t:.1f} s", fontsize=10)
        ax.set_xlabel("x (m)")
        if c == 0:
            ax.set_ylabel("y (m)")
    fig.colorbar(image, ax=axes, label=CNR_LABEL, shrink=0.8, aspect=25)
    handles = [Line2D([], [], color=r.colour, linewidth=w, path_effects=_outline(w),
                      label=f"ψ = {_fmt_number(r.psi_Mbps)} Mbps ({r.outcome()})")
               for r, w in zip(runs, widths)]
    fig.legend(handles=handles + _scene_legend_handles(sc), loc="outside lower center", ncol=4,
               fontsize=8.5, frameon=False)
    note = ("" if group.shared_world or len({id(r) for r in runs} - {id(world)}) == 0
            else f"  [obstacles and map of the run ψ = {world.psi_Mbps:g} Mbps]")
    fig.suptitle(f"{group.name}, seed {group.seed}: {METHOD_NAMES.get(method, method)} for "
                 f"each incoming data rate ψ (Fig. 4 style){note}\n"
                 f"{_wrap(_map_note(sc), 130)}", fontsize=10.5)
    path = out / f"fig4_psi_{_slug(group.name)}_{_slug(method)}_seed{group.seed}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- entry point

def plot_directory(directory: Path, *, all_seeds: bool = False, method: str = "proposed",
                   times_s: Sequence[float] | None = None, out: Path | None = None) -> list[Path]:
    """Write the figures of every trace below ``directory`` to ``out`` (default
    ``directory/figures``).

    Groups runs by scenario name and seed; draws the lowest seed of each scenario unless
    ``all_seeds``. ``method``: the method of the psi figure (Fig. 4). ``times_s``: the
    snapshot times of Figs. 2 and 4 (default: spread over the runs). A trace that cannot be
    read is skipped with a warning. Returns the written PNG paths.
    """
    directory = Path(directory)
    out = Path(out) if out is not None else directory / "figures"
    sweeps = sorted(directory.rglob("sweep_reductions.csv"))
    retreats = sorted(directory.rglob("retreat.json"))
    fronts = sorted(directory.rglob("pareto.csv"))
    traces = find_traces(directory)
    if not traces and (sweeps or retreats or fronts):   # summaries alone: their figures
        out.mkdir(parents=True, exist_ok=True)
        return ([figure_reductions(path, out) for path in sweeps]
                + [f for path in retreats for f in figure_retreat(path, out)]
                + [figure_front(path, out) for path in fronts])
    if not traces:
        raise FileNotFoundError(f"no trace.mcap below {directory}")
    runs = []
    for trace in traces:
        try:
            runs.append(load_run(trace))
        except Exception as exc:  # noqa: BLE001 - one bad trace must not stop the others
            warnings.warn(f"skipping {trace}: {exc.__class__.__name__}: {exc}", stacklevel=2)
    if not runs:
        raise ValueError(f"no readable trace below {directory}")
    energy_time = []
    for name in sorted({r.scenario.name for r in runs}):
        same = [r for r in runs if r.scenario.name == name]
        if len({r.method for r in same}) >= 2:
            energy_time.append((name, same))
    groups = group_runs(runs)
    if not all_seeds:
        lowest: dict[str, int] = {}
        for g in groups:
            lowest[g.name] = min(lowest.get(g.name, g.seed), g.seed)
        groups = [g for g in groups if g.seed == lowest[g.name]]
    out.mkdir(parents=True, exist_ok=True)
    written = [figure_energy_time(name, same, out) for name, same in energy_time]
    written += [figure_energy_breakdown(name, same, out) for name, same in energy_time]
    written += [figure_reductions(path, out) for path in sweeps]
    written += [f for path in retreats for f in figure_retreat(path, out)]
    written += [figure_front(path, out) for path in fronts]
    for g in groups:
        written.append(figure_snapshots(g, out, times_s))
        written.extend(figure_timeseries(g, out))
        psi = figure_psi(g, out, method, times_s)
        if psi is not None:
            written.append(psi)
    return written


def figure_energy_time(name: str, runs: Sequence[RunTrace], out: Path) -> Path:
    """Total energy against time to goal: one point per run and method (every seed), the
    mean of each method as a large marker. Energies under 'report' when the runs have it
    (a compare directory has both policies), else under the policy they have."""
    policies = {r.scenario.channel.power_policy for r in runs}
    policy = "report" if "report" in policies else sorted(policies)[0]
    chosen = [r for r in runs if r.scenario.channel.power_policy == policy]
    fig, ax = plt.subplots(figsize=(8.5, 6.0), layout="constrained")
    for method in planner_methods.order(r.method for r in chosen):
        mine = [r for r in chosen if r.method == method]
        t = np.array([r.summary["duration_s"] for r in mine])
        e = np.array([r.summary["total_energy_J"] for r in mine])
        colour = METHOD_COLOURS.get(method, "#ffffff")
        ax.scatter(t, e, s=22, color=colour, alpha=0.6, edgecolors="#333333", linewidths=0.5)
        reached = sum(r.summary["reached_goal"] for r in mine)
        ax.scatter([t.mean()], [e.mean()], s=180, marker="D", color=colour, edgecolors="black",
                   linewidths=1.2, zorder=3,
                   label=f"{METHOD_NAMES.get(method, method)}: mean {e.mean():.1f} J, "
                         f"{t.mean():.1f} s ({len(mine)} runs, {reached} reached the goal)")
    ax.set_xlabel("time to goal (s; the run's duration if it did not reach the goal)")
    ax.set_ylabel(f"total energy (J, '{policy}' power policy)")
    ax.set_title(f"{name}: energy against time to goal, one point per run")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    path = out / f"fig5_energy_vs_time_{_slug(name)}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def figure_front(path: Path, out: Path) -> Path:
    """fig9 of a ``compare --pareto`` (its pareto.csv): see draw_front."""
    from experiments import pareto
    table = pareto.read_csv(path)
    name = next((r["scenario"] for r in table if r.get("scenario")), path.parent.name)
    fig, ax = plt.subplots(figsize=(9.5, 6.5), layout="constrained")
    draw_front(ax, table)
    seeds = sorted({r["seed"] for r in table})
    ax.set_title(f"{name}: energy against time to goal, each method's time knob swept "
                 f"({len(seeds)} seeds, 'report')", fontsize=10)
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"fig9_energy_time_front_{_slug(name)}.png"
    fig.savefig(target, dpi=DPI)
    plt.close(fig)
    return target


def draw_front(ax, table: Sequence[dict]) -> dict[str, list[dict]]:
    """Per method its mean front (experiments/pareto.py ``mean_front``: mean time to goal
    and energy per knob value, 95 % CI bars on both), the default operating point as a
    star, and the energy floor of a run arriving at each time (dashed). Returns the
    fronts drawn."""
    from experiments import pareto
    drawn = {}
    for method in planner_methods.order(r["method"] for r in table):
        front = [g for g in pareto.mean_front(table, method) if g["reached"]]
        if not front:
            continue
        colour = METHOD_COLOURS.get(method, "#999999")
        t = np.array([g["duration"]["mean"] for g in front])
        e = np.array([g["energy"]["mean"] for g in front])
        half = lambda est: (est["ci_high"] - est["mean"]) if np.isfinite(est["ci_high"]) else 0.0  # noqa: E731
        ax.errorbar(t, e, xerr=[half(g["duration"]) for g in front],
                    yerr=[half(g["energy"]) for g in front], color=colour, marker="o", markersize=4,
                    linewidth=1.4, capsize=2, markeredgecolor="#333333",
                    label=METHOD_NAMES.get(method, method))
        for g in front:
            if g["default"]:
                ax.scatter([g["duration"]["mean"]], [g["energy"]["mean"]], s=220, marker="*",
                           color=colour, edgecolors="black", linewidths=1.0, zorder=5)
        drawn[method] = front
    floor = sorted({(round(r["duration_s"], 6), r["energy_floor_at_arrival_J"]) for r in table
                    if isinstance(r.get("energy_floor_at_arrival_J"), float)})
    if floor:
        by_time: dict[float, list[float]] = {}
        for t_s, value in floor:
            by_time.setdefault(t_s, []).append(value)
        ts = sorted(by_time)
        ax.plot(ts, [min(by_time[t_s]) for t_s in ts], color="#555555", linestyle="--", linewidth=1.2,
                label="energy floor of a run arriving then (no run spends less)")
    ax.scatter([], [], s=150, marker="*", color="#bbbbbb", edgecolors="black",
               label="default operating point (the compare's run)")
    ax.set_xlabel("time to goal (s): mean over the seeds, 95 % CI")
    ax.set_ylabel("total energy (J, 'report'): mean over the seeds, 95 % CI")
    ax.grid(True, alpha=0.3)
    top = [g["energy"]["mean"] for f in drawn.values() for g in f]
    if top:   # a fixed-rate NLOS run can cost thousands of J: keep the fronts readable
        low = min(min(top), *(v for _, v in floor)) if floor else min(top)
        ax.set_ylim(low * 0.97, min(max(top), 2.5 * np.median(top)) * 1.05)
    ax.legend(loc="upper right", fontsize=8)
    return drawn


def energy_breakdown(runs: Sequence[RunTrace]) -> dict[str, dict[str, dict]]:
    """Per power policy and method: the mean motion and communication energy over the runs
    (seeds), and the total's mean with its 95 % Student-t interval (experiments/stats.py;
    NaN with one run)."""
    from experiments.stats import estimate
    out: dict[str, dict[str, dict]] = {}
    for policy in ("report", "clip"):
        mine = [r for r in runs if r.scenario.channel.power_policy == policy]
        for method in planner_methods.order(r.method for r in mine):
            rows = [r.summary for r in mine if r.method == method]
            total = estimate([s["total_energy_J"] for s in rows])
            out.setdefault(policy, {})[method] = {
                "n": len(rows), "motion_J": float(np.mean([s["motion_energy_J"] for s in rows])),
                "comm_J": float(np.mean([s["comm_energy_J"] for s in rows])),
                "total_J": total.mean, "ci_low": total.ci_low, "ci_high": total.ci_high}
    return out


def draw_energy_breakdown(axes, breakdown: dict[str, dict[str, dict]]) -> dict[str, list]:
    """One panel per power policy: per method a bar of the mean motion energy with the mean
    communication energy stacked on it, and the 95 % interval of the total as an error bar.
    Returns, per policy, the (method, motion bar, communication bar) drawn."""
    drawn: dict[str, list] = {}
    for ax, (policy, methods) in zip(axes, breakdown.items()):
        names = list(methods)
        x = np.arange(len(names))
        motion = np.array([methods[m]["motion_J"] for m in names])
        comm = np.array([methods[m]["comm_J"] for m in names])
        colours = [METHOD_COLOURS.get(m, "#999999") for m in names]
        lower = ax.bar(x, motion, color=colours, edgecolor="#333333", linewidth=0.6, label="motion")
        upper = ax.bar(x, comm, bottom=motion, color=colours, edgecolor="#333333", linewidth=0.6,
                       hatch="//", alpha=0.55, label="communication")
        low = np.array([methods[m]["ci_low"] for m in names])
        high = np.array([methods[m]["ci_high"] for m in names])
        total = motion + comm
        has_ci = np.isfinite(low) & np.isfinite(high)
        ax.errorbar(x[has_ci], total[has_ci], yerr=[total[has_ci] - low[has_ci], high[has_ci] - total[has_ci]],
                    fmt="none", ecolor="black", capsize=4, linewidth=1.2)
        for xi, m in zip(x, names):
            ax.annotate(f"{methods[m]['total_J']:.0f} J\n(n={methods[m]['n']})", (xi, total[xi]),
                        xytext=(0, 14), textcoords="offset points", ha="center", fontsize=7)
        ax.set_xticks(x, [METHOD_NAMES.get(m, m) for m in names], rotation=25, ha="right", fontsize=8)
        ax.set_ylabel("energy per mission (J): motion + communication (hatched)")
        ax.set_title(f"'{policy}' power policy")
        ax.grid(True, axis="y", alpha=0.3)
        ax.set_ylim(0, max(float(np.nanmax(np.where(has_ci, high, total))), 1e-9) * 1.18)
        drawn[policy] = list(zip(names, lower.patches, upper.patches))
    return drawn


def figure_energy_breakdown(name: str, runs: Sequence[RunTrace], out: Path) -> Path:
    """fig7: energy per method, motion and communication stacked, 95 % CIs, both policies."""
    breakdown = energy_breakdown(runs)
    fig, axes = plt.subplots(1, len(breakdown), figsize=(6.0 * len(breakdown), 5.5),
                             layout="constrained", squeeze=False)
    draw_energy_breakdown(axes[0], breakdown)
    fig.suptitle(f"{name}: energy per mission by method (mean over seeds; bars: 95 % CI of the total)")
    path = out / f"fig7_energy_breakdown_{_slug(name)}.png"
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def figure_reductions(path: Path, out: Path) -> Path:
    """Fig. 6 of a sweep (``sweep_reductions.csv``): see draw_reductions."""
    rows = reductions.read_csv(path)
    if not rows:
        raise ValueError(f"{path}: no rows")
    names = sorted({r["scenario"] for r in rows})
    fig, ax = plt.subplots(figsize=(8.5, 6.0), layout="constrained")
    draw_reductions(ax, rows)
    target = out / f"fig6_reduction_vs_distance_{_slug('_'.join(names))}.png"
    fig.savefig(target, dpi=DPI)
    plt.close(fig)
    return target


def draw_reductions(ax, rows: Sequence[dict]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The proposed method's paired total-energy reduction (mean, 95 % CI) against the
    distance from the base station to the path's midpoint, one line per baseline and
    setting of the sweep's other keys; the paper's reductions (Tables I, II) as stars at the
    distance of the scenario's own geometry (scenarios/NAME.toml) when there is one.
    Returns the plotted means by legend label (the stars' as well)."""
    names = sorted({r["scenario"] for r in rows})
    moving = {k for r in rows for k in r["point"]
              if len({json.dumps(q["point"].get(k)) for q in rows}) > 1}
    # The keys that do not move the base station label the lines.
    other = sorted(k for k in moving if not k.startswith("base_station"))
    series: dict[tuple, list[dict]] = {}
    for r in rows:
        label = tuple((k, r["point"].get(k)) for k in other)
        series.setdefault((r["scenario"], r["baseline"], label), []).append(r)
    plotted: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    annotated: set[tuple[str, str]] = set()
    for i, ((name, baseline, label), points) in enumerate(sorted(series.items(), key=str)):
        points.sort(key=lambda r: r["bs_path_distance_m"])
        x = np.array([r["bs_path_distance_m"] for r in points])
        y = np.array([r["mean"] for r in points])
        lo = np.array([r["ci_low"] for r in points])
        hi = np.array([r["ci_high"] for r in points])
        err = np.vstack([np.nan_to_num(y - lo), np.nan_to_num(hi - y)])
        text = ", ".join(f"{k.split('.')[-1]} = {_fmt_number(v) if isinstance(v, float) else v}"
                         for k, v in label)
        legend = (f"{name} vs {METHOD_NAMES.get(baseline, baseline)}"
                  + (f" ({text})" if text else "") + f", n = {points[0]['n']}")
        dodge = 0.04 * (i - (len(series) - 1) / 2.0)   # overlapping bars side by side
        ax.errorbar(x + dodge, y, yerr=err, marker="o", capsize=3,
                    color=METHOD_COLOURS.get(baseline, "#ffffff"),
                    linestyle=LINESTYLES[i % len(LINESTYLES)], label=legend)
        plotted[legend] = (x, y)
        for r, xi, yi in zip(points, x + dodge, y):   # what the proposed method did there, once
            where = (name, json.dumps(r["point"], sort_keys=True))
            if where in annotated or not np.isfinite(r.get("proposed_duration_s", math.nan)):
                continue
            annotated.add(where)
            ax.annotate(f"{r['proposed_reverse_m']:.1f} m rev.\n{r['proposed_nlos_tx_steps']:.1f} NLOS tx"
                        f"\n{r['proposed_duration_s']:.1f} s", (xi, yi), xytext=(4, -26),
                        textcoords="offset points", fontsize=6, color="#333333")
    for name in names:
        paper = reductions.PAPER_REDUCTIONS_PERCENT.get(name)
        own = _paper_scenario_dict(name)
        if not paper or own is None:
            continue
        d = reductions.bs_path_distance_m(Scenario.from_dict(own))
        for baseline, value in paper.items():
            legend = f"paper, {name}: {value} % vs {METHOD_NAMES.get(baseline, baseline)}"
            ax.scatter([d], [value], marker="*", s=260, color=METHOD_COLOURS.get(baseline, "#ffffff"),
                       edgecolors="black", linewidths=1.0, zorder=4, label=legend)
            # Where a curve crosses this line, the paper's number is reproduced.
            ax.axhline(value, color=METHOD_COLOURS.get(baseline, "#ffffff"), linewidth=0.8,
                       linestyle=(0, (2, 4)), alpha=0.8, zorder=1)
            plotted[legend] = (np.array([d]), np.array([value]))
    ax.axhline(0.0, color="#888888", linewidth=0.8)
    ax.set_xlabel("distance from the base station to the path's midpoint (m)")
    ax.set_ylabel("total-energy reduction of the proposed method (%, paired by seed, 95% CI)")
    ax.set_title(f"{', '.join(names)}: where the paper's reductions come from\n(beside each point: "
                 "the proposed method's reverse distance, NLOS sending steps and time to goal; a "
                 "distance that matches the paper is read off this grid after the fact)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    return plotted


def figure_retreat(path: Path, out: Path) -> list[Path]:
    """Fig. 8 of a ``cosim retreat`` result, one file per scenario (see draw_retreat)."""
    from experiments import retreat
    runs = retreat.read(path)
    written = []
    for name in dict.fromkeys(r["scenario"] for r in runs):
        fig, axes = plt.subplots(1, 2, figsize=(13.0, 5.0), layout="constrained",
                                 gridspec_kw={"width_ratios": [1.6, 1.0]})
        draw_retreat(axes, [r for r in runs if r["scenario"] == name])
        target = out / f"fig8_retreat_{_slug(name)}.png"
        fig.savefig(target, dpi=DPI)
        plt.close(fig)
        written.append(target)
    return written


def shadow_bands(series: dict) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """From a retreat run's series: time, the robot's bearing from the base station (deg),
    and per person (centre bearing, half-width, mask) with half-width asin((r + m) / d_o),
    the angle its blocking disc subtends, and the mask true where the person is nearer the
    base station than the robot (only then can its shadow reach the robot)."""
    t = np.array(series["t_s"])
    bx, by = series["base_station"]
    rx, ry = np.array(series["x_m"]) - bx, np.array(series["y_m"]) - by
    robot_bearing = np.degrees(np.arctan2(ry, rx))
    robot_range = np.hypot(rx, ry)
    px = np.array(series["people_x_m"]) - bx
    py = np.array(series["people_y_m"]) - by
    bands = []
    for i, radius in enumerate(series["people_r_m"]):
        d = np.maximum(np.hypot(px[:, i], py[:, i]), 1e-6)
        half = np.degrees(np.arcsin(np.clip((radius + series["blocking_margin_m"]) / d, 0.0, 1.0)))
        centre = np.degrees(np.arctan2(py[:, i], px[:, i]))
        # Within 180 deg of the robot's bearing, so a band does not jump at +-180.
        centre = robot_bearing + (centre - robot_bearing + 180.0) % 360.0 - 180.0
        bands.append((centre, half, d < robot_range))
    return t, robot_bearing, bands


def draw_retreat(axes, runs: Sequence[dict]) -> dict:
    """Left: for the lowest seed, the robot's bearing from the base station over time and
    each person's shadow (the band of bearings its blocking disc covers, drawn while the
    person is nearer the base station than the robot), the reverse segments thick red, the
    slow ones (0 <= v < 0.1 m/s) thick orange and the NLOS steps marked. A robot whose
    bearing stays just outside a band that sweeps toward it is backing away from a shadow
    (or waiting for it). Right: every reverse and slow onset of every seed, the method's
    objective of the best plan that keeps moving (v >= 0, resp. v >= 0.1 m/s) over that of
    the plan it chose (log scale; above 1: the chosen plan was cheaper), by what makes the
    moving plan dear. Returns what was drawn (for tests)."""
    from experiments import retreat
    run = min(runs, key=lambda r: r["seed"])
    ax = axes[0]
    t, bearing, bands = shadow_bands(run["series"])
    colours = plt.get_cmap("tab10")
    for i, (centre, half, near) in enumerate(bands):
        ax.fill_between(t, np.where(near, centre - half, np.nan), np.where(near, centre + half, np.nan),
                        color=colours(i % 10), alpha=0.35, linewidth=0, label=f"person {i}'s shadow")
    v = np.array(run["series"]["v_mps"])
    ax.plot(t, bearing, color="black", linewidth=1.2, label="robot")
    reverse = np.where(v < 0.0, bearing, np.nan)
    ax.plot(t, reverse, color="#d62728", linewidth=3.5, label="robot reversing")
    series = run["series"]
    mid_course = np.ones(len(t), dtype=bool)
    for end in ("start", "goal"):
        if end in series:   # mid-course only, as the summary's slow_away_s counts it
            mid_course &= np.hypot(np.array(series["x_m"]) - series[end][0],
                                   np.array(series["y_m"]) - series[end][1]) > metrics.NEAR_ENDPOINT_M
    slow = np.where((v >= 0.0) & (np.abs(v) < metrics.SLOW_SPEED_MPS) & mid_course, bearing, np.nan)
    ax.plot(t, slow, color="#ff7f0e", linewidth=3.5, label="robot below 0.1 m/s mid-course")
    nlos = ~np.array(run["series"]["los"])
    ax.scatter(t[nlos], bearing[nlos], marker="x", color="#d62728", s=18, zorder=5, label="NLOS step")
    # The bearings the robot passes through, and a margin: where the shadows matter.
    ax.set_ylim(np.min(bearing) - 25.0, np.max(bearing) + 25.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("bearing from the base station (deg)")
    ax.set_title(f"{run['scenario']}, {METHOD_NAMES.get(run['method'], run['method'])}, seed {run['seed']}: "
                 f"{run['reverse_m']:.1f} m reversed", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)

    ax = axes[1]
    drawn = {}
    disc = retreat.COLLISION_SLACK_M2
    causes = (("the moving plan enters a safety disc", lambda o: o["forward_collision_slack_m2"] > disc, "#d62728"),
              ("it sends through a shadow", lambda o: o["forward_collision_slack_m2"] <= disc, "#1f77b4"))
    onsets = [(r["seed"], o) for r in runs for o in r["onsets"] if retreat.finite(o["ratio"])]
    kinds = (("reverse", "o", "reverse onset, v >= 0"), ("slow", "^", "slow onset, v >= 0.1 m/s"))
    for kind, marker, kind_label in kinds:
        for label, test, colour in causes:
            pts = [(seed, o["ratio"]) for seed, o in onsets if o["kind"] == kind and test(o)]
            if pts:
                seeds, ratios = zip(*pts)
                text = f"{kind_label}: {label} ({len(pts)})"
                ax.scatter(seeds, ratios, color=colour, marker=marker, s=22, label=text,
                           zorder=3, alpha=0.8)
                drawn[text] = ratios
    ax.axhline(1.0, color="black", linewidth=0.8)
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("seed")
    ax.set_ylabel("J(best plan that keeps moving) / J(chosen plan)")
    unsolved = sum(1 for r in runs for o in r["onsets"] if not retreat.finite(o["ratio"]))
    ax.set_title(f"every reverse and slow onset, {len(runs)} seeds"
                 + (f" ({unsolved} with no forward plan solved)" if unsolved else ""), fontsize=10)
    ax.grid(True, alpha=0.3, which="both")
    if drawn:
        ax.legend(loc="best", fontsize=7)
    return drawn


def _paper_scenario_dict(name: str) -> dict | None:
    """The repository's own scenario file of that name (the paper's geometry), if any."""
    path = Path(__file__).resolve().parents[1] / "scenarios" / f"{name}.toml"
    if not path.exists():
        return None
    from orchestrator.scenario import load_dict
    return load_dict(path)


def main(argv: list[str] | None = None) -> int:
    import argparse
    parser = argparse.ArgumentParser(prog="python -m experiments.plots",
                                     description="Figures (PNG) of every trace.mcap below DIR, "
                                                 "written to DIR/figures/.")
    parser.add_argument("directory", type=Path)
    parser.add_argument("--all-seeds", action="store_true",
                        help="figures for every seed (default: the lowest seed per scenario)")
    parser.add_argument("--method", default="proposed",
                        help="method of the psi-sweep figure (default: proposed)")
    parser.add_argument("--times", type=float, nargs="+", metavar="T_S",
                        help="snapshot times in seconds (default: spread over the runs)")
    args = parser.parse_args(argv)
    try:
        paths = plot_directory(args.directory, all_seeds=args.all_seeds, method=args.method,
                               times_s=args.times)
    except (FileNotFoundError, ValueError) as exc:
        print(f"plots: {exc}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
