"""A planner service for mmwave-cosim that imports nothing of the project: only the standard
library, ``zenoh`` (eclipse-zenoh) and ``msgpack``. Started like a built-in one (README.md).

What it implements of protocol version 1 (services/protocol.py, services/runtime.py):
- session: Zenoh client of the run's router alone (no multicast scouting, rx limit 512 KiB),
  usrpwd login as "cosim" with the password derived from the run's secret;
- scenario: from the ``orchestrator/config`` queryable, only a reply with the run's tag;
- authenticity: the 16-byte keyed BLAKE2b tag of (length-prefixed key, payload) as the
  attachment of every sample, checked on the way in (failures counted), added on the way out;
- start-up: subscribe, declare the liveliness token ``alive/planner``, publish planner/ready;
- step k: on world/state (k) and channel/link (k), publish planner/command, planner/stats
  and planner/bus/stats (k), in that order (the orchestrator waits for all three);
- end: orchestrator/shutdown, SIGTERM/SIGINT, or 4 s of idle time without a new heartbeat.
Not implemented: protocol.decode's full schema validation (the header and the fields read
here are checked), per-topic payload limits (one flat limit), the batch pool (--pool).
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import Counter

import msgpack
import zenoh

PROTOCOL_VERSION = 1
NAME = "planner"
#: The topics read, each with the body fields this planner uses.
READS = {"world/state": ("robot", "buffer_Mb", "last_command"), "channel/link": (),
         "orchestrator/shutdown": ("reason",), "orchestrator/heartbeat": ("seq",)}
WRITES = ("planner/command", "planner/stats", "planner/bus/stats", "planner/ready")
MAX_PAYLOAD_BYTES = 512 * 1024   # the transport's own message limit: nothing valid is longer
HEARTBEAT_SILENCE_S = 4.0
SLOW_RADIUS_M = 1.0    # full speed until the last metre, then proportional to the distance
TURN_GAIN_PER_S = 2.0  # heading error (rad) -> turn rate (rad/s)
DRAIN_TIME_S = 1.0     # the buffer's excess over half full is sent within this time
STOP = "__stop__"


class Refusals(Counter):
    """Refused messages per topic: counted on Zenoh's threads, read on the main one."""
    lock = threading.Lock()

    def add(self, topic: str) -> None:
        with self.lock:
            self[topic] += 1

    def snapshot(self) -> dict:
        with self.lock:
            return dict(self)


# ----------------------------------------------------------------------------- wire
def read_secret(path: str) -> bytes:
    """The run's 32-byte secret: one line of hex in a file only its owner may read."""
    try:
        secret = b"" if os.stat(path).st_mode & 0o077 else bytes.fromhex(open(path).read().strip())
    except (OSError, ValueError) as exc:
        sys.exit(f"{NAME}: --secret-file {path}: {exc}")
    if len(secret) != 32:
        sys.exit(f"{NAME}: --secret-file {path}: want 64 hex digits, mode 600")
    return secret


def transport_password(secret: bytes) -> str:
    # A keyed hash of a fixed label: the login reveals nothing of the tagging secret.
    return hashlib.blake2b(b"cosim zenoh usrpwd", key=secret, digest_size=24).hexdigest()


def tag(secret: bytes, keyexpr: str, payload: bytes) -> bytes:
    # The key's length first, so that key and payload cannot be re-split into another pair.
    key_bytes = keyexpr.encode()
    mac = hashlib.blake2b(key=secret, digest_size=16)
    for part in (len(key_bytes).to_bytes(2, "big"), key_bytes, payload):
        mac.update(part)
    return mac.digest()


def client_config(endpoint: str, secret: bytes) -> zenoh.Config:
    config = zenoh.Config()
    for path, value in (("mode", "client"), ("connect/endpoints", [endpoint]),
                        ("listen/endpoints", []), ("scouting/multicast/enabled", False),
                        ("scouting/delay", 0),
                        ("transport/link/rx/max_message_size", MAX_PAYLOAD_BYTES),
                        ("transport/auth/usrpwd/user", "cosim"),
                        ("transport/auth/usrpwd/password", transport_password(secret))):
        config.insert_json5(path, json.dumps(value))
    return config


def fetch_scenario(session, run_id: str, secret: bytes, timeout_s: float,
                   refused: Refusals) -> dict:
    """The resolved scenario; replies without the run's tag (a stranger's) are counted."""
    key = f"cosim/{run_id}/orchestrator/config"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        # Every queryable answers and every reply is seen: a stranger's cannot shadow ours.
        for reply in session.get(key, timeout=1.0, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is None:
                continue
            payload = reply.ok.payload.to_bytes()
            got = reply.ok.attachment.to_bytes() if reply.ok.attachment is not None else b""
            if hmac.compare_digest(got, tag(secret, key, payload)):
                return msgpack.unpackb(payload, raw=False)
            refused.add("orchestrator/config")
        time.sleep(0.05)
    sys.exit(f"{NAME}: no scenario on {key} within {timeout_s:g} s")


def gate(run_id: str, secret: bytes, inbox: queue.Queue, refused: Refusals):
    """The subscribers' callback (Zenoh's thread): only the run's tagged samples get queued."""
    prefix = f"cosim/{run_id}/"

    def admit(sample) -> None:
        keyexpr = str(sample.key_expr)
        topic = keyexpr[len(prefix):] if keyexpr.startswith(prefix) else ""
        payload = sample.payload.to_bytes()
        got = sample.attachment.to_bytes() if sample.attachment is not None else b""
        try:
            if topic not in READS or len(payload) > MAX_PAYLOAD_BYTES \
                    or not hmac.compare_digest(got, tag(secret, keyexpr, payload)):
                raise ValueError
            inbox.put_nowait((topic, payload))
        except (ValueError, queue.Full):
            refused.add(topic if topic in READS else "other key")
    return admit


def decode(payload: bytes, fields: tuple[str, ...]) -> dict | None:
    """The message, if its header is protocol 1 and it has the fields we read; else None."""
    try:
        msg = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (ValueError, TypeError, msgpack.UnpackException):
        return None
    ok = (isinstance(msg, dict) and msg.get("v") == PROTOCOL_VERSION
          and type(msg.get("step")) is int and msg["step"] >= 0
          and all(name in msg for name in ("t_s", *fields)))
    return msg if ok else None


# ----------------------------------------------------------------------------- planning
def toward(value: float, target: float, max_change: float, lo: float, hi: float) -> float:
    """One step from value toward target, at most max_change, kept within [lo, hi]."""
    return max(lo, min(hi, value + max(-max_change, min(max_change, target - value))))


def plan(scenario: dict, state: dict) -> tuple[float, float, float]:
    """(v, omega, rate) within their limits and their change per step from the command the
    world applied last (it would clamp anything else)."""
    rb, ch, buf, dt = scenario["robot"], scenario["channel"], scenario["buffer"], scenario["dt_s"]
    pose, last = state["robot"], state["last_command"]
    dx, dy = rb["goal"][0] - pose["x_m"], rb["goal"][1] - pose["y_m"]
    dist = math.hypot(dx, dy)
    # theta is not wrapped on the wire: wrap the error, not the heading.
    error = math.remainder(math.atan2(dy, dx) - pose["theta_rad"], math.tau)
    # Slow in the last metre, while facing away from the goal, and early enough to stop.
    v_goal = min(rb["v_max_mps"] * min(1.0, dist / SLOW_RADIUS_M) * max(0.0, math.cos(error)),
                 math.sqrt(2.0 * rb["accel_max_mps2"] * dist))
    v = toward(last["v_mps"], v_goal, rb["accel_max_mps2"] * dt, rb["v_min_mps"], rb["v_max_mps"])
    w_max = rb["omega_max_radps"]
    w = toward(last["omega_radps"], max(-w_max, min(w_max, TURN_GAIN_PER_S * error)),
               rb["alpha_max_radps2"] * dt, -w_max, w_max)
    # The incoming rate psi, plus what drains the buffer toward half full.
    rate_goal = buf["psi_Mbps"] + (state["buffer_Mb"] - buf["max_Mb"] / 2.0) / DRAIN_TIME_S
    rate = toward(last["rate_Mbps"], rate_goal, ch["rate_accel_max_Mbps2"] * dt,
                  0.0, ch["rate_max_Mbps"])
    return v, w, rate


def step_outputs(scenario: dict, state: dict, refused: Refusals) -> list[tuple[str, dict]]:
    """planner/command, planner/stats and planner/bus/stats of one step, in that order."""
    started = time.perf_counter()
    v, w, rate = plan(scenario, state)
    dt, pose, buffer_Mb = scenario["dt_s"], state["robot"], state["buffer_Mb"]
    # A one-stage plan (N = 1): where (v, omega, rate) take the robot and the buffer in dt.
    x1 = pose["x_m"] + v * math.cos(pose["theta_rad"]) * dt
    y1 = pose["y_m"] + v * math.sin(pose["theta_rad"]) * dt
    b1 = buffer_Mb + (scenario["buffer"]["psi_Mbps"] - rate) * dt
    command = {"v_mps": v, "omega_radps": w, "rate_Mbps": rate,
               "plan": [[pose["x_m"], pose["y_m"]], [x1, y1]], "plan_v_mps": [v],
               "plan_omega_radps": [w], "plan_rate_Mbps": [rate],
               "plan_buffer_Mb": [buffer_Mb, b1], "solver_ok": True}
    compute_ms = (time.perf_counter() - started) * 1e3
    counts = refused.snapshot()
    return [("planner/command", command),
            ("planner/stats", {"solve_ms": compute_ms, "iterations": 0, "status": "rule"}),
            ("planner/bus/stats", {"compute_ms": compute_ms,
                                   "rejected_total": sum(counts.values()),
                                   "rejected_by_topic": sorted([t, n] for t, n in counts.items())})]


# ----------------------------------------------------------------------------- serving
def serve(session, run_id: str, secret: bytes, scenario: dict, refused: Refusals) -> None:
    inbox: queue.Queue = queue.Queue(maxsize=1000)
    # Appended without the queue's lock, which the interrupted main thread may hold.
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: inbox.queue.append((STOP, b"")))
    admit = gate(run_id, secret, inbox, refused)
    declared = [session.declare_subscriber(f"cosim/{run_id}/{topic}", admit) for topic in READS]
    encoding = zenoh.Encoding("application/msgpack")
    publishers = {topic: session.declare_publisher(f"cosim/{run_id}/{topic}", encoding=encoding)
                  for topic in WRITES}
    declared += publishers.values()

    def publish(topic: str, step: int, t_s: float, body: dict) -> None:
        # The header first, then the body in its schema's order (msgpack maps keep it).
        payload = msgpack.packb({"v": PROTOCOL_VERSION, "step": step, "t_s": t_s, **body},
                                use_bin_type=True)
        publishers[topic].put(payload, attachment=tag(secret, f"cosim/{run_id}/{topic}", payload))

    # The token says the process is alive; the tagged ready message that it is subscribed.
    declared.append(session.liveliness().declare_token(f"cosim/{run_id}/alive/{NAME}"))
    publish("planner/ready", 0, 0.0, {"service": NAME, "pid": os.getpid()})
    try:
        serve_loop(inbox, scenario, refused, publish)
    finally:
        for entity in reversed(declared):
            entity.undeclare()


def serve_loop(inbox: queue.Queue, scenario: dict, refused: Refusals, publish) -> None:
    held: dict[tuple[str, int], dict] = {}   # inputs by (topic, step) until their step fires
    last_fired, beat_seq, unheard_s = -1, 0, 0.0
    while True:
        waited_from = time.monotonic()
        try:
            topic, payload = inbox.get(timeout=0.5)
        except queue.Empty:
            # Our own idle time: a stall of ours is not the orchestrator's silence.
            unheard_s += min(time.monotonic() - waited_from, 0.5)
            if unheard_s > HEARTBEAT_SILENCE_S:
                print(f"{NAME}: no heartbeat for {HEARTBEAT_SILENCE_S:g} s; leaving", file=sys.stderr)
                return
            continue
        if topic == STOP:
            return
        msg = decode(payload, READS[topic])
        if msg is None:
            refused.add(topic)
        elif topic == "orchestrator/shutdown":
            return
        elif topic == "orchestrator/heartbeat":
            if type(msg["seq"]) is int and msg["seq"] > beat_seq:   # a repeat is no beat
                beat_seq, unheard_s = msg["seq"], 0.0
        elif msg["step"] <= last_fired or (topic, msg["step"]) in held:
            refused.add(topic)   # old, or a second message for the same step
        else:
            step = msg["step"]
            held[(topic, step)] = msg
            state, link = held.get(("world/state", step)), held.get(("channel/link", step))
            if state is not None and link is not None:
                last_fired, held = step, {k: m for k, m in held.items() if k[1] > step}
                for out_topic, body in step_outputs(scenario, state, refused):
                    publish(out_topic, step, state["t_s"], body)


def main() -> int:
    parser = argparse.ArgumentParser(description="An external planner service of a cosim run.")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--endpoint", required=True, help="e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--secret-file", required=True,
                        help="written by `cosim run --external-services --secret-file FILE`")
    parser.add_argument("--startup-timeout-s", type=float, default=120.0)
    args = parser.parse_args()
    secret, refused = read_secret(args.secret_file), Refusals()
    try:
        session = zenoh.open(client_config(args.endpoint, secret))
    except zenoh.ZError as exc:
        reason = str(exc).split(' at /')[0]   # without Zenoh's Rust source location
        sys.exit(f"{NAME}: cannot log in at {args.endpoint} (wrong secret or port?): {reason}")
    try:
        scenario = fetch_scenario(session, args.run_id, secret, args.startup_timeout_s, refused)
        serve(session, args.run_id, secret, scenario, refused)
    finally:
        try:
            session.close()
        except zenoh.ZError:
            pass   # the process ends anyway
    if refused.snapshot():
        print(f"{NAME}: refused per topic: {refused.snapshot()}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
