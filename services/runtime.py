"""The process adapter: serve one component over Zenoh.

    cosim service NAME --run-id ID --endpoint tcp/127.0.0.1:PORT

1. Open a Zenoh session in client mode, connected to the orchestrator's endpoint (the
   orchestrator's session is the router; no separately installed router, multicast
   scouting off, nothing listens on other interfaces).
2. Ask the orchestrator for the run's resolved scenario (a query on the config key),
   build the component (the planner builds its NLP here, before the run starts).
3. Subscribe to the component's input topics, then declare a liveliness token: the
   orchestrator starts the run once every service's token is there.
4. Serve: every sample is decoded and validated (services/protocol.py) on the main
   thread; rejected ones are counted and never applied; ready reactions fire and their
   outputs are published. Ends on the orchestrator's shutdown message, SIGTERM or SIGINT,
   when the orchestrator's liveliness token goes or its process is gone, or when a started
   run stays silent for liveness_timeout_s (a frozen or cut-off orchestrator).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import time

import msgpack
import zenoh

from services import protocol as p
from services.component import Scheduler
from services.registry import build_component
from services.settings import OrchestratorSettings, Scenario

_STOP = "__stop__"


def zenoh_config(mode: str, listen: list[str] | None = None,
                 connect: list[str] | None = None, config_file: str | None = None) -> zenoh.Config:
    """The session configuration of a participant.

    Default (no file): loopback only, no multicast scouting, no ~500 ms scouting wait.
    With ``config_file`` (a Zenoh JSON5 configuration, e.g. deploy/*.json5 for several
    hosts with TLS and an ACL) the file is the base, and only the mode and the endpoints
    given here are set on top of it; an empty ``listen``/``connect`` keeps the file's.
    """
    if config_file:
        config = zenoh.Config.from_file(config_file)
        config.insert_json5("mode", json.dumps(mode))
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(connect))
        return config
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(listen or []))
    config.insert_json5("connect/endpoints", json.dumps(connect or []))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/delay", "0")
    return config


def liveness_timeout_s(scenario: Scenario) -> float:
    """How long a service waits, once the run has started, without an accepted input before
    it leaves. The orchestrator ends a step after orchestrator.step_timeout_s at the most,
    so an idle service hears from the run within that time (twice it, plus a margin for the
    shutdown) unless the orchestrator is frozen or cut off."""
    return 2.0 * scenario.orchestrator.step_timeout_s + 5.0


def fetch_scenario(session: zenoh.Session, run_id: str, timeout_s: float) -> Scenario:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for reply in session.get(p.config_key(run_id), timeout=1.0):
            if reply.ok is not None:
                return Scenario.from_dict(msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False))
        time.sleep(0.05)
    raise TimeoutError(f"no scenario from the orchestrator on {p.config_key(run_id)} "
                       f"within {timeout_s:.0f} s")


def serve(name: str, run_id: str, endpoint: str | None, startup_timeout_s: float,
          parent_pid: int | None = None, config_file: str | None = None) -> int:
    inbox: queue.Queue = queue.Queue()

    def stop(_signum, _frame):
        inbox.put((_STOP, b"signal"))

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)

    session = zenoh.open(zenoh_config("client", connect=[endpoint] if endpoint else None,
                                      config_file=config_file))
    try:
        scenario = fetch_scenario(session, run_id, startup_timeout_s)
        component = build_component(name, scenario)
        scheduler = Scheduler(component)
        subscribers = [
            session.declare_subscriber(p.key(run_id, topic),
                                       lambda s, topic=topic: inbox.put((topic, s.payload.to_bytes())))
            for topic in sorted(component.reads)]
        subscribers.append(session.declare_subscriber(
            p.key(run_id, p.SHUTDOWN), lambda s: inbox.put((p.SHUTDOWN, s.payload.to_bytes()))))
        encoding = zenoh.Encoding(p.ENCODING)
        publishers = {topic: session.declare_publisher(p.key(run_id, topic), encoding=encoding)
                      for topic in component.writes}
        # Leave when the orchestrator is gone (killed, or its host lost): its liveliness
        # token disappears, and nobody else will ever tick this run again.
        watch = session.liveliness().declare_subscriber(
            p.liveliness_key(run_id, "orchestrator"),
            lambda s: inbox.put((_STOP, b"orchestrator gone"))
            if s.kind == zenoh.SampleKind.DELETE else None)
        token = session.liveliness().declare_token(p.liveliness_key(run_id, name))
        silence_s = liveness_timeout_s(scenario)
        last_input: float | None = None   # when the last accepted input arrived (run started)
        while True:
            try:
                topic, payload = inbox.get(timeout=0.5)
            except queue.Empty:
                # Started by an orchestrator that has died (SIGKILL): we were re-parented.
                if parent_pid is not None and os.getppid() != parent_pid:
                    print(f"{name}: orchestrator (pid {parent_pid}) is gone; leaving", file=sys.stderr)
                    break
                # A frozen (SIGSTOP) or cut-off orchestrator keeps its token and its pid:
                # a run that has started and then stays silent this long is over.
                if last_input is not None and time.monotonic() - last_input > silence_s:
                    print(f"{name}: no input for {silence_s:g} s (the orchestrator is frozen or "
                          "unreachable); leaving", file=sys.stderr)
                    break
                continue
            if topic == _STOP:
                break
            if topic == p.SHUTDOWN:
                # Only a well-formed shutdown ends the service; junk on the key is counted.
                try:
                    p.decode(p.SHUTDOWN, payload)
                    break
                except p.ProtocolError as exc:
                    scheduler.reject(p.SHUTDOWN, str(exc))
                    continue
            rejected_before = sum(scheduler.rejected.values())
            for out_topic, out_message in scheduler.offer_bytes(topic, payload):
                publishers[out_topic].put(p.encode(out_message))
            if sum(scheduler.rejected.values()) == rejected_before:   # a stranger's junk is no sign of life
                last_input = time.monotonic()
        if scheduler.rejected:
            print(f"{name}: rejected messages per topic: {dict(scheduler.rejected)} "
                  f"(last: {scheduler.last_rejection})", file=sys.stderr)
        token.undeclare()
        watch.undeclare()
        for sub in subscribers:
            sub.undeclare()
        return 0
    finally:
        session.close()


def main(name: str, argv: list[str] | None = None) -> int:
    import argparse
    parser = argparse.ArgumentParser(
        prog=f"cosim service {name}",
        description=f"Serve the {name} component of one run over Zenoh (normally started by "
                    "`cosim run`; start it by hand to debug or to run it on another host).")
    parser.add_argument("--run-id", required=True, help="the run's id (keys cosim/<run-id>/...)")
    parser.add_argument("--endpoint",
                        help="the orchestrator's Zenoh endpoint, e.g. tcp/127.0.0.1:7447 "
                             "(required unless --zenoh-config names one)")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="Zenoh JSON5 configuration to start from (TLS, ACL, several hosts: "
                             "see deploy/)")
    default_wait = OrchestratorSettings().startup_timeout_s   # the orchestrator waits as long
    parser.add_argument("--startup-timeout-s", type=float, default=default_wait,
                        help=f"how long to wait for the orchestrator's scenario (default "
                             f"{default_wait:g}, orchestrator.startup_timeout_s)")
    parser.add_argument("--parent-pid", type=int, default=None,
                        help="leave when this process (the orchestrator that started us) is gone")
    args = parser.parse_args(argv)
    try:
        p.check_run_id(args.run_id)
        if not args.endpoint and not args.zenoh_config:
            parser.error("--endpoint is required without --zenoh-config")
        return serve(name, args.run_id, args.endpoint, args.startup_timeout_s, args.parent_pid,
                     args.zenoh_config)
    except (TimeoutError, p.ProtocolError) as exc:
        print(f"cosim service {name}: {exc}", file=sys.stderr)
        return 1
