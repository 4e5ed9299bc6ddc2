"""The Foxglove view of a run (issue 16): scene and series channels in every trace, decoded
with the schemas the foxglove-sdk package ships, checked against the run's own messages;
the shipped layout names only topics a trace has; `cosim trace info`."""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from orchestrator import scene
from orchestrator.lockstep import Lockstep
from orchestrator.recorder import read_messages
from orchestrator.scenario import load_scenario
from services import protocol as p
from services.channel.model import line_of_sight
from services.types import Obstacle
from tests.helpers import REPO, SCENARIOS

LAYOUT = REPO / "docs" / "foxglove" / "cosim-layout.json"


def _inside(poly, x, y) -> bool:
    """Point in a convex polygon given in either orientation."""
    signs = set()
    for (ax, ay), (bx, by) in zip(poly, poly[1:] + poly[:1]):
        cross = (bx - ax) * (y - ay) - (by - ay) * (x - ax)
        if abs(cross) > 1e-12:
            signs.add(cross > 0)
    return len(signs) <= 1


def test_the_drawn_shadow_is_where_the_channel_says_nlos():
    """Random people and base stations: a point beyond the person (farther from the base
    station than the tangent points) is inside the drawn shadow exactly when the channel
    model finds its line of sight blocked by that person."""
    rng = random.Random(5)
    checked = 0
    for _ in range(200):
        bs = (rng.uniform(-2, 2), rng.uniform(-2, 2))
        cx, cy, radius = rng.uniform(3, 8), rng.uniform(3, 8), rng.uniform(0.1, 0.6)
        poly = scene.shadow_polygon(bs, cx, cy, radius, reach_m=30.0)
        d = math.hypot(cx - bs[0], cy - bs[1])
        for _ in range(20):
            x, y = cx + rng.uniform(-3, 3), cy + rng.uniform(-3, 3)
            if math.hypot(x - bs[0], y - bs[1]) < d + radius or math.hypot(x - cx, y - cy) < radius:
                continue   # the shadow is drawn from the chord on; the disc itself is drawn apart
            blocked = not line_of_sight(x, y, bs, [Obstacle(0, cx, cy, 0.0, 0.0, radius)])
            assert _inside(poly, x, y) == blocked, (bs, cx, cy, radius, x, y)
            checked += 1
    assert checked > 1000
    assert scene.shadow_polygon((0.0, 0.0), 0.1, 0.0, 0.5, 10.0) is None   # base station inside


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """What `cosim run scenarios/scenario1.toml --seed 2` writes (the whole mission)."""
    root = tmp_path_factory.mktemp("scene")
    path = SCENARIOS / "scenario1.toml"
    scenario, _ = load_scenario(path, [("seed", 2)])
    result = Lockstep(scenario, path.read_text(), root / "run", run_id="scene").run()
    assert result.summary["reached_goal"]
    return scenario, result


def test_every_scene_channel_decodes_with_the_sdk_schema_and_matches_the_run(recorded):
    scenario, result = recorded
    steps: dict[int, dict[str, dict]] = {}
    for key, _t, m in read_messages(result.trace_path):
        steps.setdefault(m["step"], {})[p.topic_of("scene", key)] = m
    decoded: dict[str, list] = {}
    with open(result.trace_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for topic, schema_name in scene.TOPICS.items():
            assert names[topic] == schema_name, topic
        protobuf_topics = [t for t in scene.TOPICS if t != scene.SERIES]
        for _schema, channel, message, obj in reader.iter_decoded_messages(topics=protobuf_topics):
            decoded.setdefault(channel.topic, []).append((message.log_time, obj))
    n = len(steps)
    assert len(decoded[scene.SCENE]) == len(decoded[scene.TF]) == n
    assert len(decoded[scene.ROBOT_PATH]) == len([k for k in steps if k % scene.PATH_EVERY == 0])
    for log_time, update in decoded[scene.SCENE]:
        k = round(log_time / 1e9 / scenario.dt_s)
        state, link = steps[k][p.WORLD_STATE], steps[k][p.CHANNEL_LINK]
        entities = {e.id: e for e in update.entities}
        people = [f"person/{o['id']}" for o in state["obstacles"]]
        assert {"workspace", "base_station", "reference", "goal", "robot", "line_of_sight",
                "plan", *people, *(f"shadow/{o['id']}" for o in state["obstacles"])} == set(entities)
        robot = entities["robot"].cubes[0].pose.position
        assert (robot.x, robot.y) == pytest.approx((state["robot"]["x_m"], state["robot"]["y_m"]))
        los_line = entities["line_of_sight"].lines[0]
        assert (los_line.color.g > los_line.color.r) == link["los"]
        person = entities[people[0]].cylinders[0].pose.position
        assert (person.x, person.y) == pytest.approx((state["obstacles"][0]["x_m"], state["obstacles"][0]["y_m"]))
        plan = [c for q in entities["plan"].lines[0].points for c in (q.x, q.y)]
        assert plan == pytest.approx([c for q in steps[k][p.PLANNER_COMMAND]["plan"] for c in q])
        stamp = update.entities[0].timestamp   # google.protobuf.Timestamp
        assert stamp.seconds * 10**9 + stamp.nanos == log_time


def test_the_series_follow_the_run_and_end_at_the_summary_energy(recorded):
    scenario, result = recorded
    series, buffers = [], []
    with open(result.trace_path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(topics=[scene.SERIES]):
            assert schema.name == "cosim.Series" and schema.encoding == "jsonschema"
            properties = json.loads(schema.data)["properties"]
            row = json.loads(message.data)
            assert set(row) == set(properties) == set(scene.SERIES_FIELDS)
            series.append(row)
    buffers = [m["buffer_Mb"] for k, _t, m in read_messages(result.trace_path) if k.endswith(p.WORLD_STATE)]
    assert [row["buffer_Mb"] for row in series] == buffers
    assert series[0]["total_energy_J"] == 0.0
    assert series[-1]["total_energy_J"] == pytest.approx(result.summary["total_energy_J"], rel=1e-9)
    assert series[-1]["comm_energy_J"] == pytest.approx(result.summary["comm_energy_J"], rel=1e-9)
    assert all(b["total_energy_J"] >= a["total_energy_J"] for a, b in zip(series, series[1:]))


def test_the_shipped_layout_names_only_topics_a_trace_has(recorded):
    _scenario, result = recorded
    with open(result.trace_path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    layout = json.loads(LAYOUT.read_text())
    named = set()
    for panel_id, config in layout["configById"].items():
        named |= set(config.get("topics", {}))
        named |= {path["value"].split(".", 1)[0] for path in config.get("paths", [])}
        fields = {path["value"].split(".", 1)[1] for path in config.get("paths", [])}
        assert fields <= set(scene.SERIES_FIELDS), (panel_id, fields)
    assert named and named <= topics, named - topics
    assert named <= set(scene.TOPICS)   # stable names: no run id in them

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])
    assert sorted(panels(layout["layout"])) == sorted(layout["configById"])


def test_cosim_trace_info_reports_the_file_and_the_outcome(recorded):
    _scenario, result = recorded
    done = subprocess.run([sys.executable, "-m", "cosim.cli", "trace", "info", str(result.out_dir),
                           "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    info = json.loads(done.stdout)
    assert info["steps"] == result.summary["steps"] + 1 and info["run"]["run_id"] == "scene"
    assert info["scenario"] == {"name": "scenario1", "seed": 2, "method": "proposed"}
    assert info["versions"]["foxglove-sdk"] and info["versions"]["protocol"] == str(p.PROTOCOL_VERSION)
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    assert counts["/cosim/world/state"] == counts[scene.SCENE] == info["steps"]
    for key in ("total_energy_J", "motion_energy_J", "lost_Mb", "collisions", "reached_goal", "sent_Mb"):
        assert info["outcome"][key] == result.summary[key], key
    text = subprocess.run([sys.executable, "-m", "cosim.cli", "trace", "info", str(result.trace_path)],
                          capture_output=True, text=True, timeout=120)
    assert text.returncode == 0 and "outcome (from the trace alone)" in text.stdout
    assert "foxglove.SceneUpdate" in text.stdout
    bad = subprocess.run([sys.executable, "-m", "cosim.cli", "trace", "info", str(LAYOUT)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "not a readable trace" in bad.stderr
