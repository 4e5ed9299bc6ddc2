"""`cosim`: run scenarios of the mmWave co-simulator.

    cosim run SCENARIO.toml [--method M] [--seed S] [--psi-Mbps X] [--set key=value]... [--out DIR]
    cosim service NAME --run-id ID --endpoint tcp/127.0.0.1:PORT

Exit codes: 0 success, 1 the run failed (a service died or timed out), 2 bad input
(scenario file, override), nothing written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from services import protocol as p
from services.settings import ScenarioError

EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _scenario_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", help="scenario file (TOML), e.g. scenarios/scenario1.toml")
    parser.add_argument("--method", choices=("proposed", "motion_baseline", "comm_baseline"),
                        help="override planner.method")
    parser.add_argument("--seed", type=int, help="override seed (obstacle noise, fading)")
    parser.add_argument("--psi-Mbps", dest="psi_Mbps", type=float,
                        help="override buffer.psi_Mbps, the incoming data rate")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE",
                        help="override any scenario key (repeatable), e.g. --set safety.enabled=false "
                             "or --set obstacles.0.noise_std_m=0.05; see docs/scenarios.md")


def _overrides(args) -> list[tuple[str, object]]:
    from orchestrator.scenario import parse_override
    out = [parse_override(text) for text in args.overrides]
    if args.method is not None:
        out.append(("planner.method", args.method))
    if args.seed is not None:
        out.append(("seed", args.seed))
    if args.psi_Mbps is not None:
        out.append(("buffer.psi_Mbps", args.psi_Mbps))
    return out


def cmd_run(args) -> int:
    from orchestrator.scenario import load_scenario
    try:
        scenario, _resolved = load_scenario(args.scenario, _overrides(args))
        if args.run_id is not None:
            p.check_run_id(args.run_id)
    except ScenarioError as exc:
        print(f"cosim run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except p.ProtocolError as exc:
        print(f"cosim run: --run-id: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from orchestrator import metrics
    from orchestrator.lockstep import Lockstep, RunError, format_progress
    out = Path(args.out) if args.out else Path("runs") / (
        f"{scenario.name}-{scenario.planner.method}-s{scenario.seed}")
    text = Path(args.scenario).read_text(encoding="utf-8")
    progress = None if args.quiet else format_progress(scenario)
    try:
        result = Lockstep(scenario, text, out, run_id=args.run_id, port=args.port, progress=progress,
                          spawn_services=not args.external_services).run()
    except RunError as exc:
        if progress and sys.stderr.isatty():
            print(file=sys.stderr)
        print(f"cosim run: failed: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    if progress and sys.stderr.isatty():
        print(file=sys.stderr)
    print(metrics.format_summary(result.summary))
    print(f"  wrote    {result.trace_path} and {out / 'summary.json'}")
    if args.json:
        print(json.dumps(result.summary, indent=2))
    return EXIT_OK


def cmd_service(args, rest: list[str]) -> int:
    from services.runtime import main as service_main
    return service_main(args.name, rest)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cosim",
        description="Multi-process co-simulator of a robot offloading data over a 28 GHz mmWave "
                    "link among moving obstacles (NMPC + CBF, lockstep over Zenoh, MCAP traces).")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run one scenario: four service processes, one trace",
                         description="Run one mission in lockstep: starts the world, channel, "
                                     "planner and safety services as processes, drives the 100 ms "
                                     "cycle until the goal or max_duration_s, and writes "
                                     "DIR/trace.mcap and DIR/summary.json.")
    _scenario_args(run)
    run.add_argument("--out", help="output directory (default runs/<name>-<method>-s<seed>; "
                                   "files of an earlier run there are replaced)")
    run.add_argument("--run-id", help="the run's id in the Zenoh keys (default: generated)")
    run.add_argument("--port", type=int, help="the orchestrator's loopback port (default: a free one)")
    run.add_argument("--external-services", action="store_true",
                     help="do not start the services; wait for services started by hand with "
                          "`cosim service NAME --run-id ID --endpoint tcp/127.0.0.1:PORT`")
    run.add_argument("--quiet", action="store_true", help="no progress line")
    run.add_argument("--json", action="store_true", help="also print the summary as JSON")
    run.set_defaults(func=cmd_run)

    service = sub.add_parser("service", help="serve one component (started by `cosim run`)",
                             add_help=False)
    service.add_argument("name", choices=p.SERVICES)
    service.set_defaults(func=None)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if argv[:1] == ["service"]:
        args, rest = parser.parse_known_args(argv)
        return cmd_service(args, rest)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
