"""Lockstep runs: the cycle order, determinism, and multi-process runs over Zenoh.

Process tests start real service processes (as `cosim run` does) on loopback with a free
port, and check that every process they started is gone afterwards.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from orchestrator.inprocess import run_inprocess
from orchestrator.lockstep import Lockstep, RunError
from orchestrator.recorder import Recorder, read_messages, read_metadata
from orchestrator.scenario import load_scenario
from services import dataflow
from services import protocol as p
from tests.helpers import deterministic_messages, wait_for_trace

SUMMARY_KEYS = {"scenario", "method", "seed", "steps", "duration_s", "reached_goal",
                "motion_energy_J", "comm_energy_J", "total_energy_J", "lost_Mb", "max_buffer_Mb",
                "min_buffer_Mb", "power_violations", "max_tx_power_W", "nlos_steps",
                "nlos_tx_steps", "min_clearance_m", "collisions", "cbf_interventions", "solve_ms",
                "deadline_misses", "final_buffer_Mb", "drain_energy_J"}


def _steps_in_file_order(path, run_id):
    order: dict[int, list[str]] = {}
    for key, _t, msg in read_messages(path):
        order.setdefault(msg["step"], []).append(p.topic_of(run_id, key))
    return order


def test_in_process_cycle_order(short_scenario_file):
    scenario, _ = load_scenario(short_scenario_file(duration=1.0))
    run = run_inprocess(scenario)
    by_step: dict[int, list[str]] = {}
    for topic, msg in run.messages:
        by_step.setdefault(msg["step"], []).append(topic)
    assert sorted(by_step) == list(range(11))
    for step, topics in by_step.items():
        assert tuple(topics) == dataflow.cycle().order, step
    # The world applies step k's filtered command: x_{k+1} follows from safety/command_k.
    states = [m for t, m in run.messages if t == p.WORLD_STATE]
    safe = [m for t, m in run.messages if t == p.SAFETY_COMMAND]
    assert states[1]["last_command"] == {k: safe[0][k] for k in ("v_mps", "omega_radps", "rate_Mbps")}


def test_multiprocess_runs_are_deterministic_and_ordered(short_scenario_file, tmp_path,
                                                         no_leftover_processes):
    path = short_scenario_file(seed=7, duration=2.0)
    scenario, _ = load_scenario(path)
    text = path.read_text()
    a = Lockstep(scenario, text, tmp_path / "a", run_id="det-a").run()
    b = Lockstep(scenario, text, tmp_path / "b", run_id="det-b").run()
    other_seed, _ = load_scenario(path, [("seed", 8)])
    c = Lockstep(other_seed, text, tmp_path / "c", run_id="det-c").run()

    msgs_a = deterministic_messages(a.trace_path, "det-a")
    assert len(msgs_a) == 21 * len([t for t in dataflow.cycle().order if not p.is_stats(t)])
    assert msgs_a == deterministic_messages(b.trace_path, "det-b")

    # Another seed: other fading (and obstacle noise), so other link messages.
    fading = lambda run, rid: [m["fading_dB"] for t, _, m in deterministic_messages(run.trace_path, rid)
                               if t == p.CHANNEL_LINK]
    assert fading(a, "det-a") != fading(c, "det-c")

    # `cosim trace digest` says the same: a and b agree, c differs.
    digest = subprocess.run([sys.executable, "-m", "cosim.cli", "trace", "digest", str(tmp_path)],
                            capture_output=True, text=True, check=True).stdout.split("\n")
    rows = {line.split()[2]: line.split()[:2] for line in digest if line}
    assert rows["a"] == rows["b"] != rows["c"] and rows["a"][1] == str(len(msgs_a)), rows

    # Within each step the messages come in the documented cycle order, log_time = t_s.
    for step, topics in _steps_in_file_order(a.trace_path, "det-a").items():
        assert tuple(topics) == dataflow.cycle().order + (p.ORCHESTRATOR_STATS,), step
    assert all(t == round(m["t_s"] * 1e9) for _, t, m in msgs_a)

    # The transport changes nothing: the in-process cycle gives the same messages.
    inproc = [(t, round(m["t_s"] * 1e9), m) for t, m in run_inprocess(scenario).messages
              if not p.is_stats(t)]
    assert json.loads(json.dumps(inproc)) == json.loads(json.dumps(msgs_a))

    meta = read_metadata(a.trace_path)
    assert meta["scenario"]["toml"] == text
    assert json.loads(meta["scenario"]["resolved_json"])["seed"] == 7
    assert meta["versions"]["eclipse-zenoh"] and meta["versions"]["casadi"]
    assert meta["run"]["run_id"] == "det-a"
    assert SUMMARY_KEYS <= set(json.loads((tmp_path / "a" / "summary.json").read_text()))


def test_cosim_run_command(short_scenario_file, tmp_path, no_leftover_processes):
    path = short_scenario_file(duration=1.0)
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(path),
                           "--method", "motion_baseline", "--seed", "3", "--out", str(out)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["method"] == "motion_baseline" and summary["seed"] == 3
    assert summary["steps"] == 10
    assert "short / motion_baseline / seed 3" in proc.stdout
    # The trace holds every step, 0..10 (10 applied, the last recorded whole).
    recorded = deterministic_messages(out / "trace.mcap", summary["run_id"])
    assert sorted({m["step"] for _t, _lt, m in recorded}) == list(range(11))


@pytest.mark.parametrize("victim, sig", [("planner", signal.SIGSTOP), ("world", signal.SIGKILL)])
def test_a_service_that_stops_answering_ends_the_run_naming_it(short_scenario_file, tmp_path,
                                                                victim, sig, no_leftover_processes):
    scenario, _ = load_scenario(short_scenario_file(duration=5.0),
                                [("orchestrator.step_timeout_s", 2.0)])
    run = None

    def strike(step, _produced):
        if step == 3:
            os.kill(run.procs[victim].pid, sig)

    run = Lockstep(scenario, "", tmp_path / "fault", progress=strike)
    with pytest.raises(RunError, match=f"'?{victim}'?"):
        run.run()
    assert all(proc.poll() is not None for proc in run.procs.values())
    # Everything recorded before the fault is readable.
    steps = {m["step"] for _, _, m in read_messages(tmp_path / "fault" / "trace.mcap")}
    assert {0, 1, 2, 3} <= steps


def test_services_started_by_hand(short_scenario_file, tmp_path, no_leftover_processes):
    """`cosim service NAME --run-id ID --endpoint ... --secret-file F` started by hand joins a run."""
    from orchestrator.lockstep import free_port
    from services.runtime import write_secret_file
    scenario, _ = load_scenario(short_scenario_file(duration=0.5))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    secret_file = tmp_path / "run.secret"
    write_secret_file(secret_file)
    services = [subprocess.Popen([sys.executable, "-m", "cosim.cli", "service", name,
                                  "--run-id", "by-hand", "--endpoint", endpoint,
                                  "--secret-file", str(secret_file)],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                for name in p.SERVICES]
    try:
        result = Lockstep(scenario, "", tmp_path / "hand", run_id="by-hand", port=port,
                          spawn_services=False, secret_file=secret_file).run()
        assert result.summary["steps"] == 5
        for proc in services:   # they leave on the orchestrator's shutdown message
            assert proc.wait(timeout=10) == 0
    finally:
        for proc in services:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_one_service_started_by_hand_beside_the_runs_own(short_scenario_file, tmp_path,
                                                          no_leftover_processes):
    """external=("planner",) (`cosim run --external planner`): the run starts world, channel
    and safety itself and waits for the planner; the messages are those of a run that
    starts all four."""
    from orchestrator.lockstep import free_port
    from services.runtime import write_secret_file
    scenario, _ = load_scenario(short_scenario_file(duration=0.5))
    port = free_port()
    secret_file = tmp_path / "run.secret"
    write_secret_file(secret_file)
    planner = subprocess.Popen([sys.executable, "-m", "cosim.cli", "service", "planner",
                                "--run-id", "one-by-hand", "--endpoint", f"tcp/127.0.0.1:{port}",
                                "--secret-file", str(secret_file)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        run = Lockstep(scenario, "", tmp_path / "one", run_id="one-by-hand", port=port,
                       secret_file=secret_file, external=("planner",))
        run.run()
        assert sorted(run.procs) == ["channel", "safety", "world"]
        assert planner.wait(timeout=10) == 0
    finally:
        if planner.poll() is None:
            planner.kill()
            planner.wait()
    Lockstep(scenario, "", tmp_path / "all", run_id="all-spawned").run()
    assert (deterministic_messages(tmp_path / "one" / "trace.mcap", "one-by-hand")
            == deterministic_messages(tmp_path / "all" / "trace.mcap", "all-spawned"))
    with pytest.raises(ValueError, match="the services are"):
        Lockstep(scenario, "", tmp_path / "x", external=("planer",))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupting_cosim_run_leaves_a_readable_trace_and_no_process(short_scenario_file, tmp_path,
                                                                       sig, no_leftover_processes):
    path = short_scenario_file(duration=30.0)
    out = tmp_path / "int"
    proc = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(path), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    trace = out / "trace.mcap"
    wait_for_trace(trace, proc)
    children = [c for c in _descendants(proc.pid)]
    assert len(children) >= 4
    proc.send_signal(sig)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted by" in err and "readable" in err
    steps = sorted({m["step"] for _, _, m in read_messages(trace)})
    assert steps and steps == list(range(steps[-1] + 1))
    fault = json.loads((out / "fault.json").read_text())
    assert fault["kind"] == "interrupted"
    for pid in children:
        assert not _alive(pid), pid


def _descendants(pid):
    from tests.conftest import _children_of
    return _children_of(pid)


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_killed_orchestrator_trace_is_recovered_and_services_leave(short_scenario_file, tmp_path,
                                                                   no_leftover_processes):
    """SIGKILL to `cosim run`: the services notice (liveliness) and exit; the trace opens with
    the official mcap reader as it is, every step up to the last completed one, and `cosim
    trace recover` rewrites it with a summary section."""
    from orchestrator.recorder import recover
    path = short_scenario_file(duration=30.0)
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(path), "--out", str(out),
                             "--quiet"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    trace = out / "trace.mcap"
    wait_for_trace(trace, proc)
    services = _descendants(proc.pid)
    proc.kill()
    proc.wait()
    from mcap.reader import make_reader
    with open(trace, "rb") as f:             # the official reader, as the file is
        as_left = [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()]
    left_steps = sorted({json.loads(data)["step"] for topic, _, data in as_left
                         if p.topic_of_trace(topic)})   # the protocol channels (JSON)
    assert left_steps and left_steps == list(range(left_steps[-1] + 1))
    assert read_metadata(trace)["scenario"]["toml"] == path.read_text()
    counts = recover(trace, tmp_path / "recovered.mcap")
    assert counts["messages"] == len(as_left) and counts["metadata"] >= 2 and counts["clean_end"]
    cli = subprocess.run([sys.executable, "-m", "cosim.cli", "trace", "recover", str(trace),
                          "--out", str(tmp_path / "cli.mcap")], capture_output=True, text=True, timeout=60)
    assert cli.returncode == 0 and f"{counts['messages']} messages" in cli.stdout
    assert list(read_messages(tmp_path / "cli.mcap")) == list(read_messages(tmp_path / "recovered.mcap"))
    msgs = list(read_messages(tmp_path / "recovered.mcap"))   # the protocol's (the view aside)
    assert len(msgs) == sum(1 for topic, _, _ in as_left if p.topic_of_trace(topic))
    steps = sorted({m["step"] for _, _, m in msgs})
    assert steps == list(range(steps[-1] + 1))
    assert read_metadata(tmp_path / "recovered.mcap")["scenario"]["toml"] == path.read_text()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(_alive(pid) for pid in services):
        time.sleep(0.1)
    assert not [pid for pid in services if _alive(pid)], "services outlived their orchestrator"


def test_a_double_ctrl_c_exits_130_and_leaves_no_process(short_scenario_file, tmp_path,
                                                          no_leftover_processes):
    """Two SIGINTs back to back (Python may coalesce them into one; if the second lands during
    the clean shutdown, it forces the exit): either way exit 130 and no process left."""
    path = short_scenario_file(duration=30.0)
    out = tmp_path / "forced"
    proc = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(path), "--out", str(out),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    trace = out / "trace.mcap"
    wait_for_trace(trace, proc)
    children = _descendants(proc.pid)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_alive(pid) for pid in children):
        time.sleep(0.05)
    assert not [pid for pid in children if _alive(pid)]
    # However it ended (a clean close, or the forced exit), the trace opens as it is.
    steps = sorted({m["step"] for _, _, m in read_messages(trace)})
    assert steps and steps == list(range(steps[-1] + 1))


def test_held_recorder_writes_nothing_until_released_and_close_loses_nothing(tmp_path):
    """hold() keeps the writer thread idle (the orchestrator holds it while it relays the
    start of a step); release() lets it write; close() of a held recorder still writes
    every message handed over."""
    def message(step):
        return p.make(p.TICK, step, step * 0.1, {})

    path = tmp_path / "t.mcap"
    rec = Recorder(path, "run", "", {}, {})
    rec.hold()
    rec.write(p.TICK, message(0))
    rec.flush()
    time.sleep(0.3)
    assert rec._jobs.qsize() >= 1          # still waiting: the thread did not take it on
    rec.release()
    deadline = time.monotonic() + 5
    while rec._jobs.qsize() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rec._jobs.qsize() == 0
    rec.hold()
    rec.write(p.TICK, message(1))
    rec.close()                            # held: close releases and drains
    assert [m["step"] for _, _, m in read_messages(path)] == [0, 1]


def test_a_trace_opens_from_the_moment_it_exists_and_a_planted_symlink_is_not_followed(tmp_path):
    """The recorder writes under a fresh name and renames it into place once its header is
    on disk: trace.mcap never exists empty (a batch worker stopped between the open and the
    first step left a file no reader opens), and a symlink planted at the trace's path is
    replaced, its target left as it was."""
    target = tmp_path / "precious.txt"
    target.write_text("keep me\n")
    path = tmp_path / "trace.mcap"
    path.symlink_to(target)
    rec = Recorder(path, "run-1", "seed = 1\n", {}, {})
    try:
        assert not path.is_symlink()
        # Before any step: it opens, with the run's metadata, and nothing else is left beside it.
        assert read_metadata(path)["run"]["run_id"] == "run-1"
        assert list(read_messages(path)) == []
        assert sorted(q.name for q in tmp_path.iterdir()) == ["precious.txt", "trace.mcap"]
        rec.write(p.TICK, p.make(p.TICK, 0, 0.0, {}))
    finally:
        rec.close()
    assert target.read_text() == "keep me\n"
    assert [m["step"] for _, _, m in read_messages(path)] == [0]
