"""Random scenario families in the spirit of the paper (`cosim scenario random`).

The distribution, for a family seed S (numpy PCG64 seeded with S):

- Workspace 10 m x 10 m. The robot crosses it: start at 0.5 m from one side, goal at
  0.5 m from the opposite side, their other coordinate uniform in [1.5, 8.5] m; which
  pair of sides (left-right or bottom-top) and which direction are drawn uniformly. The
  start heading points at the goal.
- Base station: uniform on the workspace boundary, at least 3 m from both start and goal
  (so that the robot crosses the area, not the base station's doorstep).
- K obstacles, K uniform in {3, ..., 6}. For obstacle i a crossing time t_i is drawn in
  [0.15, 0.85] T (T = path length / reference speed), at least 1.2 s from the others;
  P_i is the reference path's point at t_i. The obstacle is on the segment BS -> P_i at a
  fraction f ~ U(0.55, 0.9) of the way at time t_i, so its shadow lies on the reference
  path around t_i (an NLOS region on it). Its velocity has speed U(0.15, 0.4) m/s in a
  direction within +-30 degrees of the perpendicular to BS -> P_i, so the obstacle walks
  across the line of sight and its path crosses the reference path (checked: its line of
  motion intersects the reference segment; otherwise redrawn).
- Accepted only if the goal is in LOS (nominal obstacle motion) from the arrival time T to
  T + 5 s, so the mission can end with the link up, and no obstacle starts within 1 m of
  the start or of the goal (a safety disc on either is refused by `cosim run`).
- Radius 0.25 m, noise 0.01 m per step, the paper's buffer, channel and NMPC weights;
  horizon N = 30 (`planner.horizon`), max_duration_s 40 s.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.channel.model import point_segment_distance
from services.settings import PlannerSettings, Scenario

WORKSPACE = (0.0, 10.0, 0.0, 10.0)
MAX_ATTEMPTS = 10_000


def _boundary_point(rng: np.random.Generator) -> tuple[float, float]:
    s = rng.uniform(0.0, 40.0)
    side, u = int(s // 10.0), s % 10.0
    return [(u, 0.0), (10.0, u), (10.0 - u, 10.0), (0.0, 10.0 - u)][side]


def _segment_intersects_line(a, b, p, d) -> bool:
    """Does the infinite line p + s d cross the segment a-b?"""
    cross = lambda u, v: u[0] * v[1] - u[1] * v[0]
    side_a = cross(d, (a[0] - p[0], a[1] - p[1]))
    side_b = cross(d, (b[0] - p[0], b[1] - p[1]))
    return side_a * side_b <= 0.0


def draw(seed: int) -> dict:
    """A scenario dict (validated by Scenario.from_dict) drawn from the family."""
    rng = np.random.Generator(np.random.PCG64(seed))
    v_ref = PlannerSettings().reference_speed_mps
    for _ in range(MAX_ATTEMPTS):
        a, b = rng.uniform(1.5, 8.5, 2)
        start, goal = (0.5, a), (9.5, b)
        if rng.random() < 0.5:                       # bottom -> top instead of left -> right
            start, goal = (start[1], start[0]), (goal[1], goal[0])
        if rng.random() < 0.5:                       # the other direction
            start, goal = goal, start
        bs = _boundary_point(rng)
        if math.dist(bs, start) < 3.0 or math.dist(bs, goal) < 3.0:
            continue
        length = math.dist(start, goal)
        T = length / v_ref
        ux, uy = (goal[0] - start[0]) / length, (goal[1] - start[1]) / length
        k = int(rng.integers(3, 7))
        times: list[float] = []
        while len(times) < k:
            t = rng.uniform(0.15, 0.85) * T
            if all(abs(t - other) >= 1.2 for other in times):
                times.append(t)
            elif len(times) == 0:
                break
            if len(times) < k and rng.random() < 0.01:   # crowded: accept fewer crossings
                break
        if len(times) < 3:
            continue
        obstacles = []
        ok = True
        for t in sorted(times):
            p = (start[0] + ux * v_ref * t, start[1] + uy * v_ref * t)
            f = rng.uniform(0.55, 0.9)
            o_t = (bs[0] + f * (p[0] - bs[0]), bs[1] + f * (p[1] - bs[1]))
            ray = math.atan2(p[1] - bs[1], p[0] - bs[0])
            heading = ray + math.pi / 2 * rng.choice([-1.0, 1.0]) + rng.uniform(-math.pi / 6, math.pi / 6)
            speed = rng.uniform(0.15, 0.4)
            vel = (speed * math.cos(heading), speed * math.sin(heading))
            if not _segment_intersects_line(start, goal, o_t, vel):
                ok = False
                break
            o0 = (o_t[0] - vel[0] * t, o_t[1] - vel[1] * t)
            if math.dist(o0, start) < 1.0 or math.dist(o0, goal) < 1.0:
                ok = False
                break
            obstacles.append({"position": [round(o0[0], 3), round(o0[1], 3)],
                              "velocity": [round(vel[0], 3), round(vel[1], 3)],
                              "radius_m": 0.25, "noise_std_m": 0.01})
        if not ok:
            continue
        goal_los = all(
            point_segment_distance(o["position"][0] + o["velocity"][0] * t,
                                   o["position"][1] + o["velocity"][1] * t,
                                   goal[0], goal[1], bs[0], bs[1]) >= o["radius_m"] + 0.1
            for o in obstacles for t in np.arange(T, T + 5.0, 0.1))
        if not goal_los:
            continue
        theta = math.atan2(goal[1] - start[1], goal[0] - start[0])
        return {
            "name": f"random-{seed}", "dt_s": 0.1, "max_duration_s": 40.0, "seed": seed,
            "workspace": list(WORKSPACE),
            "robot": {"start": [round(start[0], 3), round(start[1], 3), round(theta, 4)],
                      "goal": [round(goal[0], 3), round(goal[1], 3)]},
            "base_station": {"position": [round(bs[0], 3), round(bs[1], 3)]},
            "obstacles": obstacles,
            "planner": {"horizon": 30},
        }
    raise RuntimeError(f"no valid scenario after {MAX_ATTEMPTS} draws for seed {seed}")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def to_toml(data: dict, header: str = "") -> str:
    """TOML text for a scenario dict of our shape (tables and one array of tables)."""
    lines = [f"# {line}" for line in header.splitlines()]
    tables = []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in tables:
        for item in (value if isinstance(value, list) else [value]):
            lines.append("")
            lines.append(f"[[{key}]]" if isinstance(value, list) else f"[{key}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in item.items())
    return "\n".join(lines) + "\n"


def write(seed: int, path: Path) -> Scenario:
    return write_data(seed, draw(seed), path)


def write_data(seed: int, data: dict, path: Path) -> Scenario:
    """Write the scenario ``draw(seed)`` returned as TOML to ``path``."""
    scenario = Scenario.from_dict(data)   # the family only produces valid scenarios
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_toml(data, f"Random scenario, family seed {seed}: `cosim scenario random "
                                  f"--seed {seed}`.\nDistribution: experiments/random_scenario.py."))
    return scenario


def with_crowd(scenario: Scenario, n_people: int, seed: int = 0) -> Scenario:
    """``scenario`` with people added until it has ``n_people``: a crowd for the cost of
    the planner and the filter against the number of people (benchmarks/crowd_scaling.py,
    tests/test_pruning.py). Each added person starts uniformly in the workspace, at least
    1.5 m from the start and the goal (no safety disc on either), and walks in a uniform
    direction at U(0.1, 0.4) m/s, with the scenario's radius and noise (numpy PCG64 seeded
    with ``seed``)."""
    rng = np.random.Generator(np.random.PCG64(seed))
    x_lo, x_hi, y_lo, y_hi = scenario.workspace
    start, goal = scenario.robot.start[:2], scenario.robot.goal
    template = scenario.obstacles[0] if scenario.obstacles else None
    data = scenario.to_dict()
    people = list(data["obstacles"])
    while len(people) < n_people:
        x, y = rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi)
        if min(math.dist((x, y), start), math.dist((x, y), goal)) < 1.5:
            continue
        heading, speed = rng.uniform(-math.pi, math.pi), rng.uniform(0.1, 0.4)
        people.append({"position": [round(x, 3), round(y, 3)],
                       "velocity": [round(speed * math.cos(heading), 3),
                                    round(speed * math.sin(heading), 3)],
                       "radius_m": template.radius_m if template else 0.25,
                       "noise_std_m": template.noise_std_m if template else 0.01})
    data["obstacles"] = people
    data["name"] = f"{scenario.name}-crowd{n_people}"
    return Scenario.from_dict(data)
