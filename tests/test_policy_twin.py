"""A clip run written from its report twin is the clip run (experiments/policy_twin.py)."""

from __future__ import annotations

import json

import pytest
from mcap.reader import make_reader

from experiments import policy_twin
from experiments.batch import RunSpec, execute
from orchestrator.recorder import deterministic_digest, read_metadata
from orchestrator.scenario import load_scenario
from services import protocol as p

# Measured per run, not results: they differ between any two runs of the same scenario.
TIMING = {"solve_ms", "qp_ms", "cycle_ms", "deadline_misses", "run_id", "wall_s", "reused",
          "derived_from", "out_dir"}


def _view_messages(trace):
    """(topic, log time, bytes) of the Foxglove view channels (not protocol messages)."""
    with open(trace, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _s, c, m in make_reader(f).iter_messages()
                if p.topic_of_trace(c.topic) is None]


def _spec(path, policy, out, twin="", extra=()):
    return RunSpec(str(path), (*extra, ("planner.method", "proposed"),
                               ("channel.power_policy", policy)), str(out), policy_twin=twin)


@pytest.mark.process
def test_a_clip_run_from_its_twin_is_the_clip_run(short_scenario_file, tmp_path, no_leftover_processes):
    path = short_scenario_file(duration=1.5)
    report_dir = tmp_path / "report"
    report, derived, ran = execute([
        _spec(path, "report", report_dir),
        _spec(path, "clip", tmp_path / "derived", twin=str(report_dir)),
        _spec(path, "clip", tmp_path / "ran")], jobs=1)
    assert report["status"] == derived["status"] == ran["status"] == "ok"
    assert report["sent_Mb"] > 0 and report["power_violations"] == 0
    assert derived["derived_from"] == str(report_dir) and "derived_from" not in ran
    # The same messages, byte for byte, and the same Foxglove view, as the run it replaces.
    assert deterministic_digest(tmp_path / "derived" / "trace.mcap") == \
        deterministic_digest(tmp_path / "ran" / "trace.mcap")
    assert _view_messages(tmp_path / "derived" / "trace.mcap") == \
        _view_messages(tmp_path / "ran" / "trace.mcap")
    assert {k: v for k, v in derived.items() if k not in TIMING} == \
        {k: v for k, v in ran.items() if k not in TIMING}
    # Its trace records its own scenario (clip) and names the twin.
    meta = read_metadata(tmp_path / "derived" / "trace.mcap")
    assert json.loads(meta["scenario"]["resolved_json"])["channel"]["power_policy"] == "clip"
    assert meta["run"]["derived_from"] == str(report_dir / "trace.mcap")
    assert derived["power_policy"] == "clip" and derived["run_key"] == ran["run_key"] != report["run_key"]


@pytest.mark.process
def test_a_twin_that_met_the_power_limit_gives_nothing(short_scenario_file, tmp_path, no_leftover_processes):
    path = short_scenario_file(duration=1.0)
    tiny = (("channel.p_max_W", 1e-7),)   # every transmission needs more
    report_dir = tmp_path / "report"
    report, clip = execute([_spec(path, "report", report_dir, extra=tiny),
                            _spec(path, "clip", tmp_path / "clip", twin=str(report_dir), extra=tiny)],
                           jobs=1)
    assert report["power_violations"] > 0
    assert not policy_twin.limit_never_bound(report_dir / "trace.mcap")
    assert clip["status"] == "ok" and "derived_from" not in clip
    assert clip["sent_Mb"] < report["sent_Mb"]   # the clip really ran: it sent less
    assert "derived_from" not in read_metadata(tmp_path / "clip" / "trace.mcap")["run"]


@pytest.mark.process
def test_a_damaged_twin_trace_means_the_clip_run_is_run(short_scenario_file, tmp_path, no_leftover_processes):
    path = short_scenario_file(duration=0.5)
    report_dir = tmp_path / "report"
    (report,) = execute([_spec(path, "report", report_dir)], jobs=1)
    trace = report_dir / "trace.mcap"
    trace.write_bytes(trace.read_bytes()[:2000])   # the summary still says it finished
    (clip,) = execute([_spec(path, "clip", tmp_path / "clip", twin=str(report_dir))], jobs=1)
    assert report["status"] == clip["status"] == "ok" and "derived_from" not in clip
    assert clip["steps"] == report["steps"]


def test_only_a_clip_run_in_lockstep_that_reads_the_policy_in_the_channel_alone_is_derived(
        short_scenario_file):
    path = short_scenario_file()
    sc = lambda *o: load_scenario(path, [("channel.power_policy", "clip"), *o])[0]  # noqa: E731
    assert policy_twin.can_derive(sc())
    assert policy_twin.can_derive(sc(("planner.method", "best_fixed_rate")))
    assert not policy_twin.can_derive(sc(("planner.method", "offline_optimum")))   # models the clip
    assert not policy_twin.can_derive(sc(("orchestrator.realtime", True)))
    assert not policy_twin.can_derive(load_scenario(path)[0])                       # report
    assert policy_twin.twin_overrides((("seed", 2), ("channel.power_policy", "clip"))) == \
        (("seed", 2), ("channel.power_policy", "report"))


def test_a_run_that_takes_from_another_starts_after_it():
    from experiments.batch import _Order
    run = lambda name, twin="", targets="": RunSpec("s.toml", (), name, policy_twin=twin,  # noqa: E731
                                                    targets_from=targets)
    specs = [run("report-1"), run("report-2"), run("clip-1", twin="report-1"),
             run("clip-2", twin="report-2"), run("offline-1", targets="report-1"), run("other")]
    order = _Order(specs)
    assert order.next(running=[]) == 0
    assert order.next(running=[0]) == 1
    assert order.next(running=[0, 1]) == 5          # the clip and offline runs wait for theirs
    assert order.next(running=[0, 5]) == 3          # report-2 has finished: clip-2
    assert order.next(running=[0, 3]) is None       # everything left waits for report-1
    assert order.next(running=[3]) == 2
    assert order.next(running=[3, 2]) == 4
    assert order.next(running=[]) is None


def test_the_policy_is_read_where_can_derive_expects():
    """A tripwire: can_derive rests on the policy being read by the channel's transmit rule
    and offline_optimum's problem alone. A new reader must be added to can_derive."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    readers = {str(path.relative_to(root)) for path in (root / "services").rglob("*.py")
               if "power_policy" in path.read_text(encoding="utf-8")}
    assert readers == {"services/settings.py", "services/channel/model.py",
                       "services/planner/offline.py"}, readers
