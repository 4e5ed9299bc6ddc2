"""The registry of planner methods (services/methods.py) and the plugin example
(examples/custom_planner), installed and run as a user would."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from experiments import plots
from orchestrator.inprocess import run_inprocess
from orchestrator.scenario import load_scenario
from services import methods
from services.settings import DEFAULT_METHODS, METHODS, ScenarioError
from tests.helpers import REPO, SCENARIOS

EXAMPLE = REPO / "examples" / "custom_planner"


def _env(*paths) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*map(str, paths), env.get("PYTHONPATH", "")])
    return env


def _cosim(*args, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "cosim.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=REPO)


def test_every_built_in_has_a_label_a_colour_and_a_role_of_its_own():
    built_in = [methods.method(m) for m in METHODS]
    assert [m.name for m in built_in] == list(methods.BUILT_IN_NAMES)
    assert len({m.label for m in built_in}) == len({m.colour for m in built_in}) == len(METHODS)
    assert all(m.role in methods.ROLES and m.source == "built-in" for m in built_in)
    assert {m: plots.METHOD_NAMES[m] for m in METHODS} == {m.name: m.label for m in built_in}
    assert set(plots.METHOD_COLOURS) == set(plots.METHOD_NAMES) >= set(METHODS)


def test_a_default_compare_runs_the_roles_not_a_tuples_order():
    assert methods.default_compare()[:len(DEFAULT_METHODS)] == list(DEFAULT_METHODS)
    assert "energy_nmpc" not in DEFAULT_METHODS and methods.method("energy_nmpc").role == "candidate"
    assert all(methods.method(m).role in methods.DEFAULT_COMPARE_ROLES for m in DEFAULT_METHODS)


@pytest.mark.parametrize("value, words", [
    ("no_such_method", "must be one of 'proposed'"),
    ("os:system", "standard-library module"),
    ("no_such_package.planner:Planner", "cannot import no_such_package.planner"),
    ("services.types:Command", "has no make_step"),
])
def test_an_unknown_method_is_an_error_that_names_the_known_ones(value, words):
    with pytest.raises(ScenarioError) as err:
        load_scenario(SCENARIOS / "scenario1.toml", [("planner.method", value)])
    assert err.value.key == "planner.method" and words in str(err.value)


def test_an_unknown_method_on_the_command_line_exits_2_and_lists_the_methods(tmp_path):
    proc = _cosim("run", SCENARIOS / "scenario1.toml", "--method", "no_such_method",
                  "--out", tmp_path / "r", timeout=60)
    assert proc.returncode == 2 and proc.stdout == ""
    assert all(f"'{m}'" in proc.stderr for m in METHODS)
    assert not (tmp_path / "r").exists()


def _example_copy(tmp_path):
    """The example's sources in a folder of their own (pip builds in the source tree)."""
    copy = tmp_path / "custom_planner"
    shutil.copytree(EXAMPLE, copy, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    return copy


def test_a_scenario_can_name_a_planner_class_and_the_run_records_where_it_came_from(monkeypatch, tmp_path):
    """planner.method = 'package.module:Class' (no installation): the example's class,
    importable from its folder, runs a whole mission in process."""
    monkeypatch.syspath_prepend(str(_example_copy(tmp_path)))
    target = "straight_planner:StraightLinePlanner"
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", [("planner.method", target), ("seed", 1)])
    summary = run_inprocess(sc).summary
    assert summary["reached_goal"] and summary["collisions"] == 0
    assert summary["method"] == target
    assert summary["method_source"] == {"name": target, "label": "straight line", "role": "candidate",
                                        "target": target, "source": "scenario",
                                        "package": "straight_planner", "version": ""}


def test_a_broken_plugin_is_listed_with_its_error_and_cannot_run(tmp_path):
    """An installed distribution whose entry point names a module that is not there."""
    dist = tmp_path / "site" / "broken_plugin-1.0.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[{methods.ENTRY_POINT_GROUP}]\nbroken = not_installed_module:Planner\n"
        "proposed = not_installed_module:Planner\n")
    env = _env(tmp_path / "site")
    listed = {m["name"]: m for m in json.loads(_cosim("methods", "--json", env=env, timeout=60).stdout)["methods"]}
    assert "cannot import not_installed_module" in listed["broken"]["error"]
    assert listed["proposed"]["source"] == "built-in"          # a plugin cannot replace a built-in
    assert "a built-in's name" in listed["proposed (broken-plugin)"]["error"]
    proc = _cosim("run", SCENARIOS / "scenario1.toml", "--method", "broken",
                  "--out", tmp_path / "r", env=env, timeout=60)
    assert proc.returncode == 2 and "cannot import not_installed_module" in proc.stderr


def test_the_installed_example_plugin_appears_and_compares_like_a_built_in(tmp_path, no_leftover_processes):
    """examples/custom_planner installed with pip (into a folder of its own, so the test
    environment stays as it was): `cosim methods` lists it from its entry point, and a
    compare runs it beside the proposed method and writes its rows under its name."""
    site = tmp_path / "site"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                          str(site), str(_example_copy(tmp_path))], capture_output=True, text=True,
                         timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = _env(site)
    listed = {m["name"]: m for m in json.loads(_cosim("methods", "--json", env=env, timeout=60).stdout)["methods"]}
    assert listed["straight_line"]["source"] == "entry point"
    assert (listed["straight_line"]["package"], listed["straight_line"]["version"]) == ("straight-planner", "0.1.0")
    assert listed["straight_line"]["label"] == "straight line" and "error" not in listed["straight_line"]
    out = tmp_path / "cmp"
    proc = _cosim("compare", SCENARIOS / "scenario1.toml", "--seeds", "1-2", "--methods", "proposed",
                  "straight_line", "--jobs", "2", "--out", out, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((out / "compare.json").read_text())
    mine = [r for r in data["runs"] if r["method"] == "straight_line"]
    assert len(mine) == 4 and all(r["status"] == "ok" and r["reached_goal"] for r in mine)
    assert data["reductions"]["straight_line"]["n"] == 2   # paired like a built-in baseline
    summary = json.loads((out / "runs" / "straight_line-report-s1" / "summary.json").read_text())
    assert summary["method_source"]["source"] == "entry point"
    assert summary["method_source"]["package"] == "straight-planner"
    assert "| proposed | straight_line |" in (out / "compare.md").read_text()


def test_the_external_planner_imports_nothing_of_the_project():
    """examples/external_planner/planner.py speaks the protocol with the standard library,
    zenoh and msgpack only."""
    import ast
    tree = ast.parse((REPO / "examples" / "external_planner" / "planner.py").read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom) and node.module and node.level == 0}
    assert imported - {"__future__"} <= set(sys.stdlib_module_names) | {"zenoh", "msgpack"}


def test_the_external_planner_reaches_the_goal_beside_the_runs_own_services(tmp_path, no_leftover_processes):
    """`cosim run --external planner` and examples/external_planner/planner.py, started as the
    README says, from a folder outside the repository: the run reaches the goal in Scenario 1
    and records that its planner was an external process."""
    from orchestrator.lockstep import free_port
    port, secret, out = free_port(), tmp_path / "run.secret", tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(SCENARIOS / "scenario1.toml"),
                            "--seed", "1", "--external", "planner", "--port", str(port),
                            "--run-id", "external-planner", "--secret-file", str(secret),
                            "--out", str(out)], cwd=tmp_path, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    planner = None
    try:
        deadline = time.monotonic() + 60
        while not secret.exists():   # the orchestrator writes it before it waits for the planner
            assert run.poll() is None and time.monotonic() < deadline, run.communicate()[1][-2000:]
            time.sleep(0.1)
        planner = subprocess.Popen([sys.executable, str(REPO / "examples" / "external_planner" / "planner.py"),
                                    "--run-id", "external-planner", "--endpoint", f"tcp/127.0.0.1:{port}",
                                    "--secret-file", str(secret)], cwd=tmp_path,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stdout, stderr = run.communicate(timeout=300)
        assert run.returncode == 0, stderr[-3000:]
        assert planner.wait(timeout=20) == 0, planner.communicate()[0][-2000:]
    finally:
        for proc in (run, planner):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reached_goal"] and summary["collisions"] == 0
    assert summary["external_services"] == ["planner"]
    assert "the planner was an external process" in stdout
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["channel.log", "safety.log", "world.log"]


def test_a_plugin_without_a_colour_gets_one_no_built_in_has():
    built_in = {methods.method(m).colour for m in METHODS}
    assert not built_in & set(methods.PLUGIN_COLOURS)


def test_a_channel_model_plugin_is_chosen_by_the_scenario_and_recorded(tmp_path, no_leftover_processes):
    """examples/custom_channel installed with pip: channel.kind = 'gilbert_elliott' runs, the
    chain blocks the link beyond the people's shadows, and the summary says that the
    planners' prediction does not model this channel."""
    site = tmp_path / "site"
    copy = tmp_path / "custom_channel"
    shutil.copytree(REPO / "examples" / "custom_channel", copy,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                          str(site), str(copy)], capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    env = _env(site)
    listed = {c["name"]: c for c in json.loads(_cosim("methods", "--json", env=env, timeout=60).stdout)["channels"]}
    assert listed["gilbert_elliott"]["source"] == "entry point" and not listed["gilbert_elliott"]["paper_prediction"]
    summaries = {}
    for kind in ("model", "gilbert_elliott"):
        out = tmp_path / kind
        proc = _cosim("run", SCENARIOS / "scenario2.toml", "--seed", "1", "--set", f"channel.kind={kind}",
                      "--out", out, env=env, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        summaries[kind] = json.loads((out / "summary.json").read_text())
    mine = summaries["gilbert_elliott"]
    assert mine["reached_goal"] and mine["channel_source"]["package"] == "gilbert-channel"
    assert mine["nlos_steps"] > summaries["model"]["nlos_steps"]
    assert summaries["model"]["channel_source"]["paper_prediction"]
    proc = _cosim("run", SCENARIOS / "scenario2.toml", "--set", "channel.kind=no_such_channel",
                  "--out", tmp_path / "x", env=env, timeout=60)
    assert proc.returncode == 2 and "'gilbert_elliott'" in proc.stderr


def test_an_obstacle_motion_plugin_moves_the_people_and_the_run_records_it(tmp_path, monkeypatch):
    """obstacle_motion = 'package.module:Class': a motion in which nobody moves; the world
    applies it, the clairvoyant reference's trajectories follow it, and the summary says
    where it came from."""
    (tmp_path / "still_people.py").write_text(
        "from services.world.motion import RandomWalkMotion\n\n\n"
        "class StandStill(RandomWalkMotion):\n"
        "    \"\"\"nobody moves\"\"\"\n\n"
        "    def advance(self, obstacles, next_step):\n"
        "        return obstacles\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    from services.planner.offline import obstacle_trajectories
    target = "still_people:StandStill"
    sc, _ = load_scenario(SCENARIOS / "scenario2.toml", [("obstacle_motion", target), ("seed", 1),
                                                        ("max_duration_s", 2.0)])
    run = run_inprocess(sc)
    states = [m for topic, m in run.messages if topic == "world/state"]
    assert len(states) > 10 and all(s["obstacles"] == states[0]["obstacles"] for s in states)
    assert all(traj == obstacle_trajectories(sc, 0)[0] for traj in obstacle_trajectories(sc, 5))
    assert run.summary["obstacle_motion_source"]["source"] == "scenario"
    assert run.summary["obstacle_motion_source"]["description"] == "nobody moves"
    with pytest.raises(ScenarioError, match="'random_walk'"):
        load_scenario(SCENARIOS / "scenario2.toml", [("obstacle_motion", "no_such_motion")])
