"""The wire protocol: keys, schemas, validation; the component contracts agree with it."""

import math
import re
import subprocess
import sys

import msgpack
import pytest

from services import dataflow
from services import protocol as p
from services.registry import component_class
from services.component import Component, Reaction, Scheduler


def _state(**changes):
    body = {"robot": {"x_m": 1.0, "y_m": 2.0, "theta_rad": 0.0}, "buffer_Mb": 400.0,
            "lost_Mb": 0.0, "sent_Mb": 0.0,
            "last_command": {"v_mps": 0.0, "omega_radps": 0.0, "rate_Mbps": 500.0},
            "obstacles": [{"id": 0, "x_m": 3.0, "y_m": 3.0, "vx_mps": 0.0, "vy_mps": 0.2,
                           "radius_m": 0.25}]}
    body.update(changes)
    return p.make(p.WORLD_STATE, 3, 0.3, body)


def test_round_trip():
    msg = _state()
    assert p.decode(p.WORLD_STATE, p.encode(msg)) == msg
    assert p.key("run-1", p.WORLD_STATE) == "cosim/run-1/world/state"
    assert p.topic_of("run-1", "cosim/run-1/channel/tx") == "channel/tx"


@pytest.mark.parametrize("payload", [b"\xc1", b"", b"not msgpack at all \xff\xfe",
                                     msgpack.packb([1, 2, 3]), msgpack.packb({1: 2})])
def test_junk_is_rejected(payload):
    with pytest.raises(p.ProtocolError):
        p.decode(p.WORLD_STATE, payload)


@pytest.mark.parametrize("mutate", [
    lambda m: m.pop("buffer_Mb"),                              # missing field
    lambda m: m.update(extra=1),                               # unknown field
    lambda m: m.update(buffer_Mb="400"),                       # wrong type
    lambda m: m.update(buffer_Mb=math.nan),                    # NaN
    lambda m: m.update(buffer_Mb=math.inf),                    # inf
    lambda m: m.update(buffer_Mb=-1.0),                        # out of range
    lambda m: m["robot"].update(x_m=True),                     # bool is not a number
    lambda m: m.update(v=p.PROTOCOL_VERSION + 1),              # other protocol version
    lambda m: m.update(step=-1),                               # negative step
    lambda m: m["obstacles"][0].pop("id"),                     # nested missing field
])
def test_bad_messages_are_rejected(mutate):
    msg = _state()
    mutate(msg)
    with pytest.raises(p.ProtocolError):
        p.decode(p.WORLD_STATE, msgpack.packb(msg))


@pytest.mark.parametrize("mutate, said", [
    (lambda m: m["obstacles"][0].pop("id"), "obstacles[0]: missing field(s) id"),
    (lambda m: m["robot"].update(x_m=True), "robot.x_m: expected a number, got bool"),
    (lambda m: m.update(extra=1), "message: unknown field(s) extra"),
    (lambda m: m.update(buffer_Mb=-1.0), "buffer_Mb: -1.0 outside [0.0, 1000000000.0]"),
    (lambda m: m["obstacles"].append(7), "obstacles[1]: expected a map, got int"),
])
def test_a_rejection_names_the_field(mutate, said):
    msg = _state()
    mutate(msg)
    with pytest.raises(p.ProtocolError) as refused:
        p.decode(p.WORLD_STATE, msgpack.packb(msg))
    assert str(refused.value) == f"{p.WORLD_STATE}: {said}"


def test_plan_lists_are_checked_item_by_item():
    """The plan's numeric lists go through a fast path; it must refuse what the item check
    refuses (a bool, a NaN, a value out of range, a pair of the wrong length) and name it,
    and accept numpy's floats, as the item check does."""
    import numpy as np
    good = {"v_mps": 0.5, "omega_radps": 0.0, "rate_Mbps": 100.0,
            "plan": [[0.0, 1.0], [np.float64(0.1), 1.0]], "plan_v_mps": [0.5, np.float64(0.4)],
            "plan_omega_radps": [0.0, 0.0], "plan_rate_Mbps": [100.0, 90], "plan_buffer_Mb": [1.0],
            "solver_ok": True}
    assert p.make(p.PLANNER_COMMAND, 1, 0.1, good)["plan_rate_Mbps"] == [100.0, 90]
    for field, bad, said in [("plan", [[0.0, 1.0], [2.0, True]], "plan[1][1]: expected a number, got bool"),
                             ("plan", [[0.0, 1.0], [2.0]], "plan[1]: expected a list of 2 items"),
                             ("plan_v_mps", [0.5, math.nan], "plan_v_mps[1]: nan is not finite"),
                             ("plan_rate_Mbps", [1.0, -2.0], "plan_rate_Mbps[1]: -2.0 outside"),
                             ("plan_v_mps", [0.5, "1"], "plan_v_mps[1]: expected a number, got str")]:
        with pytest.raises(p.ProtocolError, match=re.escape(said)):
            p.make(p.PLANNER_COMMAND, 1, 0.1, {**good, field: bad})


@pytest.mark.parametrize("topic, field", [(p.PLANNER_STATS, "solve_ms"), (p.SAFETY_STATS, "qp_ms"),
                                          (p.bus_stats("world"), "compute_ms"),
                                          (p.ORCHESTRATOR_STATS, "cycle_ms")])
def test_wall_clock_figures_have_a_physical_range(topic, field):
    """A stranger's planner/stats with solve_ms = 1e300 once crashed the orchestrator, which
    derives slack_ms from it (issue 15): such a value is now refused where it is decoded."""
    good = {"solve_ms": 12.0, "iterations": 3, "status": "ok"} if topic == p.PLANNER_STATS else \
        {"qp_ms": 1.0, "status": "ok"} if topic == p.SAFETY_STATS else \
        {"compute_ms": 1.0, "rejected_total": 0, "rejected_by_topic": []} if topic != p.ORCHESTRATOR_STATS else \
        {"cycle_ms": 9.0, "wait_ms": 1.0, "overhead_ms": 0.5, "slack_ms": 90.0}
    assert p.decode(topic, p.encode(p.make(topic, 2, 0.2, good)))[field] == good[field]
    for value in (1e300, p.WALL_LIMIT_MS * 1.01, -1.0):
        msg = p.make(topic, 2, 0.2, {**good, field: 1.0})
        msg[field] = value
        with pytest.raises(p.ProtocolError):
            p.decode(topic, msgpack.packb(msg))


def test_bad_run_ids_are_refused():
    for bad in ("", "a/b", "a*", "x" * 65, "a b"):
        with pytest.raises(p.ProtocolError):
            p.key(bad, p.TICK)


def test_only_stats_topics_carry_wall_clock_fields():
    for topic, schema in p.SCHEMAS.items():
        timing = [f for f in schema if f.endswith("_ms")]
        assert not timing or p.is_stats(topic), (topic, timing)


def test_the_cycle_is_derived_from_the_contracts_in_this_exact_order():
    """mosaik style: the execution order of one step, as the contracts imply it."""
    c = dataflow.cycle()
    assert c.order == (p.TICK, p.WORLD_STATE, p.WORLD_BUS_STATS, p.CHANNEL_LINK,
                       p.PLANNER_COMMAND, p.PLANNER_STATS, p.PLANNER_BUS_STATS,
                       p.SAFETY_COMMAND, p.SAFETY_STATS, p.SAFETY_BUS_STATS,
                       p.CHANNEL_TX, p.CHANNEL_BUS_STATS)
    for svc in p.SERVICES:
        cls = component_class(svc)
        written = {t for r in cls.contract for t in r.outputs} | {p.bus_stats(svc)}
        assert c.topics_of(svc) == written, svc
        assert {t for r in cls.contract for t, _ in r.inputs} <= set(p.SCHEMAS), svc


def _contract(*reactions):
    return tuple(Reaction(name, inputs, outputs, "h") for name, inputs, outputs in reactions)


def test_a_malformed_graph_is_refused_when_the_run_is_set_up():
    ok = {"world": _contract(("state", ((p.TICK, 0),), (p.WORLD_STATE,)))}
    assert dataflow.derive(ok).order == (p.TICK, p.WORLD_STATE, p.WORLD_BUS_STATS)
    twice = {**ok, "channel": _contract(("x", ((p.TICK, 0),), (p.WORLD_STATE,)))}
    with pytest.raises(dataflow.DataflowError, match="written by world and channel"):
        dataflow.derive(twice)
    unread = {"world": _contract(("state", ((p.CHANNEL_LINK, 0),), (p.WORLD_STATE,)))}
    with pytest.raises(dataflow.DataflowError, match="nobody writes"):
        dataflow.derive(unread)
    loop = {"world": _contract(("a", ((p.CHANNEL_LINK, 0),), (p.WORLD_STATE,))),
            "channel": _contract(("b", ((p.WORLD_STATE, 0),), (p.CHANNEL_LINK,)))}
    with pytest.raises(dataflow.DataflowError, match="same-step cycle"):
        dataflow.derive(loop)
    previous_step = {"world": _contract(("a", ((p.TICK, 0), (p.CHANNEL_LINK, -1)), (p.WORLD_STATE,))),
                     "channel": _contract(("b", ((p.WORLD_STATE, 0),), (p.CHANNEL_LINK,)))}
    assert dataflow.derive(previous_step).order[:2] == (p.TICK, p.WORLD_STATE)   # no cycle


@pytest.mark.process
def test_reading_the_contracts_loads_no_solver():
    code = ("import sys; from services import dataflow; dataflow.cycle(); "
            "assert 'casadi' not in sys.modules and 'clarabel' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_scheduler_fires_once_when_all_inputs_are_there():
    calls = []

    class Echo(Component):
        name = "world"   # a real service name: its scheduler writes world/bus/stats

        contract = (Reaction("r", ((p.TICK, 0), (p.CHANNEL_TX, -1)), (p.SHUTDOWN,), "on_r"),)

        def on_r(self, step, inp):
            calls.append((step, sorted(inp)))
            return {p.SHUTDOWN: {"reason": f"step {step}"}}

    s = Scheduler(Echo())
    tick = lambda k: p.make(p.TICK, k, k * 0.1, {})
    tx = lambda k: p.make(p.CHANNEL_TX, k, k * 0.1, {"rate_cmd_Mbps": 1.0, "rate_sent_Mbps": 1.0,
                                                    "tx_power_W": 0.0, "power_violation": False,
                                                    "rate_max_power_Mbps": 10.0})
    out = s.offer(p.TICK, tick(0))                   # step 0 needs no previous tx
    assert [t for t, _ in out] == [p.SHUTDOWN, p.WORLD_BUS_STATS]
    assert out[0][1]["reason"] == "step 0"
    assert s.offer(p.TICK, tick(1)) == []            # waits for tx of step 0
    out = s.offer(p.CHANNEL_TX, tx(0))
    assert [(t, m["step"], m["t_s"]) for t, m in out] == [(p.SHUTDOWN, 1, 0.1), (p.WORLD_BUS_STATS, 1, 0.1)]
    assert s.offer(p.TICK, tick(1)) == []            # a duplicate never fires twice
    assert calls == [(0, [p.TICK]), (1, [p.CHANNEL_TX, p.TICK])]
    # Refused, counted, never applied: a duplicate, steps outside the window, junk bytes,
    # a topic that is not an input.
    assert s.offer(p.TICK, tick(5)) == [] and s.offer(p.TICK, tick(0)) == []
    assert s.offer_bytes(p.TICK, b"\x00junk") == []
    assert s.offer(p.WORLD_STATE, tick(2)) == []
    assert dict(s.rejected) == {p.TICK: 4, p.WORLD_STATE: 1}
    assert s.offer(p.CHANNEL_TX, tx(1)) == []
    out = s.offer(p.TICK, tick(2))
    assert out[-1][1]["rejected_total"] == 5
    assert out[-1][1]["rejected_by_topic"] == [[p.TICK, 4], [p.WORLD_STATE, 1]]
    assert calls[-1] == (2, [p.CHANNEL_TX, p.TICK])


@pytest.mark.parametrize("bad", [math.nan, math.inf, True, "1.0", None, 1e7])
def test_bad_items_in_long_numeric_lists_are_rejected(bad):
    body = {"v_mps": 0.1, "omega_radps": 0.0, "rate_Mbps": 500.0,
            "plan": [[0.5 + 0.1 * j, 5.0] for j in range(31)],
            "plan_v_mps": [0.1] * 30, "plan_omega_radps": [0.0] * 30,
            "plan_rate_Mbps": [500.0] * 30, "plan_buffer_Mb": [400.0] * 31, "solver_ok": True}
    good = p.make(p.PLANNER_COMMAND, 1, 0.1, body)
    assert p.decode(p.PLANNER_COMMAND, p.encode(good)) == good
    for field, item in (("plan_v_mps", bad), ("plan", [0.5, bad])):
        msg = dict(good)
        msg[field] = list(good[field])
        msg[field][17] = item
        with pytest.raises(p.ProtocolError, match=rf"{field}\[17\]"):
            p.decode(p.PLANNER_COMMAND, msgpack.packb(msg))


def test_docs_protocol_md_is_generated_from_the_schemas():
    """docs/protocol.md is what docs/make_protocol_md.py writes (regenerate it after a
    protocol change), and it lists every field of every topic."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "docs" / "make_protocol_md.py"
    spec = importlib.util.spec_from_file_location("make_protocol_md", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    text = module.render()
    assert module.PATH.read_text() == text, "run: python docs/make_protocol_md.py"
    for topic, schema in p.SCHEMAS.items():
        section = text.split(f"### `{topic}`\n", 1)[1].split("\n### ", 1)[0]
        for name in schema:
            assert f"| `{name}` |" in section, (topic, name)


def test_every_service_survives_well_formed_messages_at_wrong_steps():
    """Issue 15: a stranger's well-formed messages at future steps once made the world
    raise 'tick N does not follow state N-2'. Whatever order and steps the genuine-looking
    messages of a run come in, each scheduler refuses or holds them, never raises, fires
    each reaction for ever later steps, and the world's for every step in turn."""
    import random

    from orchestrator.inprocess import run_inprocess
    from services.registry import build_component
    from tests import helpers
    sc = helpers.scenario(obstacles=[{"position": [3.0, 5.5], "velocity": [0.0, -0.2]}],
                          max_duration_s=1.5, planner={"horizon": 10})
    recorded = run_inprocess(sc).messages
    rng = random.Random(3)
    for name in p.SERVICES:
        component = build_component(name, sc)
        fired: list[tuple[str, int]] = []
        for reaction in component.contract:   # record the order reactions fire in
            handler = getattr(component, reaction.handler)

            def spy(step, inputs, handler=handler, reaction=reaction):
                fired.append((reaction.name, step))
                return handler(step, inputs)
            setattr(component, reaction.handler, spy)
        scheduler = Scheduler(component)
        wanted = [(t, m) for t, m in recorded if t in component.reads]
        sequence = []
        for topic, message in wanted:
            sequence.append((topic, message))
            for _ in range(3):   # the same message moved to a nearby or a far step
                shift = rng.choice([-2, -1, 1, 2, 3, 50])
                moved = dict(message, step=max(0, message["step"] + shift))
                sequence.insert(rng.randrange(len(sequence) + 1), (topic, moved))
        for topic, message in sequence:
            scheduler.offer(topic, message)   # must not raise
        assert sum(scheduler.rejected.values()) > 0, name
        by_reaction: dict[str, list[int]] = {}
        for reaction_name, step in fired:
            by_reaction.setdefault(reaction_name, []).append(step)
        contiguous = {r.name for r in component.contract if r.contiguous}
        assert contiguous == ({"state"} if name == "world" else set())
        for reaction_name, steps in by_reaction.items():
            assert steps == sorted(set(steps)), (name, reaction_name, steps)
            if reaction_name in contiguous:
                assert steps == list(range(len(steps))), (name, reaction_name, steps)
