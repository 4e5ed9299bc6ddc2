"""Regenerate docs/protocol.md from the protocol itself: python docs/make_protocol_md.py

The step table comes from the components' contracts (services/dataflow.py), the field
tables from ``protocol.SCHEMAS``, so the document cannot drift from the code
(tests/test_protocol.py checks that the file is what this script writes). The prose
around them lives here.
"""

from __future__ import annotations

import math
from pathlib import Path

from services import dataflow
from services import protocol as p
from services.registry import component_class
from services.runtime import ROUTER_ACCEPT_PENDING, ROUTER_ACCEPT_TIMEOUT_MS

INTRO = f"""# Protocol (version {p.PROTOCOL_VERSION})

`services/protocol.py` owns the protocol: it is the only module that spells a key, its
`SCHEMAS` table defines every field, and its codecs are the only translations between
messages and the cores' types. This page is generated from it (`docs/make_protocol_md.py`;
`tests/test_protocol.py` fails if the two differ).

## Transport
- Eclipse Zenoh 1.x. The orchestrator's session runs in **router** mode and listens on
  `tcp/127.0.0.1:PORT` (a free port by default); each service runs in **client** mode
  connected to that endpoint. Multicast scouting is off and nothing listens on another
  interface. No separately installed router.
- Payloads are msgpack maps (encoding `{p.ENCODING}`); a body's fields are in the order
  of its table below.
- Keys: `{p.ROOT}/<run_id>/<topic>`. A run id is {p.RUN_ID_RULE}; two runs with different
  ids never share a key.

## Run life cycle
1. The orchestrator creates the run's secret ({p.SECRET_BYTES} random bytes), declares a
   queryable on `{p.ROOT}/<run_id>/orchestrator/config` that replies with the run's
   resolved scenario (msgpack of the settings dict), tagged (below), and starts beating:
   `{p.HEARTBEAT}` every {p.HEARTBEAT_PERIOD_S:g} s of wall-clock time from a thread of its
   own, `seq` 1, 2, ..., until the run closes. Beats are liveness, not simulation: they are
   not recorded (the trace would then depend on wall-clock time).
2. Each service starts (`cosim service NAME --run-id ID --endpoint tcp/127.0.0.1:PORT
   --secret-stdin`; the orchestrator writes the secret into its stdin), queries the config
   (an untagged or wrongly tagged reply is ignored), builds its core, subscribes to its
   inputs, declares the liveliness token `{p.ROOT}/<run_id>/alive/<service>` and publishes
   `<service>/ready`.
3. With the four services' ready messages in, the orchestrator ticks step 0, 1, ... (below).
4. At the end it publishes `{p.SHUTDOWN}`; the services undeclare their tokens and exit
   (SIGTERM, then SIGKILL, for one that does not).

In a batch (`cosim compare`, `cosim sweep`) the services outlive a run: each worker keeps
four processes started with `--pool` (orchestrator/pool.py) and the router session. For
every run the orchestrator writes one line to each service's stdin, with the run's id, its
secret and its log file; the service then does steps 2-4 for that run on its open session
(fresh components from the run's scenario, every run entity undeclared at the end) and
reads the next line. End of stdin ends it. A run that fails in any way stops the pool's
processes, and the next run starts new ones.

A service whose process ends (or, for one started by hand, whose last token is withdrawn)
ends the run as "died"; a step whose messages do not all arrive within
`orchestrator.step_timeout_s` ends it as "timeout", naming the first service in cycle order
that still owes a message (a frozen process keeps its token until the link's lease expires:
it is reported as the timeout it is). Either way the error names the service and the step
(exit code 1) and the orchestrator publishes `{p.FAULT}`. A service leaves on the
orchestrator's shutdown, when the orchestrator's process is gone (a service it started), or
when it has heard no new beat for {p.HEARTBEAT_SILENCE_S:g} s of its own idle time (a
frozen, cut-off or vanished orchestrator: cosim's services leave within 5 s of its last
beat). The orchestrator beats while a step is slow, so a long solve is never taken for a
frozen orchestrator; the silence is counted in time the service spent waiting, so a
service that was itself stalled does not take its own stall for the orchestrator's. Only a
beat with a higher `seq` than any before counts. A service in another language may ignore
the beats; it then needs its own way to notice a frozen orchestrator.

## Who may open a session
On loopback (the default) the run's router, and a batch's pool router, admits only Zenoh
sessions that log in (Zenoh's user-password authentication) as `{p.TRANSPORT_USER}` with a
password derived from the secret below (`transport_password`: a keyed BLAKE2b of a fixed
label, so it gives nothing of the secret away; a pool's router uses the pool's own secret,
handed to its services as the first line on their stdin). A stranger on the port cannot
open a session at all, so it can send nothing, declare no token, subscriber or queryable,
and cannot flood the router: a flood of small messages from a session that could connect
made a service miss its tick (measured: 7 of 7 runs failed), and subscribers that stop
reading made the router's close time out. TCP connections that never finish Zenoh's
handshake each hold one of the router's {ROUTER_ACCEPT_PENDING} handshake slots for at most
{ROUTER_ACCEPT_TIMEOUT_MS / 1000:g} s (with Zenoh's defaults, 101 of them kept every service
out). With `--zenoh-config` (deploy/) the configuration
decides who connects (mutual TLS). Not covered: a run that reuses an earlier run's id and secret
file (`--run-id` with services started by hand): the earlier run's recorded messages are
then valid in the new one, so give each run its own id or a new secret file.

## Authenticity
Any session on the run's router could publish on a run's keys, so every
message of a run carries, as its Zenoh attachment, a {p.TAG_BYTES}-byte tag: keyed BLAKE2b
with the run's secret over the key (length-prefixed) and the payload (which holds the
step). Only the run's own processes hold the secret: the orchestrator hands it to the
services it starts through a pipe on their stdin, never in argv, the environment or a key;
a service started by hand reads it from a file only its user can read (`--secret-file`,
mode 600; `cosim run --external-services --secret-file FILE` creates it). A receiver drops,
on the transport's thread and before decoding, a sample whose key is not one of the run's
topics, whose payload is longer than the topic's largest valid message, or whose tag is
missing or wrong; the drops are counted with the rejections. This covers the control keys
(shutdown, deadline, heartbeat, fault, config) and readiness (`<service>/ready`) too;
liveliness tokens cannot carry a tag, so the orchestrator takes a withdrawn service token
only as a hint that it checks (the process, or a liveliness query). The run's own
processes trust each other: the tag says "from this run", not which of its processes
sent it.

## One step k
Every message carries the header `v` (protocol version), `step` (k) and `t_s` (k dt,
simulated time). The messages of one step are produced in this order, each after the
inputs it waits for (derived from the services' contracts, `services/dataflow.py`):
"""

MIDDLE = f"""
An input `topic k-1` is the previous step's message (the world applies the filtered
command and the rate sent in step k-1 to produce the state of step k). The planner does
not use the measured link (its NMPC predicts the channel from the expected gain); it
waits for it so that the order within a step is total, which makes every recording of a
seed identical. In real-time mode (`cosim run --realtime`) the orchestrator publishes
`{p.DEADLINE}` when the planner has not answered within `orchestrator.realtime_budget_ms`;
the safety filter then answers with a fallback (`nominal_source`).

The last step of a run (goal reached or time limit) is recorded whole, but its commands
are never applied; summaries count the applied steps 0..K-1.

## Determinism
Only topics ending in `/stats` carry wall-clock figures (a test checks that no other
schema has an `_ms` field). Every other message is a function of the scenario and the
seed: the same scenario and seed give identical messages (topic, log time, payload),
every time (`tests/test_lockstep.py`).

## Validation
`protocol.decode` rejects, with `ProtocolError`: a payload longer than its topic's largest
valid message (`MAX_PAYLOAD_BYTES`, derived from the schema below); bytes that are not
msgpack; a message that is not a map; a missing or unknown field; a wrong type (a boolean is
not a number); NaN or infinite numbers; values outside the schema's range; another protocol
version; an unknown topic. A service counts rejections per topic (in its `bus/stats`) and
never applies them; the orchestrator also rejects a message of another step than the
current one and a duplicate. The world clamps a command or rate outside what the robot and
the radio can do to their limits before applying it, and counts it.

Steps are applied in order: a service accepts messages from one step behind to one step
ahead of the newest it has seen, holds a message for a step it has not reached, and fires
each reaction for step k only after it fired for k-1. A second message for a (topic, step)
it already holds is refused; with the tags, only a repeat of the genuine message can get
that far.

## Recording (MCAP)
`DIR/trace.mcap` has one channel per topic, named `/{p.ROOT}/<topic>` in every run (the run id
is in each channel's metadata, `run_id`, and in the `run` metadata record),
message encoding `json` with a `jsonschema` schema per topic (the fields below: msgpack is
not an MCAP well-known encoding, JSON is, so Foxglove and the `mcap` Python reader read it
without a custom decoder). `log_time` and `publish_time` are the simulated time in
nanoseconds. Metadata records: `scenario` (`toml`: the file as written, `resolved_json`:
the settings after overrides), `versions` (package versions, protocol), `run` (run id,
endpoint, command line, the services it did not start), `method` (the planner method: name,
label, role, class, where it comes from; services/methods.py). The writer closes a chunk after every step and ends the file with a
provisional footer until the real one is written, so the file opens at any moment. Beside
these channels the trace holds a Foxglove view of the run on stable topics (`/scene`, `/tf`,
`/robot/pose`, `/robot/path`, `/plan`: Foxglove's own protobuf schemas; `/series`: JSON),
derived from the protocol messages (`orchestrator/scene.py`); `read_messages` yields the
protocol channels only.

```python
from orchestrator.recorder import read_messages, read_metadata
for key, log_time_ns, message in read_messages("runs/x/trace.mcap"):
    ...
```

## A service of your own
Any program that does the following takes a service's place in a run (a worked example in
one file, importing nothing of this project: `examples/external_planner/planner.py`; it is
run in `tests/test_methods.py`). Start the run with
`cosim run SCENARIO --external NAME --port PORT --run-id ID --secret-file FILE`: it starts
the other services, creates FILE if it is missing, and waits `orchestrator.startup_timeout_s`
for NAME.

1. **The secret.** FILE holds one line of 64 hex digits (32 bytes). Refuse a file that its
   group or others may read or write (`mode & 0o077`), as the built-in services do.
2. **The session.** A Zenoh 1.x client connected to `tcp/127.0.0.1:PORT` only, multicast
   scouting off, logged in with usrpwd: user `{p.TRANSPORT_USER}`, password the hex digest of
   BLAKE2b (digest size 24, keyed with the secret) of the bytes `cosim zenoh usrpwd`
   (Zenoh configuration keys `transport/auth/usrpwd/user` and `.../password`).
3. **Keys and tags.** Every key is `{p.ROOT}/ID/<topic>`. Every sample carries as its
   attachment the 16-byte BLAKE2b tag keyed with the secret (digest size 16, not a cut
   longer digest) over: the length of the full key in UTF-8 as 2 bytes big-endian, the key,
   the payload. Check it on every sample you take, and never publish the same payload
   twice on one key (receivers drop a tag they have seen recently).
4. **The scenario.** Query `{p.ROOT}/ID/{p.CONFIG}` (target all, no consolidation, so a
   stranger's queryable cannot hide the orchestrator's) and take the reply whose tag is
   right: its payload is the msgpack map of the resolved scenario (the keys of
   docs/scenarios.md, plus `name`, `dt_s`, `max_duration_s`, `seed`), not a protocol
   message (no header).
5. **Joining.** Subscribe to the topics the service reads (the table above) and to
   `{p.SHUTDOWN}` and `{p.HEARTBEAT}`; declare the liveliness token `{p.ROOT}/ID/alive/NAME`;
   then publish `NAME/ready` (header step 0, `t_s` 0.0; body `service` = NAME, `pid`). Only
   after the subscriptions exist: the first tick follows at once.
6. **Each step k.** When a reaction's inputs for k are in, publish its outputs with the
   header `v` = {p.PROTOCOL_VERSION}, `step` = k and the `t_s` of its inputs, then `NAME/bus/stats`
   for k: the orchestrator waits for every output of the step, stats included, and ends the
   run if one does not come within `orchestrator.step_timeout_s`; outside real-time mode it
   refuses an answer for another step than the current one.
7. **Leaving.** On an authenticated `{p.SHUTDOWN}` (its header says step 0 whatever the
   step), or after {p.HEARTBEAT_SILENCE_S:g} s spent waiting without a heartbeat whose `seq` is newer than the
   last one seen.

Types are strict: an integer field takes an integer (not `0.0`), a boolean is not a
number, and map keys are strings. A planner keeps the rate step limit
(`channel.rate_accel_max_Mbps2`) itself: the world clamps the speed and turn-rate steps and
the rate sent, not the rate commanded. A planner's plan may have one stage; the safety
filter's real-time fallback uses the plan's second input when there is one. The run's
summary and trace metadata name the services it did not start (`external_services`);
its `method` is still the scenario's `planner.method`.

## Fields
Units are in the field names. Ranges are what `decode` accepts.
"""

#: What a field's name and range do not say.
NOTES = {
    "world/state.lost_Mb": "cumulative",
    "world/state.sent_Mb": "cumulative",
    "world/state.last_command": "applied in step k-1; at k = 0: 0, 0, psi",
    "world/state.obstacles": "true positions, nominal velocities",
    "channel/link.path_gain_dB": "H_PL,dB (negative)",
    "channel/link.fading_dB": "10 log10 |h|^2",
    "planner/command.plan": "[x_m, y_m] for j = 0..N",
    "planner/command.plan_v_mps": "j = 0..N-1",
    "planner/command.plan_omega_radps": "j = 0..N-1",
    "planner/command.plan_rate_Mbps": "j = 0..N-1",
    "planner/command.plan_buffer_Mb": "j = 0..N",
    "safety/command.nominal_source": "planner, previous_plan or brake",
    "safety/command.min_barrier_m2": "min over obstacles of h = |p - p_o|^2 - r_safe^2; 1e12 "
                                     "without obstacles",
    "channel/tx.rate_max_power_Mbps": "R^P_max at the realised CNR",
    "orchestrator/stats.cycle_ms": "tick to the step's last message",
    "orchestrator/stats.wait_ms": "cycle minus the services' compute",
    "orchestrator/stats.slack_ms": "real-time mode: deadline minus the arrival of "
                                   "safety/command (negative: late)",
    "orchestrator/fault.stop": "actuators stop (v = omega = 0, no transmission)",
    **{f"{p.ready(svc)}.pid": "the service's process id" for svc in p.SERVICES},
}


def _number(x: float) -> str:
    return "inf" if x == math.inf else "-inf" if x == -math.inf else f"{x:g}"


def _spec(spec) -> str:
    if isinstance(spec, p.Num):
        if spec.lo == -math.inf and spec.hi == math.inf:
            return "number"
        return f"number in [{_number(spec.lo)}, {_number(spec.hi)}]"
    if isinstance(spec, p.Int):
        return f"integer in [{spec.lo}, {spec.hi:g}]" if spec.hi > 1e12 else \
            f"integer in [{spec.lo}, {spec.hi}]"
    if isinstance(spec, p.Bool):
        return "boolean"
    if isinstance(spec, p.Str):
        return f"string (<= {spec.max_len} characters)"
    if isinstance(spec, p.Obj):
        return "{" + ", ".join(f"{k}: {_spec(v)}" for k, v in spec.fields.items()) + "}"
    if isinstance(spec, p.List):
        return f"list (<= {spec.max_len}) of {_spec(spec.item)}"
    if isinstance(spec, p.Tuple):
        return "[" + ", ".join(_spec(s) for s in spec.items) + "]"
    raise TypeError(spec)   # pragma: no cover


def _inputs_of(topic: str, cycle: dataflow.Cycle) -> str:
    service = cycle.producer.get(topic)
    if service is None:
        return "-"
    for reaction in component_class(service).contract:
        if topic in reaction.outputs:
            names = [t if off == 0 else f"{t} k{off:+d}".replace("+", "") for t, off in reaction.inputs]
            if reaction.deadline:
                names.append(f"or {reaction.deadline} (then without {', '.join(reaction.optional)})")
            return ", ".join(names)
    return "(all its reactions of the step)"   # bus/stats


def render() -> str:
    cycle = dataflow.cycle()
    rows = ["| # | topic | producer | waits for |", "|---|---|---|---|"]
    for i, topic in enumerate(cycle.order, 1):
        rows.append(f"| {i} | `{topic}` | {cycle.producer.get(topic, 'orchestrator')} | "
                    f"{_inputs_of(topic, cycle)} |")
    rows.append(f"| - | `{p.ORCHESTRATOR_STATS}` | orchestrator | the whole step |")
    fields = []
    others = [t for t in p.SCHEMAS if t not in cycle.order]
    for topic in (*cycle.order, *others):
        schema = p.SCHEMAS[topic]
        fields.append(f"\n### `{topic}`\n")
        if not schema:
            fields.append("Header only.\n")
            continue
        fields.append("| field | type | note |\n|---|---|---|")
        for name, spec in schema.items():
            note = NOTES.get(f"{topic}.{name}", "")
            fields.append(f"| `{name}` | {_spec(spec).replace('|', chr(92) + '|')} | "
                          f"{note.replace('|', chr(92) + '|')} |")
    return INTRO + "\n" + "\n".join(rows) + "\n" + MIDDLE + "\n".join(fields) + "\n"


PATH = Path(__file__).with_name("protocol.md")


def main() -> None:
    PATH.write_text(render())
    print(f"wrote {PATH} ({len(p.SCHEMAS)} topics)")


if __name__ == "__main__":
    main()
