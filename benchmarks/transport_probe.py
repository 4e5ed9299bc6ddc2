"""Transport against its floor: the project's step beside a bare Zenoh probe of the same
messages, in one sitting (run by hand).

    .venv/bin/python benchmarks/transport_probe.py [SCENARIO.toml] [--repeat R] [--steps S]
        [--set KEY=VALUE ...]

1. **The project's step.** R whole lockstep runs (four service processes over Zenoh, as a
   batch's pool runs them), split per step as benchmarks/run_split.py does: transport =
   cycle - the services' compute (their schedulers' own measure) - the orchestrator's own
   work. That is Zenoh, msgpack, the gate, the hand-offs between threads and processes,
   and the scheduling of five processes on the machine's cores.
2. **The bare probe.** The same set-up with nothing else: a router session here and four
   client processes (this file, ``--role NAME``), connected the same way (loopback, no
   scouting), subscribed to the same topics (services/dataflow.py: the components'
   contracts), each replying as soon as its same-step inputs are in, with payloads of the
   sizes the project's run recorded (median per topic). Replies are published from the
   Zenoh callback (``callback``, the floor) or handed to a main thread through a queue
   first (``queue``, the project's threading model).

Prints the medians and p90 per step and the ratio project transport / bare probe.
"""

from __future__ import annotations

import argparse
import json
import queue
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services import dataflow  # noqa: E402
from services import protocol as p  # noqa: E402
from services.registry import component_class  # noqa: E402

PREFIX = "probe"


def _reactions(service: str):
    """(same-step inputs, outputs) of each reaction, the bus stats after the last one."""
    contract = component_class(service).contract
    out = []
    for i, reaction in enumerate(contract):
        outputs = list(reaction.outputs)
        if i == len(contract) - 1:
            outputs.append(p.bus_stats(service))
        out.append((frozenset(t for t, off in reaction.inputs if off == 0), outputs))
    return out


def role_main(service: str, endpoint: str, sizes: dict[str, int], handoff: str) -> int:
    """A probe service: reply to each step as soon as its inputs of the step are in."""
    import zenoh
    from services.runtime import zenoh_config
    session = zenoh.open(zenoh_config("client", connect=[endpoint]))
    reactions = _reactions(service)
    reads = sorted({t for t, _off in (r for reaction in component_class(service).contract
                                      for r in reaction.inputs)})
    publishers = {t: session.declare_publisher(f"{PREFIX}/{t}")
                  for _inputs, outputs in reactions for t in outputs}
    have: dict[int, set[str]] = {}
    fired: dict[int, set[int]] = {}
    lock = threading.Lock()
    done = threading.Event()

    def handle(topic: str, step: int) -> None:
        with lock:
            got = have.setdefault(step, set())
            got.add(topic)
            done_here = fired.setdefault(step, set())
            ready = [i for i, (inputs, _o) in enumerate(reactions)
                     if inputs <= got and i not in done_here]
            done_here.update(ready)
            have.pop(step - 2, None)
            fired.pop(step - 2, None)
        for i in ready:
            for out in reactions[i][1]:
                publishers[out].put(struct.pack("<q", step).ljust(sizes.get(out, 64), b"\0"))

    inbox: queue.Queue = queue.Queue()

    def on_sample(sample) -> None:
        topic = str(sample.key_expr)[len(PREFIX) + 1:]
        if topic == "stop":
            done.set()
            inbox.put(None)
            return
        step = struct.unpack_from("<q", sample.payload.to_bytes())[0]
        if handoff == "callback":
            handle(topic, step)
        else:
            inbox.put((topic, step))

    subs = [session.declare_subscriber(f"{PREFIX}/{t}", on_sample) for t in (*reads, "stop")]
    ready_pub = session.declare_publisher(f"{PREFIX}/ready/{service}")
    while not done.is_set():
        ready_pub.put(b"1")
        try:
            item = inbox.get(timeout=0.2 if not have else 1.0)
        except queue.Empty:
            continue
        if item is None:
            break
        handle(*item)
        while True:   # drain without a timed wait
            try:
                item = inbox.get_nowait()
            except queue.Empty:
                break
            if item is None:
                done.set()
                break
            handle(*item)
    for s in subs:
        s.undeclare()
    session.close()
    return 0


def bare_probe(sizes: dict[str, int], steps: int, handoff: str) -> list[float]:
    """Per-step cycle times (ms) of the bare probe: tick -> every message of the step."""
    import zenoh
    from orchestrator.lockstep import free_port
    from services.runtime import zenoh_config
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config("router", listen=[endpoint]))
    expected = {t for t in dataflow.cycle().order if t != p.TICK}
    lock = threading.Lock()
    got: dict[int, set[str]] = {}
    complete = threading.Event()
    ready: set[str] = set()
    current = [-1]

    def on_sample(sample) -> None:
        key = str(sample.key_expr)[len(PREFIX) + 1:]
        if key.startswith("ready/"):
            ready.add(key.split("/", 1)[1])
            return
        if key in (p.TICK, "stop"):
            return
        step = struct.unpack_from("<q", sample.payload.to_bytes())[0]
        with lock:
            seen = got.setdefault(step, set())
            seen.add(key)
            if step == current[0] and seen >= expected:
                complete.set()

    sub = session.declare_subscriber(f"{PREFIX}/**", on_sample)
    tick = session.declare_publisher(f"{PREFIX}/{p.TICK}")
    stop = session.declare_publisher(f"{PREFIX}/stop")
    procs = [subprocess.Popen([sys.executable, __file__, "--role", name, "--endpoint", endpoint,
                               "--sizes", json.dumps(sizes), "--handoff", handoff])
             for name in p.SERVICES]
    try:
        deadline = time.monotonic() + 60
        while ready != set(p.SERVICES):
            assert time.monotonic() < deadline, f"probe services not ready: {ready}"
            time.sleep(0.05)
        cycles = []
        for step in range(steps + 20):
            complete.clear()
            current[0] = step
            t0 = time.perf_counter()
            tick.put(struct.pack("<q", step).ljust(sizes.get(p.TICK, 64), b"\0"))
            assert complete.wait(10.0), f"probe step {step} incomplete: {got.get(step)}"
            if step >= 20:   # warm-up
                cycles.append((time.perf_counter() - t0) * 1e3)
            with lock:
                got.pop(step - 1, None)
        return cycles
    finally:
        stop.put(b"")
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        sub.undeclare()
        session.close()


def project_step(scenario_path: str, overrides, repeat: int) -> tuple[list[float], dict[str, int]]:
    """Per-step transport (ms) of the project's pooled lockstep runs, and the median payload
    size per topic of what they recorded."""
    from benchmarks.run_split import split
    from orchestrator.lockstep import Lockstep
    from orchestrator.pool import ServicePool
    from orchestrator.recorder import read_messages
    from orchestrator.scenario import load_scenario
    scenario, _ = load_scenario(scenario_path, overrides)
    transport: list[float] = []
    sizes: dict[str, list[int]] = {}
    with tempfile.TemporaryDirectory() as tmp, ServicePool() as pool:
        for r in range(repeat + 1):   # the first run starts the pool: not counted
            run_id = f"bench-transport-{r}"
            result = Lockstep(scenario, Path(scenario_path).read_text(), Path(tmp) / str(r),
                              run_id=run_id, pool=pool).run()
            if r == 0:
                continue
            transport += split(result.trace_path, run_id)["transport"]
            for key, _t, msg in read_messages(result.trace_path):
                sizes.setdefault(p.topic_of(run_id, key), []).append(len(p.encode(msg)) + 16)
    return transport, {t: int(np.median(v)) for t, v in sizes.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(REPO / "scenarios" / "scenario2.toml"))
    parser.add_argument("--repeat", type=int, default=3, help="project runs (default 3)")
    parser.add_argument("--steps", type=int, default=1000, help="probe steps (default 1000)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--role", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--sizes", help=argparse.SUPPRESS)
    parser.add_argument("--handoff", default="callback", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role:
        return role_main(args.role, args.endpoint, json.loads(args.sizes), args.handoff)
    from orchestrator.scenario import parse_override
    overrides = [parse_override(s) for s in args.overrides]
    transport, sizes = project_step(args.scenario, overrides, args.repeat)
    rows = {"project transport": transport}
    for handoff in ("callback", "queue"):
        rows[f"bare probe ({handoff})"] = bare_probe(sizes, args.steps, handoff)
    floor = float(np.median(rows["bare probe (callback)"]))
    print(f"{Path(args.scenario).name}{' ' + ' '.join(args.overrides) if args.overrides else ''}: "
          f"{len(transport)} project steps ({args.repeat} pooled runs), {args.steps} probe steps; "
          f"{sum(sizes.values())} bytes per step")
    print(f"{'':<26}{'median ms':>10}{'p90 ms':>9}{'/ probe':>9}")
    for name, values in rows.items():
        med = float(np.median(values))
        print(f"{name:<26}{med:>10.3f}{np.percentile(values, 90):>9.3f}{med / floor:>9.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
