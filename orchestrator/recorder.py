"""MCAP recording of a run: one channel per topic (``/cosim/<topic>``, the same in every
run; the run id is in the metadata), log_time = simulated time.

Messages travel as msgpack on the bus; in the MCAP file each one is stored as JSON with a
JSON Schema derived from the protocol's schema, which Foxglove and the ``mcap`` Python
reader both read without a custom decoder (msgpack is not an MCAP well-known encoding).
The conversion is lossless for our messages (numbers, booleans, strings, lists, maps).

The scenario (the file as written, and the resolved settings) and the package versions
are MCAP metadata records. The writer flushes a chunk after every step, so a crash loses
at most the step in progress; and the file is a valid MCAP after every step, not only at
the end (_CrashSafeFile): a run killed with SIGKILL leaves a trace that the official reader
(``mcap.reader.make_reader``) opens as it is, up to the last completed step.

Encoding and writing happen on a writer thread, off the orchestrator's critical path: the
orchestrator hands over the step's messages and goes on with the next tick while the
thread writes and flushes them (a few tenths of a millisecond, holding the GIL); the
orchestrator holds the thread (``hold``/``release``) while it relays the start of the next
step, so the writing happens while the planner computes. ``close`` releases it and drains
the queue before finishing the file. Errors on the writer thread are raised on the next
call.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import threading
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Iterator

from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import DataEnd, Footer
from mcap.writer import MCAP0_MAGIC, CompressionType, IndexType, Writer

from orchestrator import scene
from orchestrator.live import LiveView
from orchestrator.scene import SceneBuilder
from services.trace_limits import check_trace, loads_message
from services import methods
from services import protocol as p
from services.settings import Scenario

PACKAGES = ("mmwave-cosim", "eclipse-zenoh", "casadi", "clarabel", "numpy", "msgpack", "mcap",
            "foxglove-sdk")


def _json_schema(spec) -> dict:
    if isinstance(spec, p.Num):
        return {"type": "number"}
    if isinstance(spec, p.Int):
        return {"type": "integer"}
    if isinstance(spec, p.Bool):
        return {"type": "boolean"}
    if isinstance(spec, p.Str):
        return {"type": "string"}
    if isinstance(spec, p.Obj):
        return _object_schema(spec.fields)
    if isinstance(spec, p.List):
        return {"type": "array", "items": _json_schema(spec.item)}
    if isinstance(spec, p.Tuple):
        return {"type": "array", "items": [_json_schema(s) for s in spec.items]}
    raise TypeError(spec)


def _object_schema(fields: dict) -> dict:
    return {"type": "object", "properties": {k: _json_schema(v) for k, v in fields.items()},
            "required": list(fields)}


def topic_schema(topic: str) -> dict:
    return {"title": topic, **_object_schema({**p.HEADER, **p.SCHEMAS[topic]})}


def package_versions() -> dict[str, str]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def _provisional_end() -> bytes:
    """What ends the file between steps: a DataEnd, a Footer that points to no summary
    section, and the closing magic. A reader that finds no summary reads the records in
    order (mcap's SeekingReader falls back to its NonSeekingReader)."""
    builder = RecordBuilder()
    DataEnd(data_section_crc=0).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    return builder.end() + MCAP0_MAGIC


class _CrashSafeFile:
    """The stream the MCAP writer writes to.

    Its bytes collect in memory; each flush (one per step) writes them with one pwrite at
    the end of the data so far, followed by the provisional end, which the next flush
    overwrites. Killed at any moment, the file therefore ends either in the previous
    step's provisional end or in this one's: it opens with make_reader, with every step
    recorded up to the last flush. ``close`` writes the real end (summary and footer) and
    cuts off what is left of the provisional one.

    Why not the writer's own file: mcap's Writer writes a chunk in several writes, and a
    file without a footer cannot be opened (RecordLengthLimitExceeded), which is what a
    SIGKILL left before.
    """

    _END = _provisional_end()

    def __init__(self, path: Path):
        # Written under a fresh name beside it, which the first flush renames into place:
        # PATH never exists without at least its header and an end (a process killed
        # between the open and the first flush left an empty PATH, which no reader opens),
        # and a symlink planted at PATH is replaced, never followed.
        path = Path(path)
        self._path = path
        self._staging: Path | None = path.with_name(f".{path.name}.{os.getpid()}.{id(self):x}.new")
        self._fd = os.open(self._staging, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
        self._pos = 0               # where the data written so far ends in the file
        self._pending = bytearray()

    def write(self, data) -> int:
        self._pending += data
        return len(data)

    def tell(self) -> int:
        return self._pos + len(self._pending)

    def flush(self, final: bool = False) -> None:
        if self._fd < 0:
            return
        data = bytes(self._pending) + (b"" if final else self._END)
        written = 0
        while written < len(data):
            written += os.pwrite(self._fd, data[written:], self._pos + written)
        self._pos += len(self._pending)
        self._pending.clear()
        if self._staging is not None:
            os.replace(self._staging, self._path)
            self._staging = None

    def close(self) -> None:
        if self._fd < 0:
            return
        self.flush(final=True)
        os.ftruncate(self._fd, self._pos)
        os.close(self._fd)
        self._fd = -1


class Recorder:
    def __init__(self, path: Path, run_id: str, scenario_text: str, scenario_resolved: dict,
                 extra_metadata: dict[str, str] | None = None, scenario: "Scenario | None" = None,
                 live: "LiveView | None" = None):
        self.path = Path(path)
        self.run_id = run_id
        # With the scenario, each step also gets its Foxglove scene and series
        # (orchestrator/scene.py), built on the writer thread.
        self._scene = SceneBuilder(scenario) if scenario is not None else None
        # cosim run --live: every message written is also served to Foxglove (orchestrator/live.py)
        self._live = live
        self._file = _CrashSafeFile(self.path)
        # Chunks stay small (we flush every step anyway); zstd keeps the file compact.
        # No message indexes: a chunk holds one step, so they would not speed up a read,
        # and the writer keeps a dict of them per chunk until the end (~1.5 kB per step:
        # memory that grew with run length; measured in benchmarks/NOTES.md "Memory").
        self._writer = Writer(self._file, chunk_size=256 * 1024, compression=CompressionType.ZSTD,
                              index_types=IndexType.ALL & ~IndexType.MESSAGE)
        self._writer.start(profile="", library="mmwave-cosim")
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self.count = 0
        self._writer.add_metadata("scenario", {"toml": scenario_text,
                                               "resolved_json": json.dumps(scenario_resolved)})
        self._writer.add_metadata("versions", {**package_versions(),
                                               "protocol": str(p.PROTOCOL_VERSION)})
        self._writer.add_metadata("run", {"run_id": run_id, **(extra_metadata or {})})
        if scenario is not None:   # which planner method ran, and from where (a plugin's package)
            self._writer.add_metadata("method", methods.record(scenario.planner.method))
        self._writer.flush()
        self._file.flush()   # from here on the trace opens, with its scenario and versions
        self._closed = False
        self._jobs: queue.Queue = queue.Queue()
        # hold()/release(): the orchestrator holds the writer while it is busy (a job on
        # this thread takes the GIL from the orchestrator's loop), see Lockstep._step.
        self._may_write = threading.Event()
        self._may_write.set()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="mcap-writer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ writer thread
    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._may_write.wait()
            if self._error is not None:
                continue   # keep draining; the error is reported to the caller
            try:
                kind, *args = job
                if kind == "msg":
                    self._write_now(*args)
                elif kind == "meta":
                    self._writer.add_metadata(*args)
                elif kind == "flush":
                    self._writer.flush()
                elif kind == "step":
                    messages, produced = args
                    for topic, message in messages:
                        self._write_now(topic, message)
                    if produced is not None:
                        self._write_view(produced)
                    self._writer.flush()
            except BaseException as exc:  # noqa: BLE001 - handed to the caller
                self._error = exc

    def _raise_pending(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"writing {self.path} failed: {self._error}") from self._error

    def _write_now(self, topic: str, message: dict) -> None:
        log_time = int(round(message["t_s"] * 1e9))
        self._sequence += 1
        data = json.dumps(message).encode()
        self._writer.add_message(self._channel(topic), log_time=log_time, data=data,
                                 publish_time=log_time, sequence=self._sequence)
        if self._live is not None:
            self._live.log(p.trace_topic(topic), data, log_time)

    def _write_view(self, produced: dict[str, dict]) -> None:
        log_time = int(round(produced[p.WORLD_STATE]["t_s"] * 1e9)) if p.WORLD_STATE in produced else 0
        for topic, message in self._scene.step(produced):
            if isinstance(message, dict):
                channel = self._view_channel(topic, "jsonschema", json.dumps(scene.SERIES_SCHEMA).encode(),
                                             scene.TOPICS[topic], "json")
                data = json.dumps(message).encode()
            else:
                schema = type(message).get_schema()
                channel = self._view_channel(topic, schema.encoding, schema.data, schema.name, "protobuf")
                data = message.encode()
            self._sequence += 1
            self._writer.add_message(channel, log_time=log_time, data=data, publish_time=log_time,
                                     sequence=self._sequence)
            if self._live is not None:
                self._live.log(topic, data, log_time)

    def _view_channel(self, topic: str, schema_encoding: str, schema_data: bytes, schema_name: str,
                      message_encoding: str) -> int:
        if topic not in self._channels:
            schema_id = self._writer.register_schema(name=schema_name, encoding=schema_encoding,
                                                     data=schema_data)
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=message_encoding, schema_id=schema_id)
            if self._live is not None:
                self._live.advertise(topic, schema_name, schema_encoding, schema_data, message_encoding)
        return self._channels[topic]

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            schema_data = json.dumps(topic_schema(topic)).encode()
            schema_id = self._writer.register_schema(name=topic, encoding="jsonschema", data=schema_data)
            self._channels[topic] = self._writer.register_channel(
                topic=p.trace_topic(topic), message_encoding="json", schema_id=schema_id,
                metadata={"run_id": self.run_id})
            if self._live is not None:
                self._live.advertise(p.trace_topic(topic), topic, "jsonschema", schema_data, "json")
        return self._channels[topic]

    # ------------------------------------------------------------------ API (any thread)
    def write(self, topic: str, message: dict) -> None:
        self._raise_pending()
        self._jobs.put(("msg", topic, message))
        self.count += 1

    def write_step(self, messages: list[tuple[str, dict]], produced: dict[str, dict] | None) -> None:
        """A whole step in one hand-over: its messages in order, its view (from
        ``produced``; nothing without a scenario) and the flush. One job wakes the writer
        thread once per step, not once per message (each wake-up is a GIL hand-over that
        the orchestrator's next tick waits for)."""
        self._raise_pending()
        self.count += len(messages)
        view = dict(produced) if produced is not None and self._scene is not None else None
        self._jobs.put(("step", list(messages), view))

    def hold(self) -> None:
        """Keep the writer thread from starting new jobs until release()."""
        self._may_write.clear()

    def release(self) -> None:
        self._may_write.set()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._jobs.put(("meta", name, data))

    def flush(self) -> None:
        """Flush once everything handed over so far is written (asynchronously)."""
        self._raise_pending()
        self._jobs.put(("flush",))

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.release()
            self._jobs.put(None)
            self._thread.join()
            try:
                self._writer.finish()
            finally:
                self._file.close()
            self._raise_pending()


def read_messages(path: str | Path, log_time_order: bool = False) -> Iterator[tuple[str, int, dict]]:
    """(key, log_time_ns, message) for every protocol message of a recorded run, in file
    order (the Foxglove scene and series channels are left out). The key is the message's
    Zenoh key in its run, ``cosim/<run_id>/<topic>`` (the run id from the channel's metadata).
    A file beyond services/trace_limits.py's limits is a TraceLimitError."""
    check_trace(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=log_time_order):
            topic = p.topic_of_trace(channel.topic)
            if topic is None:
                continue
            run_id = channel.metadata.get("run_id")
            key = p.key(run_id, topic) if run_id else channel.topic
            yield key, message.log_time, loads_message(message.data)


def deterministic_digest(path: str | Path) -> tuple[str, int]:
    """(SHA-256 hex, count) over every non-stats protocol message of a trace: its topic without the
    run id, its log time and its recorded bytes. Two runs of the same scenario and seed
    have the same digest; so do two versions of the code that change no result."""
    digest, count = hashlib.sha256(), 0
    check_trace(path)
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = p.topic_of_trace(channel.topic)
            if topic is None or p.is_stats(topic):
                continue   # the Foxglove view is derived from the protocol messages
            for part in (topic.encode(), str(message.log_time).encode(), message.data):
                digest.update(len(part).to_bytes(8, "little"))
                digest.update(part)
            count += 1
    return digest.hexdigest(), count


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    check_trace(path)
    with open(path, "rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def recover(src: str | Path, dst: str | Path) -> dict:
    """Rebuild a readable MCAP from a file whose writer was killed.

    A killed writer leaves no summary section, and its last chunk may be cut off, so the
    file cannot be opened with ``make_reader``. Its records are read in order with the
    non-seeking stream reader (chunks are decompressed into their records); every intact
    schema, channel, message and metadata record is written to a new, finished file, and
    reading stops at the first truncated or corrupt record.
    Returns counts: messages, metadata, and whether the end of the input was clean.
    """
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    from mcap.writer import MCAP0_MAGIC

    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise ValueError("write the recovered trace to another file")
    with open(src, "rb") as f:
        head = f.read(len(MCAP0_MAGIC))
    if head != MCAP0_MAGIC:   # checked before dst is created: nothing to recover from
        raise ValueError(f"{src}: not an MCAP file (it does not start with the MCAP magic "
                         "bytes); nothing written")
    check_trace(src)   # before dst exists: a file beyond the limits is refused, not inflated
    counts = {"messages": 0, "metadata": 0, "clean_end": True, "error": ""}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, compression=CompressionType.ZSTD)
        writer.start(profile="", library="mmwave-cosim recover")
        try:
            for record in StreamReader(fin, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0),
                        dict(record.metadata))
                elif isinstance(record, Message) and record.channel_id in channel_ids:
                    writer.add_message(channel_ids[record.channel_id], log_time=record.log_time,
                                       data=record.data, publish_time=record.publish_time,
                                       sequence=record.sequence)
                    counts["messages"] += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    counts["metadata"] += 1
        except Exception as exc:  # noqa: BLE001 - a truncated tail is what we are here for
            counts["clean_end"] = False
            counts["error"] = f"{type(exc).__name__}: {exc}"[:300]
        writer.finish()
    return counts


def trace_info(path: str | Path) -> dict:
    """What `cosim trace info` prints: the file (duration, steps, channels with their schema
    and message counts), its metadata (run, scenario, versions) and the run's outcome
    recomputed from the trace alone (orchestrator/metrics.py, as summary.json has it)."""
    from orchestrator import metrics
    path = Path(path)
    channels: dict[int, dict] = {}
    steps: set[int] = set()
    first = last = None
    check_trace(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = channels.setdefault(channel.id, {
                "topic": channel.topic, "schema": schema.name if schema else "",
                "encoding": channel.message_encoding, "messages": 0})
            entry["messages"] += 1
            first = message.log_time if first is None else min(first, message.log_time)
            last = message.log_time if last is None else max(last, message.log_time)
            # A step counts once the world has produced its state (a run stopped during
            # start-up has a fault record and no step).
            if p.topic_of_trace(channel.topic) == p.WORLD_STATE:
                steps.add(loads_message(message.data)["step"])
    meta = read_metadata(path)
    resolved = json.loads(meta.get("scenario", {}).get("resolved_json", "null") or "null")
    outcome = None
    if resolved is not None and steps:
        scenario = Scenario.from_dict(resolved)
        run_id = meta.get("run", {}).get("run_id", "")
        s = metrics.summarize(scenario, ((p.topic_of(run_id, k), m) for k, _t, m in read_messages(path)))
        outcome = {k: s[k] for k in ("reached_goal", "steps", "duration_s", "motion_energy_J",
                                     "comm_energy_J", "total_energy_J", "sent_Mb", "lost_Mb",
                                     "final_buffer_Mb", "nlos_tx_steps", "power_violations",
                                     "min_clearance_m", "collisions", "cbf_interventions",
                                     "cbf_infeasible")}
    return {
        "file": str(path), "bytes": path.stat().st_size,
        "start_s": (first or 0) / 1e9, "end_s": (last or 0) / 1e9,
        "duration_s": ((last or 0) - (first or 0)) / 1e9, "steps": len(steps),
        "channels": sorted(channels.values(), key=lambda c: c["topic"]),
        "run": meta.get("run", {}), "versions": meta.get("versions", {}),
        "scenario": {"name": (resolved or {}).get("name"), "seed": (resolved or {}).get("seed"),
                     "method": ((resolved or {}).get("planner") or {}).get("method")},
        "fault": meta.get("fault"), "outcome": outcome,
    }


def format_trace_info(info: dict) -> str:
    lines = [f"file:      {info['file']} ({info['bytes'] / 1e6:.2f} MB)",
             f"run:       {info['run'].get('run_id', '?')}  ({info['run'].get('command', '')})",
             f"scenario:  {info['scenario']['name']}, method {info['scenario']['method']}, "
             f"seed {info['scenario']['seed']}",
             f"time:      {info['start_s']:.1f} s to {info['end_s']:.1f} s of simulated time "
             f"(log time = simulated time since 0), {info['steps']} steps",
             "versions:  " + ", ".join(f"{k} {v}" for k, v in sorted(info["versions"].items())),
             "channels:"]
    width = max((len(c["topic"]) for c in info["channels"]), default=0)
    for c in info["channels"]:
        lines.append(f"  {c['topic']:{width}s}  {c['messages']:7d} msgs  {c['schema']} ({c['encoding']})")
    o = info["outcome"]
    if o is not None:
        goal = "reached the goal" if o["reached_goal"] else "did NOT reach the goal"
        lines += ["outcome (from the trace alone):",
                  f"  {goal} in {o['duration_s']:.1f} s ({o['steps']} applied steps)",
                  f"  energy {o['total_energy_J']:.1f} J = motion {o['motion_energy_J']:.1f} J + "
                  f"communication {o['comm_energy_J']:.3g} J",
                  f"  delivered {o['sent_Mb']:.0f} Mb, lost {o['lost_Mb']:.1f} Mb, final buffer "
                  f"{o['final_buffer_Mb']:.0f} Mb; {o['nlos_tx_steps']} steps sending in NLOS, "
                  f"{o['power_violations']} power violations",
                  f"  min clearance {o['min_clearance_m']:.2f} m, {o['collisions']} collision steps, "
                  f"{o['cbf_interventions']} CBF interventions, {o['cbf_infeasible']} infeasible"]
    elif info["steps"] == 0:
        lines.append("outcome:   none (the run stopped before its first step)")
    if info["fault"]:
        step = info["fault"].get("step")
        when = "during start-up (before step 0)" if step in (None, "None") else f"at step {step}"
        lines.append(f"fault:     {info['fault'].get('kind')} of {info['fault'].get('service')} {when}: "
                     f"{info['fault'].get('reason', '')[:200]}")
    return "\n".join(lines)
