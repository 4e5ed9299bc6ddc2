"""The lockstep orchestrator: start the services, drive the 100 ms cycle, record, stop.

One step k, as a newcomer would follow it:

1. The orchestrator publishes ``orchestrator/tick`` (k).
2. world: applies step k-1's ``safety/command`` and ``channel/tx`` (k > 0) and publishes
   ``world/state`` (k).
3. channel: on the state, the link at the robot's true position -> ``channel/link`` (k).
4. planner: on state + link, one NMPC solve -> ``planner/command`` + ``planner/stats``.
5. safety: on state + planner command, the CBF-QP -> ``safety/command`` + ``safety/stats``.
6. channel: on state + link + safety command, the rate actually sent and its power ->
   ``channel/tx`` (k).
7. The orchestrator has every message of step k: it writes them to MCAP in that order,
   with the step's Foxglove view (orchestrator/scene.py), flushes, and either ticks k+1 or
   stops (goal reached, or max_duration_s).

The orchestrator is the only clock; the services only react to messages of the step. The
orchestrator's Zenoh session is the router the services connect to (loopback only; in a
batch, a service pool keeps that session and the services for the next run:
orchestrator/pool.py). Every
message carries the run's tag and is checked on arrival (services/protocol.py,
"authenticity"). A service that does not deliver its messages of a step within
``step_timeout_s`` ends the run as a timeout; one whose process ends (or, started by hand,
whose last liveliness token goes), as died; either way the error names it.
"""

from __future__ import annotations

import contextlib
import json
import threading
from collections import Counter
import math
import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import msgpack
import zenoh

from orchestrator import metrics
from orchestrator.heartbeat import Heartbeat
from orchestrator.outputs import check_run_outputs, open_for_writing, run_lock, write_text_replacing
from orchestrator.recorder import Recorder
from orchestrator.offline_targets import with_offline_targets
from services import dataflow, threads
from services import protocol as p
from services.runtime import (Inbox, close_session, open_router, read_secret, write_secret_file,
                              zenoh_config)
from services.settings import Scenario

if TYPE_CHECKING:
    from orchestrator.pool import ServicePool


TOKEN_GONE = "__token_gone__"   # inbox event: a service's liveliness token was withdrawn


class RunError(RuntimeError):
    """The run could not complete; the message names the service and the step.

    ``kind``: "died" (a service process or its liveliness token is gone), "timeout" (no
    answer within step_timeout_s), "startup" (not ready in time), "interrupted" (SIGINT or
    SIGTERM to the orchestrator).
    """

    def __init__(self, message: str, service: str = "", step: int | None = None,
                 kind: str = "fault"):
        super().__init__(message)
        self.service, self.step, self.kind = service, step, kind


class RunInterrupted(RunError):
    pass


class _Interrupts:
    """SIGINT/SIGTERM: the first ends the run cleanly (RunInterrupted raised in the main
    thread, so the finally-blocks close the trace and stop the services); a second SIGINT
    (a user's second Ctrl-C) forces the exit at once (SIGKILL to the services, exit code
    130). A second SIGTERM is ignored: the cleanup is bounded (a few seconds), and a
    supervisor that wants it cut short sends SIGKILL. A signal that arrives while a run
    that ended normally is closing lets it finish closing: the run is complete."""

    def __init__(self, run: "Lockstep"):
        self.run = run
        self.count = 0
        self.deferred: str | None = None   # a signal that came while the trace was being written
        self.previous: dict = {}
        run.interrupts = self

    def raise_deferred(self) -> None:
        if self.deferred and self.count == 0 and not self.run.closing:
            self.count = 1   # a second Ctrl-C from here on forces the exit
            step = self.run.current_step
            raise RunInterrupted(f"interrupted by {self.deferred} {_when(step)}",
                                 service="orchestrator", step=step, kind="interrupted")

    def _handle(self, signum, _frame):
        if self.count == 0 and (self.run.closing or self.run.writing_trace):
            # Raising inside the trace writer would leave a file no reader opens: a run
            # that is writing raises when it is done (Lockstep._trace_section); a run that
            # is closing is complete, and just finishes.
            self.deferred = self.deferred or signal.Signals(signum).name
            return
        self.count += 1
        if self.count > 1:
            if signum != signal.SIGINT:
                return
            for proc in self.run.procs.values():
                if proc.poll() is None:
                    proc.kill()
            print("cosim: second interrupt: forced exit", file=sys.stderr, flush=True)
            os._exit(130)
        name = signal.Signals(signum).name
        raise RunInterrupted(f"interrupted by {name} {_when(self.run.current_step)}",
                             service="orchestrator", step=self.run.current_step, kind="interrupted")

    def __enter__(self):
        import threading
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        return False


@dataclass
class RunResult:
    summary: dict
    out_dir: Path
    trace_path: Path

    @property
    def messages(self) -> list[tuple[str, dict]]:
        """(topic, message) of every recorded message, read back from the trace: the
        orchestrator does not keep a run's messages (its memory stays flat in run length)."""
        from orchestrator.recorder import read_messages
        return [(p.topic_of(self.summary["run_id"], k), m) for k, _t, m in read_messages(self.trace_path)]


def _when(step: int | None) -> str:
    return "during start-up (before step 0)" if step is None else f"at step {step}"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_run_id(scenario: Scenario) -> str:
    return f"{scenario.name}-{scenario.planner.method}-s{scenario.seed}-{secrets.token_hex(4)}"[:64]


def _log_tail(path: Path, lines: int = 12) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join("    " + line for line in text[-lines:])


class Lockstep:
    def __init__(self, scenario: Scenario, scenario_text: str, out_dir: Path,
                 run_id: str | None = None, port: int | None = None,
                 progress: Callable[[int, dict], None] | None = None,
                 spawn_services: bool = True, zenoh_config_file: str | None = None,
                 secret_file: str | Path | None = None, summary_fields: dict | None = None,
                 live_port: int | None = None, pool: "ServicePool | None" = None,
                 external: Sequence[str] = ()):
        try:   # offline_optimum: its targets come from the proposed run (recorded with the run)
            self.scenario = with_offline_targets(scenario)
        except ValueError as exc:
            raise RunError(str(exc)) from None
        self.scenario_text = scenario_text
        self.out_dir = Path(out_dir)
        self.run_id = p.check_run_id(run_id or new_run_id(scenario))
        self.port = port
        self.progress = progress
        # The services started by hand or by another program (`cosim service NAME --run-id
        # ID --endpoint ...`, examples/external_planner, possibly on other hosts): the run
        # starts the others and waits for these to say they are ready. spawn_services=False:
        # all of them.
        self.external = tuple(p.SERVICES) if not spawn_services else tuple(
            name for name in p.SERVICES if name in external)
        unknown = sorted(set(external) - set(p.SERVICES))
        if unknown:
            raise ValueError(f"external services {unknown}: the services are {', '.join(p.SERVICES)}")
        self.spawn_services = not set(p.SERVICES) <= set(self.external)
        self.zenoh_config_file = zenoh_config_file
        # A batch's service pool (orchestrator/pool.py): its router session and its service
        # processes serve this run and the next; None: this run starts and stops its own.
        self.pool = pool
        if pool is not None and (self.external or zenoh_config_file or port):
            raise ValueError("a pooled run uses the pool's services, session and port")
        # cosim run --live: serve the trace's channels over Foxglove's WebSocket protocol.
        self.live_port = live_port
        self.live = None
        # Written into summary.json with the run's figures (a batch's run key), in one write.
        self.summary_fields = dict(summary_fields or {})
        if self.external:   # which services this run did not start (and so cannot vouch for)
            self.summary_fields.setdefault("external_services", list(self.external))
        # The run's secret: every message of the run carries a tag made with it
        # (services/protocol.py, "authenticity"). Spawned services get it on stdin; services
        # started by hand read ``secret_file`` (created, mode 600, if it does not exist).
        if secret_file is None and self.external:
            secret_file = self.out_dir / "run.secret"
        self.secret_file = Path(secret_file) if secret_file else None
        self.secret = self._load_or_create_secret() if self.secret_file else p.new_secret()
        self.gate = p.Gate(self.run_id, self.secret)
        # The cycle is derived from the services' declared contracts and checked here,
        # when the run is set up (services/dataflow.py).
        self.cycle = dataflow.cycle()
        self.procs: dict[str, subprocess.Popen] = {}
        self.closing = False   # set when the run starts closing its trace and services
        self.writing_trace = False   # inside the MCAP writer (see _trace_section)
        self.interrupts: _Interrupts | None = None
        self.rejected: dict[str, int] = {}
        self.current_step: int | None = None
        self._partial: dict[str, dict] = {}   # messages of the step in progress
        self._last_record_ms = 0.0
        self._recorder: Recorder | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list = []   # this run's Zenoh entities, undeclared when it ends
        # Real-time mode: the clock's origin, steps whose planner answer is late (-> when the
        # deadline passed), and late answers waiting to be recorded (topic, message, lateness).
        self._t_start: float | None = None
        self._late_planner: dict[int, float] = {}
        self._planner_topics = {t for t, svc in self.cycle.producer.items() if svc == "planner"}
        self.late_messages: list[tuple[str, dict, float]] = []
        self._late_taken: set[tuple[str, int]] = set()
        self._ready_topics = {p.ready(name) for name in p.SERVICES}
        self._tokens_lock = threading.Lock()
        self._tokens_gone: set[str] = set()
        self.inbox: Inbox | None = None
        self._session: zenoh.Session | None = None
        self.lateness_ms: list[float] = []

    # ------------------------------------------------------------------ processes
    def _load_or_create_secret(self) -> bytes:
        path = self.secret_file
        try:
            if path.exists():
                return read_secret(str(path), from_stdin=False)
            return write_secret_file(path)
        except (p.ProtocolError, OSError) as exc:
            raise RunError(f"the run's secret: {exc}", service="orchestrator", kind="startup") from None

    def _start_services(self, endpoint: str) -> None:
        if self.pool is not None:
            self.pool.assign(self.run_id, self.secret, self.out_dir / "logs",
                             self.scenario.orchestrator.startup_timeout_s)
            self.procs = dict(self.pool.procs)
            return
        env = threads.single_threaded_env()
        logs = self.out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        for name in (n for n in p.SERVICES if n not in self.external):
            log = open_for_writing(logs / f"{name}.log")
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", f"services.{name}", "--run-id", self.run_id,
                 "--endpoint", endpoint, "--secret-stdin",
                 "--startup-timeout-s", str(self.scenario.orchestrator.startup_timeout_s),
                 "--parent-pid", str(os.getpid())],
                stdin=subprocess.PIPE, stdout=log, stderr=subprocess.STDOUT, env=env)
            log.close()
            # The secret goes through the pipe: argv and the environment are readable by
            # other users (ps, /proc/PID/environ of the same user only, but argv by all).
            try:
                self.procs[name].stdin.write(p.secret_text(self.secret).encode())
                self.procs[name].stdin.close()
            except BrokenPipeError:
                pass   # the process died at once: _wait_ready reports it

    def _dead_service(self) -> str | None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                return name
        return None

    def _died(self, name: str, step: int | None) -> RunError:
        proc = self.procs.get(name)
        if proc is not None:
            # Its token can vanish a moment before the process ends and its log is complete.
            try:
                proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
        code = proc.poll() if proc else None
        when = _when(step)
        tail = _log_tail(self.out_dir / "logs" / f"{name}.log")
        return RunError(f"service '{name}' stopped {when}"
                        + (f" (exit code {code})" if code is not None else "")
                        + (f"; last lines of logs/{name}.log:\n{tail}" if tail else ""),
                        service=name, step=step, kind="died")

    def _stop_services(self, session: zenoh.Session | None, failed: bool = False) -> None:
        if session is not None:
            try:
                self._publish(session, p.SHUTDOWN, p.make(p.SHUTDOWN, 0, 0.0, {"reason": "run ended"}))
            except Exception:  # noqa: BLE001 - shutting down regardless
                pass
        if self.pool is not None:
            # A pooled service ends the run on the shutdown and waits for the next one; after
            # a failed run the pool's processes go (nothing of that run may reach the next).
            if failed:
                self.pool.discard()
            return
        for proc in self.procs.values():
            if proc.poll() is None:
                # A stopped (SIGSTOP) process would not act on SIGTERM until continued.
                proc.send_signal(signal.SIGCONT)
        deadline = time.monotonic() + 3.0
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    # ------------------------------------------------------------------ the run
    @contextlib.contextmanager
    def _trace_section(self):
        """Writing to the trace: SIGINT/SIGTERM wait until the writer is consistent."""
        self.writing_trace = True
        try:
            yield
        finally:
            self.writing_trace = False
        if self.interrupts is not None:
            self.interrupts.raise_deferred()

    def run(self) -> RunResult:
        """The whole run. OutputError (nothing written) if a path it would write in its
        directory is a symbolic link, OutputBusy if another run is writing there."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        check_run_outputs(self.out_dir, p.SERVICES)
        with run_lock(self.out_dir), _Interrupts(self), warnings.catch_warnings():
            # A library's warning names the run it belongs to (a batch shares one stderr).
            warnings.showwarning = self._show_warning
            return self._run()

    def _show_warning(self, message, category, filename, lineno, file=None, line=None) -> None:
        print(f"cosim: warning: run {self.run_id} ({self.out_dir}): {category.__name__}: "
              f"{message} ({filename}:{lineno})", file=sys.stderr, flush=True)

    def _run(self) -> RunResult:
        sc = self.scenario
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for stale in ("summary.json", "fault.json"):
            (self.out_dir / stale).unlink(missing_ok=True)
        if self.pool is not None:
            self.pool.begin_run()
        listen = [self.pool.endpoint] if self.pool is not None else self._listen_endpoints()
        endpoint = ", ".join(listen)
        inbox = self.inbox = Inbox(self.gate, set(p.SCHEMAS))
        session = recorder = heartbeat = None
        builder = metrics.SummaryBuilder(sc)   # the summary, step by step (no message kept)
        trace_path = self.out_dir / "trace.mcap"
        fault: RunError | None = None
        failed = False   # ended by anything else (an interrupt, a bug)
        try:
            session = self._session = self.pool.session if self.pool is not None else self._open_router(listen)
            config_payload = msgpack.packb(sc.to_dict(), use_bin_type=True)
            config_key = p.config_key(self.run_id)
            config_tag = p.seal(self.secret, config_key, config_payload)
            self._declared.append(session.declare_queryable(
                config_key, lambda q: q.reply(config_key, config_payload, attachment=config_tag)))
            self._declared.append(session.declare_subscriber(p.run_keys(self.run_id), inbox.put))
            # A withdrawn service token is a hint, not proof (anyone can declare one on the
            # key and withdraw it): _token_gone checks the process, or asks the router.
            self._declared.append(session.liveliness().declare_subscriber(
                p.liveliness_prefix(self.run_id), self._on_token))
            heartbeat = self._start_heartbeat(session)
            if self.live_port is not None:
                from orchestrator.live import LiveView
                try:
                    self.live = LiveView(self.live_port)
                except Exception as exc:  # noqa: BLE001 - the SDK's error names the cause
                    raise RunError(f"--live {self.live_port}: cannot serve on 127.0.0.1:"
                                   f"{self.live_port}: {exc}", service="orchestrator",
                                   kind="startup") from None
                print(f"cosim: live view on ws://127.0.0.1:{self.live.port} (Foxglove: Open "
                      "connection, Foxglove WebSocket)", file=sys.stderr, flush=True)
            with self._trace_section():
                recorder = Recorder(trace_path, self.run_id, self.scenario_text, sc.to_dict(),
                                    {"endpoint": endpoint, "command": " ".join(sys.argv),
                                     "external_services": ",".join(self.external)}, scenario=sc,
                                    live=self.live)
                self._recorder = recorder
            if self.spawn_services:
                self._start_services(endpoint)
            if self.external:
                how = (f"--zenoh-config <its config> (router at {endpoint})" if self.zenoh_config_file
                       else f"--endpoint {endpoint}")
                print(f"waiting for services {', '.join(self.external)}: cosim service NAME "
                      f"--run-id {self.run_id} {how} --secret-file {self.secret_file}",
                      file=sys.stderr, flush=True)
            self._wait_ready(inbox)
            for step in range(sc.max_steps + 1):
                self.current_step = step
                produced = self._step(session, inbox, step)
                record_started = time.perf_counter()
                with self._trace_section():
                    # real time: a late planner's messages come later
                    step_messages = [(topic, produced[topic]) for topic in
                                     (*self.cycle.order, p.ORCHESTRATOR_STATS) if topic in produced]
                    late = [(topic, message) for topic, message, _ms in self.late_messages]
                    self.lateness_ms += [ms for _t, _m, ms in self.late_messages]
                    self.late_messages = []
                    for topic, message in step_messages + late:
                        builder.add(topic, message)
                    # The step's messages, then its Foxglove scene and series, then late
                    # planner answers, as one hand-over to the writer thread.
                    recorder.write_step(step_messages, produced)
                    if late:
                        recorder.write_step(late, None)
                self._last_record_ms = (time.perf_counter() - record_started) * 1e3
                self._partial = {}
                if self.progress:
                    self.progress(step, produced)
                if metrics.at_goal(sc, produced[p.WORLD_STATE]):
                    break
        except RunError as exc:
            fault = exc
            raise
        except BaseException:
            failed = True
            raise
        finally:
            self.closing = True
            if heartbeat is not None:
                heartbeat.stop()
            if fault is not None:
                self._record_fault(session, recorder, fault)
            self._stop_services(session, failed=failed or fault is not None)
            try:
                if recorder is not None:
                    recorder.close()
            finally:   # a failed write must not leave the session (and this process) hanging
                self._undeclare()
                if session is not None and self.pool is None:
                    close_session(session)
                if self.live is not None:
                    self.live.close()
        summary = builder.summary()
        summary["run_id"] = self.run_id
        summary["status"] = "ok"
        summary["rejected_messages"]["orchestrator"] = dict(Counter(self.rejected) + inbox.counts())
        if sc.orchestrator.realtime:
            summary.update(builder.realtime_summary(self.lateness_ms))
        summary.update(self.summary_fields)
        # Atomically: a batch that is interrupted now finds either no summary or this one.
        write_text_replacing(self.out_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
        return RunResult(summary, self.out_dir, trace_path)

    def _record_fault(self, session, recorder: Recorder | None, fault: RunError) -> None:
        """Stop the robot, keep every message received so far, and say what happened."""
        step = fault.step if fault.step is not None else 0
        record = {"kind": fault.kind, "service": fault.service, "step": fault.step,
                  "reason": str(fault), "run_id": self.run_id,
                  "received_topics_of_step": sorted(self._partial)}
        stop = p.make(p.FAULT, step, step * self.scenario.dt_s,
                      {"service": fault.service or "", "kind": fault.kind,
                       "reason": str(fault)[:4000], "stop": True})
        if session is not None:
            try:
                self._publish(session, p.FAULT, stop)
            except Exception:  # noqa: BLE001 - the fault record below matters more
                pass
        if recorder is not None:
            for topic in self.cycle.order:   # the step in progress, as far as it got
                if topic in self._partial:
                    recorder.write(topic, self._partial[topic])
            recorder.write(p.FAULT, stop)
            recorder.add_metadata("fault", {k: str(v) for k, v in record.items()})
        write_text_replacing(self.out_dir / "fault.json", json.dumps(record, indent=2) + "\n")

    def _open_router(self, listen: list[str]) -> zenoh.Session:
        """The run's router: on loopback it admits only sessions logged in with the run's
        transport password (derived from its secret, which only the run's processes hold);
        with a configuration file (TLS and an ACL, deploy/) the file decides."""
        try:
            if self.zenoh_config_file:
                return zenoh.open(zenoh_config("router", listen=listen, config_file=self.zenoh_config_file))
            return open_router(listen, self.secret)
        except zenoh.ZError as exc:   # e.g. the port was taken since the CLI checked it
            reason = str(exc).split(" at /", 1)[0]   # without the Rust source location
            raise RunError(f"cannot open the run's Zenoh router on {', '.join(listen)}: {reason}",
                           service="orchestrator", kind="startup") from None

    def _start_heartbeat(self, session: zenoh.Session) -> Heartbeat:
        """Beat from now until the run closes (orchestrator/heartbeat.py): the services
        leave a frozen orchestrator within seconds, and never mistake a slow step for one."""
        publisher = session.declare_publisher(p.key(self.run_id, p.HEARTBEAT),
                                              encoding=zenoh.Encoding(p.ENCODING))
        self._declared.append(publisher)
        dt_s = self.scenario.dt_s

        def beat(seq: int) -> None:
            step = self.current_step or 0   # read on another thread: an int, set whole
            payload = p.encode(p.make(p.HEARTBEAT, step, step * dt_s, {"seq": seq}))
            publisher.put(payload, attachment=self.gate.tag(p.HEARTBEAT, payload))
        return Heartbeat(beat).start()

    def _publish(self, session: zenoh.Session, topic: str, message: dict) -> None:
        """Put on a publisher declared once per topic (cheaper than session.put per call)."""
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self._publishers[topic] = session.declare_publisher(
                p.key(self.run_id, topic), encoding=zenoh.Encoding(p.ENCODING))
            self._declared.append(pub)
        payload = p.encode(message)
        pub.put(payload, attachment=self.gate.tag(topic, payload))

    def _undeclare(self) -> None:
        """The run's publishers, subscribers, queryable and token (a pool's session lives on)."""
        declared, self._declared, self._publishers = self._declared, [], {}
        for entity in reversed(declared):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - a closing session may have dropped it
                pass

    def _listen_endpoints(self) -> list[str]:
        """Where the router listens: loopback on a free (or the given) port by default; with
        a configuration file, the file's endpoints, with the port replaced if one is given."""
        if not self.zenoh_config_file:
            return [f"tcp/127.0.0.1:{self.port or free_port()}"]
        listen = json.loads(zenoh.Config.from_file(self.zenoh_config_file).get_json("listen/endpoints"))
        if isinstance(listen, dict):   # per-mode form {"router": [...], ...}
            listen = listen.get("router", [])
        if self.port:
            # "tls/0.0.0.0:7447#iface=..." -> "tls/0.0.0.0:PORT"
            listen = [e.split("#")[0].rsplit(":", 1)[0] + f":{self.port}" for e in listen]
        return list(listen)

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Liveliness callback (Zenoh's thread): note a withdrawn service token; the main
        loop checks it (_token_gone)."""
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        try:
            name = p.service_of_liveliness(self.run_id, str(sample.key_expr))
        except p.ProtocolError:   # a stranger's wildcard token (cosim/**): not one of ours
            return
        if name in p.SERVICES:
            with self._tokens_lock:
                self._tokens_gone.add(name)
            self.inbox.notify(TOKEN_GONE, once=True)

    def _token_gone(self, step: int | None) -> None:
        """A service token was withdrawn: the service died if its process has ended (a
        service we started) or no token of it is left (one started by hand). A process that
        is still there but frozen keeps its token until the link's lease expires; it is
        named by the step's timeout, as what it is."""
        self.inbox.handled(TOKEN_GONE)
        with self._tokens_lock:
            names, self._tokens_gone = sorted(self._tokens_gone), set()
        for name in names:
            proc = self.procs.get(name)
            if proc is not None:
                if proc.poll() is not None:
                    raise self._died(name, step)
            elif not self._token_present(name):
                raise self._died(name, step)
            topic = f"alive/{name}"   # a token withdrawn by someone else: counted
            self.rejected[topic] = self.rejected.get(topic, 0) + 1

    def _token_present(self, name: str) -> bool:
        try:
            return any(r.ok is not None for r in self._session.liveliness().get(
                p.liveliness_key(self.run_id, name), timeout=1.0))
        except Exception:  # noqa: BLE001 - no answer is no token
            return False

    def _wait_ready(self, inbox: Inbox) -> None:
        """Until every service has published its authenticated ready message."""
        deadline = time.monotonic() + self.scenario.orchestrator.startup_timeout_s
        ready: set[str] = set()
        ready_topics = {p.ready(name): name for name in p.SERVICES}
        while ready != set(p.SERVICES):
            dead = self._dead_service()
            if dead:
                raise self._died(dead, None)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                missing = ", ".join(sorted(set(p.SERVICES) - ready))
                raise RunError(f"service(s) {missing} not ready within "
                               f"{self.scenario.orchestrator.startup_timeout_s:.0f} s "
                               f"(see {self.out_dir / 'logs'})", service=missing, kind="startup")
            try:
                topic, payload = inbox.queue.get(timeout=min(remaining, 0.2))
            except queue.Empty:
                continue
            if topic == TOKEN_GONE:
                self._token_gone(None)
            elif topic in ready_topics:
                try:
                    message = p.decode(topic, payload)
                except p.ProtocolError:
                    self.rejected[topic] = self.rejected.get(topic, 0) + 1
                    continue
                if message["service"] == ready_topics[topic]:
                    ready.add(ready_topics[topic])

    def _step(self, session: zenoh.Session, inbox: queue.Queue, step: int) -> dict[str, dict]:
        """One step k: tick, then take the step's messages as they come until every
        producer has answered (or the step times out); returns them by topic, with the
        orchestrator's stats of the step."""
        st = self._begin_step(session, step)
        while st.pending:
            self._watch_clock(session, st)
            event = self._next_event(inbox, st)
            if event is not None:
                self._take(event, st)
        return self._end_step(session, st)

    def _begin_step(self, session: zenoh.Session, step: int) -> "_StepState":
        """Pace (real-time mode), hold the recorder, publish the tick."""
        sc, orch = self.scenario, self.scenario.orchestrator
        t_s = step * sc.dt_s
        realtime_deadline = None
        if orch.realtime:
            # Pace the cycle to wall-clock time: tick k at start + k dt (at once when behind).
            if self._t_start is None:
                self._t_start = time.perf_counter()
            tick_at = self._t_start + step * sc.dt_s
            time.sleep(max(0.0, tick_at - time.perf_counter()))
            realtime_deadline = tick_at + orch.realtime_budget_ms / 1e3
        t0 = time.perf_counter()
        # The previous step's recording waits while this loop is busy: from the tick to
        # channel/link it handles world/state and channel/link back to back; from then on
        # it mostly waits for the planner, and the writer thread can have the GIL then
        # (measured: benchmarks/NOTES.md "Recording").
        if self._recorder is not None:
            self._recorder.hold()
        self._publish(session, p.TICK, p.make(p.TICK, step, t_s, {}))
        return _StepState(step=step, t_s=t_s, t0=t0, pending={p.TICK, *self.cycle.producer},
                          timeout_at=t0 + orch.step_timeout_s, warn_at=t0 + orch.step_warn_s,
                          realtime_deadline=realtime_deadline,
                          # The orchestrator's own work this step (tick, decode, checks).
                          overhead_s=time.perf_counter() - t0)

    def _watch_clock(self, session: zenoh.Session, st: "_StepState") -> None:
        """The real-time deadline, the warning, then the timeout of the step."""
        orch = self.scenario.orchestrator
        now = time.perf_counter()
        if st.realtime_deadline is not None and now >= st.realtime_deadline \
                and p.SAFETY_COMMAND in st.pending:
            # Planner and filter must deliver by now: the filter falls back without the
            # planner (services/safety/component.py).
            self._publish(session, p.DEADLINE, p.make(p.DEADLINE, st.step, st.t_s, {}))
            st.realtime_deadline = None
        if now >= st.timeout_at:
            # The culprit is the first service in cycle order still owing a message;
            # the ones after it are waiting on it.
            first = next(t for t in self.cycle.order if t in st.pending)
            culprit = self.cycle.producer.get(first, "orchestrator")
            raise RunError(f"service '{culprit}' did not answer step {st.step} within "
                           f"{orch.step_timeout_s:g} s (missing: {', '.join(sorted(st.pending))})",
                           service=culprit, step=st.step, kind="timeout")
        if st.warn_at is not None and now >= st.warn_at:
            # The ladder: warn once, then fault at step_timeout_s. Named by its run: in a
            # batch, several runs share one stderr.
            late = sorted({self.cycle.producer.get(t, "orchestrator") for t in st.pending})
            print(f"\ncosim: warning: run {self.run_id} ({self.out_dir}): step {st.step}: "
                  f"still waiting for {', '.join(late)} after "
                  f"{orch.step_warn_s:g} s (fault at {orch.step_timeout_s:g} s)",
                  file=sys.stderr, flush=True)
            st.warn_at = None

    def _next_event(self, inbox: queue.Queue, st: "_StepState") -> tuple | None:
        """The next bus message (topic key, payload), waiting until the next clock event;
        None if nothing came. A service that died ends the run here."""
        now = time.perf_counter()
        wake = min(t for t in (st.timeout_at, st.warn_at, st.realtime_deadline) if t is not None)
        try:
            topic, payload = inbox.queue.get(timeout=max(0.001, min(wake - now, 0.2)))
        except queue.Empty:
            dead = self._dead_service()
            if dead:
                raise self._died(dead, st.step) from None
            return None
        if topic == TOKEN_GONE:
            self._token_gone(st.step)
            return None
        return topic, payload

    def _take(self, event: tuple, st: "_StepState") -> None:
        """Decode one message and file it: this step's, a late planner answer, or rejected."""
        topic, payload = event   # through the gate: one of the run's topics, authenticated
        work_started = time.perf_counter()
        if topic in (p.SHUTDOWN, p.ORCHESTRATOR_STATS, p.FAULT, p.HEARTBEAT) \
                or topic in self._ready_topics:
            return   # our own messages, echoed (the tick's echo is how the step starts)
        try:
            message = p.decode(topic, payload)
        except p.ProtocolError:
            self.rejected[topic] = self.rejected.get(topic, 0) + 1
            return
        if topic in self._planner_topics and message["step"] in self._late_planner:
            # A planner answer that missed its real-time deadline: kept, with its lateness
            # (once: a repeat of it is counted like any other duplicate).
            if (topic, message["step"]) in self._late_taken:
                self.rejected[topic] = self.rejected.get(topic, 0) + 1
                return
            self._late_taken.add((topic, message["step"]))
            missed_at = self._late_planner[message["step"]]
            self.late_messages.append((topic, message, (work_started - missed_at) * 1e3))
            return
        if message["step"] != st.step or topic in st.produced:
            self.rejected[topic] = self.rejected.get(topic, 0) + 1
            return
        st.produced[topic] = message
        self._partial[topic] = message
        st.pending.discard(topic)
        if topic == p.CHANNEL_LINK and self._recorder is not None:
            self._recorder.release()
        if topic == p.SAFETY_COMMAND:
            st.safety_arrival = work_started
            # nominal_source is part of the safety filter's command: only it knows whether
            # it acted on the planner's command or on its deadline fallback.
            if message["nominal_source"] != "planner":
                # The step goes on without the planner; its answer is recorded when it comes.
                st.pending -= self._planner_topics
                self._late_planner[st.step] = work_started
        st.overhead_s += time.perf_counter() - work_started

    def _end_step(self, session: zenoh.Session, st: "_StepState") -> dict[str, dict]:
        """Release the recorder and add the orchestrator's stats of the step."""
        sc, orch = self.scenario, self.scenario.orchestrator
        if self._recorder is not None:
            self._recorder.release()
        cycle_ms = (time.perf_counter() - st.t0) * 1e3
        # The services' own compute this step, from the bus statistics every scheduler
        # publishes (NaN when a late planner's have not come yet).
        compute_ms = sum(st.produced[t]["compute_ms"] if t in st.produced else math.nan
                         for t in map(p.bus_stats, p.SERVICES))
        if orch.realtime:
            budget_end = self._t_start + st.step * sc.dt_s + orch.realtime_budget_ms / 1e3
            slack_ms = (budget_end - st.safety_arrival) * 1e3
        else:
            slack_ms = sc.dt_s * 1e3 - compute_ms   # against the cycle it would have in real time
        wall = lambda ms: min(max(ms, 0.0), p.WALL_LIMIT_MS)  # noqa: E731 - the schema's range
        stats = p.make(p.ORCHESTRATOR_STATS, st.step, st.t_s, {
            "cycle_ms": wall(cycle_ms),
            "wait_ms": wall(cycle_ms - compute_ms) if math.isfinite(compute_ms) else wall(cycle_ms),
            # + the recording of the previous step, measured in run()
            "overhead_ms": wall(st.overhead_s * 1e3 + self._last_record_ms),
            "slack_ms": min(max(slack_ms, -1e9), 1e9) if math.isfinite(slack_ms) else -1e9})
        # Published for live viewers; recorded from here (its echo is ignored above).
        self._publish(session, p.ORCHESTRATOR_STATS, stats)
        st.produced[p.ORCHESTRATOR_STATS] = stats
        return st.produced


@dataclass
class _StepState:
    """What the orchestrator tracks while one step is under way."""
    step: int
    t_s: float
    t0: float                          # wall clock at the tick
    pending: set[str]                  # topics of the step not yet received
    timeout_at: float
    warn_at: float | None
    realtime_deadline: float | None
    overhead_s: float
    produced: dict[str, dict] = field(default_factory=dict)
    safety_arrival: float | None = None


def format_progress(scenario: Scenario) -> Callable[[int, dict], None]:
    """A one-line progress display on stderr (overwritten in place on a terminal)."""
    tty = sys.stderr.isatty()
    total = scenario.max_steps
    gx, gy = scenario.robot.goal

    def show(step: int, produced: dict) -> None:
        r = produced[p.WORLD_STATE]["robot"]
        dist = math.hypot(r["x_m"] - gx, r["y_m"] - gy)
        line = (f"step {step:4d}/{total}  t = {step * scenario.dt_s:5.1f} s  "
                f"{dist:5.2f} m to goal  buffer {produced[p.WORLD_STATE]['buffer_Mb']:5.0f} Mb")
        if tty:
            print("\r" + line, end="", file=sys.stderr, flush=True)
        elif step % 50 == 0:
            print(line, file=sys.stderr, flush=True)

    return show
