"""What authenticating the bus costs, per message and per 100 ms cycle (run by hand).

    .venv/bin/python benchmarks/auth_cost.py [--repeat R]

Takes the messages of a real Scenario 1 cycle (an in-process run of the proposed method,
so the sizes are the real ones: a world/state with its people, a planner/command with its
whole plan) and times, per message, what a sender adds (services/protocol.py ``seal``:
keyed BLAKE2b over key and payload) and what a receiver adds (``Gate.admit``: key, size
and tag check), against the msgpack encode + decode + validation every message already
pays. Per cycle: each message is sealed once and checked once per receiver (the
orchestrator records everything, so it checks every message; each service checks its
inputs). HMAC-SHA256 is timed beside it, as the usual alternative. Prints medians.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from orchestrator.inprocess import run_inprocess  # noqa: E402
from orchestrator.scenario import load_scenario  # noqa: E402
from services import protocol as p  # noqa: E402
from services.registry import build_component  # noqa: E402


def per_call_us(fn, n: int, repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        samples.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(samples)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    scenario, _ = load_scenario(REPO / "scenarios" / "scenario1.toml", [("max_duration_s", 3.0)])
    messages = [(t, m) for t, m in run_inprocess(scenario).messages if m["step"] == 20]
    # Who reads what: each service's contract, plus the orchestrator (everything).
    reads = {name: build_component(name, scenario).reads for name in p.SERVICES}
    secret = p.new_secret()
    gate = p.Gate("bench-run", secret)
    rows = []
    total = {"seal": 0.0, "admit": 0.0, "codec": 0.0, "hmac": 0.0}
    for topic, message in messages:
        payload = p.encode(message)
        keyexpr = p.key("bench-run", topic)
        tag = p.seal(secret, keyexpr, payload)
        n = 2000
        seal_us = per_call_us(lambda: p.seal(secret, keyexpr, payload), n, args.repeat)
        admit_us = per_call_us(lambda: gate.admit(keyexpr, payload, tag), n, args.repeat)
        hmac_us = per_call_us(lambda: hmac.new(secret, keyexpr.encode() + payload,
                                               hashlib.sha256).digest(), n, args.repeat)
        codec_us = per_call_us(lambda: p.decode(topic, p.encode(message)), 200, args.repeat)
        receivers = 1 + sum(1 for name in p.SERVICES if topic in reads[name])
        rows.append((topic, len(payload), seal_us, admit_us, hmac_us, codec_us, receivers))
        total["seal"] += seal_us
        total["admit"] += admit_us * receivers
        total["hmac"] += hmac_us * (1 + receivers)
        total["codec"] += codec_us * receivers
    print(f"{'topic':22s} {'bytes':>7s} {'seal us':>8s} {'check us':>9s} {'hmac-sha256 us':>15s} "
          f"{'codec us':>9s} {'receivers':>9s}")
    for topic, size, seal_us, admit_us, hmac_us, codec_us, receivers in rows:
        print(f"{topic:22s} {size:7d} {seal_us:8.2f} {admit_us:9.2f} {hmac_us:15.2f} {codec_us:9.1f} "
              f"{receivers:9d}")
    auth = total["seal"] + total["admit"]
    print(f"\nper cycle ({len(messages)} messages): authentication {auth:.1f} us "
          f"(seal {total['seal']:.1f} + check {total['admit']:.1f}); with HMAC-SHA256 "
          f"{total['hmac']:.1f} us; decode + validation at the same receivers {total['codec']:.1f} us")
    print(f"ratio authentication / codec: {auth / total['codec']:.3f}; "
          f"share of a 100 ms cycle: {auth / 1e5 * 100:.4f} %")


if __name__ == "__main__":
    main()
