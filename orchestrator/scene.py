"""What a run looks like in Foxglove: a 3D scene and plottable series, built from the
messages of each step and recorded beside the raw protocol channels.

Topics (the same in every run; the run id is in the trace's metadata), all in the frame
``world`` (x, y of the scenario, metres; z up):

    /scene        foxglove.SceneUpdate    workspace, base station, reference path, robot
                                          footprint, each person with its safety disc and
                                          its NLOS shadow, the predicted plan, and the line
                                          of sight (green LOS, red NLOS; thicker with more
                                          transmit power)
    /tf           foxglove.FrameTransform world -> robot
    /robot/pose   foxglove.PoseInFrame    the robot's pose
    /robot/path   foxglove.PosesInFrame   the path so far, every PATH_EVERY steps (at most
                                          PATH_POSES poses: the resolution halves as the
                                          run grows, so a long run's trace stays small)
    /plan         foxglove.PosesInFrame   the planner's predicted positions
    /series       JSON (cosim.Series)     buffer, rates, R^P_max, transmit power, CNR, LOS,
                                          speed, clearance and the energy so far

Messages carry the step's simulated time (log time = t_s, as every channel of a trace).
The Foxglove messages are the SDK's own (``foxglove.messages``), protobuf-encoded with the
schema the SDK ships, so any Foxglove version reads them as its well-known types.

A person's NLOS shadow is where the robot would have no line of sight to the base station
because of that person: beyond the blocking disc (radius ``radius_m``), inside the two
tangents from the base station to it (services/channel/model.py line_of_sight).
"""

from __future__ import annotations

import math

from foxglove.messages import (Color, CubePrimitive, CylinderPrimitive, FrameTransform,
                               LinePrimitive, LinePrimitiveLineType, Point3, Pose, PoseInFrame,
                               PosesInFrame, Quaternion, SceneEntity, SceneUpdate, TextPrimitive,
                               Timestamp, TriangleListPrimitive, Vector3)

from services import protocol as p
from services.settings import Scenario
from services.world.energy import motion_power_W

FRAME = "world"
SCENE, TF, ROBOT_POSE, ROBOT_PATH, PLAN, SERIES = ("/scene", "/tf", "/robot/pose", "/robot/path",
                                                   "/plan", "/series")
#: Every topic this module writes, with its schema name (the layout names only these).
TOPICS = {SCENE: "foxglove.SceneUpdate", TF: "foxglove.FrameTransform",
          ROBOT_POSE: "foxglove.PoseInFrame", ROBOT_PATH: "foxglove.PosesInFrame",
          PLAN: "foxglove.PosesInFrame", SERIES: "cosim.Series"}
PATH_POSES = 500
PATH_EVERY = 5

#: The fields of /series (all numbers; los is 1 or 0 so that it plots).
SERIES_FIELDS = ("t_s", "buffer_Mb", "rate_cmd_Mbps", "rate_sent_Mbps", "rate_max_power_Mbps",
                 "tx_power_W", "cnr_dB", "los", "v_mps", "omega_radps", "min_clearance_m",
                 "motion_energy_J", "comm_energy_J", "total_energy_J")
SERIES_SCHEMA = {"title": "cosim.Series", "type": "object",
                 # null: a figure the step did not have (a late planner's, in real time)
                 "properties": {name: {"type": ["number", "null"]} for name in SERIES_FIELDS},
                 "required": list(SERIES_FIELDS)}

GREY = Color(r=0.6, g=0.6, b=0.6, a=1.0)
BLUE = Color(r=0.15, g=0.45, b=0.9, a=1.0)
ORANGE = Color(r=0.95, g=0.55, b=0.1, a=1.0)
SHADOW = Color(r=0.2, g=0.2, b=0.2, a=0.25)
DISC = Color(r=0.9, g=0.2, b=0.2, a=0.25)
PERSON = Color(r=0.85, g=0.25, b=0.2, a=0.9)
LOS_GREEN = Color(r=0.1, g=0.75, b=0.3, a=0.9)
NLOS_RED = Color(r=0.9, g=0.1, b=0.1, a=0.9)


def _stamp(t_s: float) -> Timestamp:
    ns = int(round(t_s * 1e9))
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _yaw(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_yaw(theta))


def _points(xy, z: float = 0.0) -> list[Point3]:
    return [Point3(x=float(x), y=float(y), z=z) for x, y in xy]


def _line(xy, color: Color, thickness: float, loop: bool = False, z: float = 0.01) -> LinePrimitive:
    kind = LinePrimitiveLineType.LineLoop if loop else LinePrimitiveLineType.LineStrip
    return LinePrimitive(type=kind, pose=_pose(0.0, 0.0), thickness=thickness, scale_invariant=False,
                         points=_points(xy, z), color=color)


def shadow_polygon(bs: tuple[float, float], cx: float, cy: float, radius: float,
                   reach_m: float) -> list[tuple[float, float]] | None:
    """The NLOS shadow of a disc seen from the base station, as a quadrilateral: the two
    tangent points and the same points carried ``reach_m`` further along the tangents.
    None when the base station is inside the disc (everything is shadowed)."""
    dx, dy = cx - bs[0], cy - bs[1]
    d = math.hypot(dx, dy)
    if d <= radius:
        return None
    alpha = math.asin(radius / d)   # half-angle of the cone the disc subtends
    base = math.atan2(dy, dx)
    tangent = math.sqrt(d * d - radius * radius)   # distance to the tangent points
    corners = []
    for sign in (1.0, -1.0):
        a = base + sign * alpha
        ux, uy = math.cos(a), math.sin(a)
        corners.append(((bs[0] + tangent * ux, bs[1] + tangent * uy),
                        (bs[0] + (tangent + reach_m) * ux, bs[1] + (tangent + reach_m) * uy)))
    (n1, f1), (n2, f2) = corners
    return [n1, f1, f2, n2]


class SceneBuilder:
    """Turns each step's messages into the Foxglove topics above; keeps only the robot's
    path (bounded) and the energy so far."""

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        x0, x1, y0, y1 = scenario.workspace
        self.reach_m = math.hypot(x1 - x0, y1 - y0)
        self.path: list[tuple[float, float, float]] = []
        self._path_stride = 1
        self._path_count = 0
        self.motion_J = 0.0
        self.comm_J = 0.0
        self._previous: tuple[float, float] = (0.0, 0.0)   # (v, omega) applied before

    # ------------------------------------------------------------------ per step
    def step(self, produced: dict[str, dict]) -> list[tuple[str, object]]:
        """(topic, message) for one step: Foxglove messages, and a dict for /series."""
        state = produced.get(p.WORLD_STATE)
        if state is None:
            return []
        t_s = state["t_s"]
        r = state["robot"]
        x, y, theta = r["x_m"], r["y_m"], r["theta_rad"]
        self._add_to_path(x, y, theta)
        stamp = _stamp(t_s)
        out: list[tuple[str, object]] = [
            (TF, FrameTransform(timestamp=stamp, parent_frame_id=FRAME, child_frame_id="robot",
                                translation=Vector3(x=x, y=y, z=0.0),
                                rotation=_yaw(theta))),
            (ROBOT_POSE, PoseInFrame(timestamp=stamp, frame_id=FRAME, pose=_pose(x, y, 0.0, theta))),
        ]
        if state["step"] % PATH_EVERY == 0:
            out.append((ROBOT_PATH, PosesInFrame(timestamp=stamp, frame_id=FRAME,
                                                 poses=[_pose(px, py, 0.0, pt) for px, py, pt in self.path])))
        command = produced.get(p.PLANNER_COMMAND)
        if command is not None:
            out.append((PLAN, PosesInFrame(timestamp=stamp, frame_id=FRAME,
                                           poses=[_pose(px, py) for px, py in command["plan"]])))
        out.append((SCENE, SceneUpdate(entities=self._entities(stamp, state, produced))))
        out.append((SERIES, self._series(t_s, state, produced)))
        self._account(produced)
        return out

    def _add_to_path(self, x: float, y: float, theta: float) -> None:
        # Every stride-th pose; when the path is full, every other one is dropped and the
        # stride doubles, so the path spans the whole run in at most PATH_POSES poses.
        if self._path_count % self._path_stride == 0:
            self.path.append((x, y, theta))
            if len(self.path) > PATH_POSES:
                self.path = self.path[::2]
                self._path_stride *= 2
        self._path_count += 1

    def _account(self, produced: dict[str, dict]) -> None:
        """The energy of this step's commands, counted from the next step on (they are
        applied between this state and the next)."""
        cmd, tx = produced.get(p.SAFETY_COMMAND), produced.get(p.CHANNEL_TX)
        if cmd is not None:
            v, omega = cmd["v_mps"], cmd["omega_radps"]
            self.motion_J += motion_power_W(v, omega, *self._previous, self.sc.robot, self.sc.dt_s) * self.sc.dt_s
            self._previous = (v, omega)
        if tx is not None:
            self.comm_J += tx["tx_power_W"] * self.sc.dt_s

    def _series(self, t_s: float, state: dict, produced: dict[str, dict]) -> dict:
        link, tx = produced.get(p.CHANNEL_LINK, {}), produced.get(p.CHANNEL_TX, {})
        cmd = produced.get(p.SAFETY_COMMAND, {})
        r = state["robot"]
        clearance = min((math.hypot(r["x_m"] - o["x_m"], r["y_m"] - o["y_m"]) - o["radius_m"]
                         for o in state["obstacles"]), default=1e12)
        nan = math.nan
        values = {"t_s": t_s, "buffer_Mb": state["buffer_Mb"],
                  "rate_cmd_Mbps": tx.get("rate_cmd_Mbps", nan),
                  "rate_sent_Mbps": tx.get("rate_sent_Mbps", nan),
                  "rate_max_power_Mbps": tx.get("rate_max_power_Mbps", nan),
                  "tx_power_W": tx.get("tx_power_W", nan), "cnr_dB": link.get("cnr_dB", nan),
                  "los": float(link["los"]) if "los" in link else nan,
                  "v_mps": cmd.get("v_mps", nan), "omega_radps": cmd.get("omega_radps", nan),
                  "min_clearance_m": clearance,
                  "motion_energy_J": self.motion_J, "comm_energy_J": self.comm_J,
                  "total_energy_J": self.motion_J + self.comm_J}
        # JSON has no NaN: a figure the step did not have is null.
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in values.items()}

    # ------------------------------------------------------------------ the scene
    def _entities(self, stamp: Timestamp, state: dict, produced: dict[str, dict]) -> list[SceneEntity]:
        sc = self.sc
        bs = sc.base_station.position
        x0, x1, y0, y1 = sc.workspace
        r = state["robot"]
        entity = lambda id_, **kw: SceneEntity(timestamp=stamp, frame_id=FRAME, id=id_, **kw)  # noqa: E731
        out = [
            entity("workspace", lines=[_line([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], GREY, 0.03, loop=True)]),
            entity("base_station", cubes=[CubePrimitive(pose=_pose(bs[0], bs[1], 0.5), size=Vector3(x=0.3, y=0.3, z=1.0),
                                                         color=BLUE)],
                   texts=[TextPrimitive(pose=_pose(bs[0], bs[1], 1.3), billboard=True, font_size=14.0,
                                        scale_invariant=True, color=BLUE, text="base station")]),
            entity("reference", lines=[_line([tuple(sc.robot.start[:2]), tuple(sc.robot.goal)],
                                             Color(r=0.5, g=0.5, b=0.5, a=0.6), 0.02)]),
            entity("goal", cylinders=[CylinderPrimitive(
                pose=_pose(sc.robot.goal[0], sc.robot.goal[1], 0.01),
                size=Vector3(x=2 * sc.robot.goal_tolerance_m, y=2 * sc.robot.goal_tolerance_m, z=0.02),
                bottom_scale=1.0, top_scale=1.0, color=Color(r=0.1, g=0.7, b=0.3, a=0.4))]),
            entity("robot", cubes=[CubePrimitive(pose=_pose(r["x_m"], r["y_m"], 0.1, r["theta_rad"]),
                                                 size=Vector3(x=0.4, y=0.3, z=0.2), color=ORANGE)]),
        ]
        for o in state["obstacles"]:
            ox, oy = o["x_m"], o["y_m"]
            disc = 2 * sc.safety.r_safe_m
            body = 2 * o["radius_m"]
            out.append(entity(f"person/{o['id']}", cylinders=[
                CylinderPrimitive(pose=_pose(ox, oy, 0.9), size=Vector3(x=body, y=body, z=1.8),
                                  bottom_scale=1.0, top_scale=1.0, color=PERSON),
                CylinderPrimitive(pose=_pose(ox, oy, 0.005), size=Vector3(x=disc, y=disc, z=0.01),
                                  bottom_scale=1.0, top_scale=1.0, color=DISC)]))
            shadow = shadow_polygon(bs, ox, oy, o["radius_m"], self.reach_m)
            triangles = [] if shadow is None else [TriangleListPrimitive(
                pose=_pose(0.0, 0.0), points=_points([shadow[0], shadow[1], shadow[2],
                                                      shadow[0], shadow[2], shadow[3]], 0.002),
                color=SHADOW)]
            out.append(entity(f"shadow/{o['id']}", triangles=triangles))
        link, tx = produced.get(p.CHANNEL_LINK), produced.get(p.CHANNEL_TX)
        if link is not None:
            power = tx["tx_power_W"] if tx is not None else 0.0
            # Thickness grows with log10 of the power: 1 mW thin, 1 W medium, 1 kW thick.
            thickness = 0.02 + 0.02 * max(0.0, math.log10(max(power, 1e-3)) + 3.0)
            out.append(entity("line_of_sight", lines=[_line(
                [(bs[0], bs[1]), (r["x_m"], r["y_m"])], LOS_GREEN if link["los"] else NLOS_RED,
                thickness, z=0.3)]))
        command = produced.get(p.PLANNER_COMMAND)
        if command is not None and command["plan"]:
            out.append(entity("plan", lines=[_line([tuple(q) for q in command["plan"]],
                                                   Color(r=0.6, g=0.2, b=0.8, a=0.9), 0.03, z=0.05)]))
        return out
