"""`cosim`: run scenarios of the mmWave co-simulator.

    cosim run SCENARIO.toml [--method M] [--seed S] [--psi-Mbps X] [--set key=value]... [--out DIR]
    cosim compare | sweep | plot | scenario random | trace import | trace export | trace recover
    cosim service NAME --run-id ID --endpoint tcp/127.0.0.1:PORT

Exit codes: 0 success, 1 the run failed (a service died or timed out), 2 bad input
(scenario file, override, output path), nothing written, 130 interrupted (SIGINT/SIGTERM;
the trace is closed and readable; a batch keeps every finished run and resumes from them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from cosim.trace_commands import (add_channel_trace_argument, add_trace_commands,
                                  apply_channel_trace_option)
from orchestrator.outputs import OutputError, check_output_dir, check_output_file, check_run_outputs
from services import methods
from services import protocol as p
from services.settings import ScenarioError

EXIT_OK, EXIT_RUN_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
#: The methods whose planner is the receding-horizon NMPC (cosim retreat re-solves it).
NMPC_METHODS = ("proposed", "motion_baseline", "comm_baseline")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        number = version("mmwave-cosim")
    except PackageNotFoundError:   # run from a checkout that was not installed
        number = "unknown (not installed)"
    return f"cosim (mmwave-cosim) {number}, protocol version {p.PROTOCOL_VERSION}"


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _positive_int(text: str) -> int:
    value = _integer(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: need at least 1")
    return value


#: More random scenarios than this in one compare is a typo, not a study (each is drawn and
#: validated before anything runs).
MAX_RANDOM_SCENARIOS = 10_000


def _scenario_count(text: str) -> int:
    value = _positive_int(text)
    if value > MAX_RANDOM_SCENARIOS:
        raise argparse.ArgumentTypeError(f"{value}: at most {MAX_RANDOM_SCENARIOS:,} scenarios")
    return value


def _port(text: str) -> int:
    value = _integer(text)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{value}: a TCP port is in 1..65535")
    return value


def _check_run_options(args) -> None:
    """What `cosim run` would otherwise find out only once it has started (OutputError):
    a port already taken, a Zenoh configuration that does not load, a secret file that
    would be refused."""
    import socket
    for option, port in (("--port", args.port), ("--live", args.live)):
        if port is None:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError as exc:
                raise OutputError(f"{option} {port}: 127.0.0.1:{port} cannot be used "
                                  f"({exc.strerror}); give another port") from None
    if args.zenoh_config:
        import zenoh
        try:
            zenoh.Config.from_file(args.zenoh_config)
        except Exception as exc:  # noqa: BLE001 - Zenoh's ZError names the cause
            reason = str(exc).split(" at /", 1)[0]   # without the Rust source location
            raise OutputError(f"--zenoh-config {args.zenoh_config}: {reason}") from None
    if args.secret_file and Path(args.secret_file).exists():
        from services.runtime import read_secret
        try:
            read_secret(args.secret_file, from_stdin=False)
        except p.ProtocolError as exc:
            raise OutputError(str(exc)) from None


def _seed(text: str) -> int:
    """One seed, in the range a scenario's seed takes."""
    from services.settings import SEED_MAX
    value = _integer(text)
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{value}: a seed is in 0..{SEED_MAX}")
    return value


def _safe_start(scenario, args, source: str | None = None) -> None:
    """An obstacle's safety disc on the start or the goal is refused (ScenarioError)."""
    if not getattr(args, "allow_unsafe_start", False):
        try:
            scenario.check_safe_start()
        except ScenarioError as exc:
            raise exc.with_source(source or str(args.scenario)) from None


class _Parser(argparse.ArgumentParser):
    """Bad arguments: exit 2 with one line (what is wrong, and where the help is)."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: {message} (see {self.prog} --help)\n")


def _scenario_args(parser: argparse.ArgumentParser, single_run: bool = True) -> None:
    parser.add_argument("scenario", nargs=None if single_run else "?",
                        help="scenario file (TOML), e.g. scenarios/scenario1.toml")
    if single_run:
        parser.add_argument("--method", type=_method,
                            help="override planner.method: a method of `cosim methods`, or "
                                 "'package.module:Class'")
        parser.add_argument("--seed", type=int, help="override seed (obstacle noise, fading)")
    else:
        parser.set_defaults(method=None, seed=None)
    parser.add_argument("--psi-Mbps", dest="psi_Mbps", type=float,
                        help="override buffer.psi_Mbps, the incoming data rate")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE",
                        help="override any scenario key (repeatable), e.g. --set safety.enabled=false "
                             "or --set obstacles.0.noise_std_m=0.05; see docs/scenarios.md")
    parser.add_argument("--allow-unsafe-start", action="store_true",
                        help="run even if an obstacle's safety disc (safety.r_safe_m) covers the "
                             "start or the goal (refused by default: unsafe from step 0)")
    add_channel_trace_argument(parser)




def _method(name: str) -> str:
    """A --method(s) value: a usable planner method (services/methods.py)."""
    problem = methods.problem(name)
    if problem:
        raise argparse.ArgumentTypeError(f"{name!r}: {problem}")
    return name


def _batch_args(parser: argparse.ArgumentParser, default_methods: list[str]) -> None:
    """The options every batch command (compare, sweep) shares."""
    parser.add_argument("--methods", nargs="+", default=default_methods, type=_method,
                        help=f"methods to run, of `cosim methods` or 'package.module:Class' "
                             f"(default, by their roles: {' '.join(default_methods)})")
    parser.add_argument("--jobs", type=_positive_int, default=None,
                        help="runs in parallel (default: number of cores)")
    parser.add_argument("--fresh-processes", action="store_true",
                        help="start new service processes for every run, as `cosim run` does "
                             "(default: each worker reuses one set of service processes for its "
                             "runs; the runs' messages are the same either way)")


def _overrides(args) -> list[tuple[str, object]]:
    from orchestrator.scenario import parse_override
    out = [parse_override(text) for text in args.overrides]
    if args.method is not None:
        out.append(("planner.method", args.method))
    if args.seed is not None:
        out.append(("seed", args.seed))
    if args.psi_Mbps is not None:
        out.append(("buffer.psi_Mbps", args.psi_Mbps))
    return apply_channel_trace_option(out, getattr(args, "channel_trace", None))


def cmd_run(args) -> int:
    from orchestrator.scenario import load_scenario
    try:
        overrides = _overrides(args)
        if args.realtime:
            overrides.append(("orchestrator.realtime", True))
        scenario, _resolved = load_scenario(args.scenario, overrides)
        _safe_start(scenario, args)
        if args.run_id is not None:
            p.check_run_id(args.run_id)
        _check_run_options(args)
        out = check_output_dir(Path(args.out) if args.out else Path("runs") / (
            f"{scenario.name}-{scenario.planner.method}-s{scenario.seed}"))
        check_run_outputs(out, p.SERVICES)
    except (ScenarioError, OutputError) as exc:
        print(f"cosim run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except p.ProtocolError as exc:
        print(f"cosim run: --run-id: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from orchestrator import metrics
    from orchestrator.lockstep import Lockstep, RunError, RunInterrupted, format_progress
    from orchestrator.scenario import read_text
    text = read_text(args.scenario)
    progress = None if args.quiet else format_progress(scenario)
    from orchestrator.offline_targets import needs_targets
    if needs_targets(scenario) and not args.quiet:
        print("offline_optimum: running the proposed method first (in-process) for the arrival "
              "time and delivery to match", file=sys.stderr)
    try:
        result = Lockstep(scenario, text, out, run_id=args.run_id, port=args.port, progress=progress,
                          spawn_services=not (args.external_services or args.zenoh_config),
                          external=tuple(args.external or ()),
                          zenoh_config_file=args.zenoh_config,
                          secret_file=args.secret_file, live_port=args.live).run()
    except OutputError as exc:   # a link planted since the check above, or a busy directory
        print(f"cosim run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunInterrupted as exc:
        trace, fault = out / "trace.mcap", out / "fault.json"
        where = (f"the trace is closed and readable: {trace}" if trace.is_file()
                 else "no trace was written yet")
        print(f"\ncosim run: {exc}; {where}" + (f" (fault record {fault})" if fault.is_file() else ""),
              file=sys.stderr)
        return EXIT_INTERRUPTED
    except RunError as exc:
        if progress and sys.stderr.isatty():
            print(file=sys.stderr)
        print(f"cosim run: failed: {exc}", file=sys.stderr)
        written = [str(f) for f in (out / "trace.mcap", out / "fault.json") if f.is_file()]
        if exc.step is not None:
            print(f"cosim run: the robot was commanded to stop; everything recorded before the "
                  f"fault is in {' and '.join(written) or 'nothing (no file was written)'}",
                  file=sys.stderr)
        elif written:
            print(f"cosim run: it failed during start-up; written: {' and '.join(written)}",
                  file=sys.stderr)
        return EXIT_RUN_FAILED
    if progress and sys.stderr.isatty():
        print(file=sys.stderr)
    print(metrics.format_summary(result.summary))
    print(f"  wrote    {result.trace_path} and {out / 'summary.json'}")
    if args.json:
        print(json.dumps(result.summary, indent=2))
    return EXIT_OK


class _Progress:
    """Runs done / total: a tqdm bar with ETA on a terminal; elsewhere (CI logs, pipes) a
    plain line at every tenth of the batch, so a log never fills with bar redraws."""

    def __init__(self, total: int, what: str):
        self.total, self.what, self.done, self.failed = total, what, 0, 0
        self.bar = None
        self.started = time.monotonic()
        if sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit="run", desc=what, file=sys.stderr, dynamic_ncols=True,
                            bar_format="{desc}: {n_fmt}/{total_fmt} runs |{bar}| {elapsed} elapsed, "
                                       "ETA {remaining}{postfix}")
        else:
            print(f"{what}: {total} runs", file=sys.stderr, flush=True)

    def __call__(self, result: dict) -> None:
        self.done += 1
        if result.get("status") != "ok":
            self.failed += 1
        if self.bar is not None:
            if self.failed:
                self.bar.set_postfix_str(f"{self.failed} failed")
            self.bar.update(1)
            return
        step = max(1, self.total // 10)
        if self.done % step == 0 or self.done == self.total:
            elapsed = time.monotonic() - self.started
            print(f"{self.what}: {self.done}/{self.total} runs done ({self.failed} failed), "
                  f"{elapsed:.0f} s elapsed", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _seeds(text: str) -> list[int]:
    from experiments.batch import parse_seeds
    try:
        return parse_seeds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _run_batch(command: str, specs, out: Path, progress: _Progress, **options) -> list[dict] | int:
    """Execute a batch; an interrupt becomes one line and EXIT_INTERRUPTED."""
    from experiments.batch import BatchInterrupted, execute
    try:
        return execute(specs, on_done=progress, **options)
    except BatchInterrupted as exc:
        progress.close()
        ok = sum(1 for r in exc.finished if r.get("status") == "ok")
        print(f"\ncosim {command}: {exc}: {ok} of {exc.total} runs finished, in {out / 'runs'}; "
              f"the same command resumes from them (finished runs are reused)",
              file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    finally:
        progress.close()


def cmd_compare(args) -> int:
    from experiments import compare, random_scenario
    from orchestrator.scenario import build_scenario, load_scenario
    if (args.scenario is None) == (args.random_scenarios is None):
        print("cosim compare: give a SCENARIO file or --random-scenarios N (not both)", file=sys.stderr)
        return EXIT_BAD_INPUT
    fronts = "--pareto" if args.pareto else "--matched"
    if args.pareto and args.matched:
        print("cosim compare: give --pareto or --matched, not both (--matched is a part of "
              "--pareto's runs)", file=sys.stderr)
        return EXIT_BAD_INPUT
    if (args.pareto or args.matched) and args.scenario is None:
        print(f"cosim compare: {fronts} needs a SCENARIO file (the fronts of one scenario)", file=sys.stderr)
        return EXIT_BAD_INPUT
    if (args.pareto or args.matched) and "proposed" not in args.methods:
        print(f"cosim compare: {fronts} needs the proposed method among --methods (its arrival "
              "and delivery are what the fronts are matched at)", file=sys.stderr)
        return EXIT_BAD_INPUT
    seeds = args.seeds or (list(range(1, 21)) if args.scenario else None)
    drawn: list[tuple[int, dict]] = []
    try:
        overrides = _overrides(args)
        if args.scenario:
            scenario, _ = load_scenario(args.scenario, overrides)
            _safe_start(scenario, args)
            name, psi = scenario.name, scenario.buffer.psi_Mbps
            out = Path(args.out) if args.out else Path("runs") / f"compare-{name}"
        else:
            n = args.random_scenarios
            out = Path(args.out) if args.out else Path("runs") / f"compare-random-{n}"
            for k in range(1, n + 1):   # every scenario validated before any file is written
                data = random_scenario.draw(k)
                scenario, _ = build_scenario(data, overrides, out / "scenarios", f"random scenario {k}")
                _safe_start(scenario, args, f"random scenario {k}")
                drawn.append((k, data))
        check_output_dir(out)
    except (ScenarioError, OutputError) as exc:
        print(f"cosim compare: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.scenario:
        specs = compare.plan(args.scenario, seeds, out, methods=args.methods, extra=overrides,
                             from_twins=not args.run_every_policy)
        title_what = f"{name}: {len(seeds)} seeds ({seeds[0]}-{seeds[-1]}), psi = {psi:g} Mbps"
    else:
        name = f"random family 1-{n}"
        specs = []
        for k, data in drawn:
            path = out / "scenarios" / f"random-{k}.toml"
            random_scenario.write_data(k, data, path)
            specs += compare.plan(str(path), seeds or [k], out, methods=args.methods, extra=overrides,
                                  label=f"random-{k}", from_twins=not args.run_every_policy)
        title_what = (f"{n} random scenarios (experiments/random_scenario.py), "
                      f"{'seeds ' + ','.join(map(str, seeds)) if seeds else 'one seed each'}")
    results = _run_batch("compare", specs, out, _Progress(len(specs), f"compare {name}"),
                         jobs=args.jobs, reuse_services=not args.fresh_processes)
    if isinstance(results, int):
        return results
    front = None
    if args.pareto or args.matched:
        front = _run_front(args, seeds, out, overrides, results, name)
        if isinstance(front, int):
            return front
    agg = compare.aggregate(results, methods=args.methods)
    title = f"{title_what}; energies under 'report', lost data under 'clip'"
    print(compare.format_table(agg, title, methods=args.methods))
    csv_path, json_path = compare.write_outputs(out, results, agg, {
        "scenario": name, "scenario_file": str(args.scenario), "seeds": seeds,
        "random_scenarios": args.random_scenarios,
        "methods": list(args.methods), "overrides": [list(o) for o in overrides]},
        front=front)
    if front is not None:
        print(f"wrote {front['csv']} ({len(front['rows'])} runs on the energy-time fronts)"
              f"{' and ' + str(front['figure']) if front['figure'] else ''}; the matched-arrival "
              f"table is in {out / 'compare.md'}")
    derived = sum(1 for r in results if r.get("derived_from") and not r.get("reused"))
    if derived:
        print(f"{derived} clip runs written from their report twins, which never met the power "
              "limit (the same messages; --run-every-policy runs them)")
    reused = sum(1 for r in results if r.get("reused"))
    failed = sum(1 for r in results if r.get("status") != "ok")
    print(f"{len(results)} runs ({reused} reused from an earlier compare, {failed} failed); "
          f"wrote {csv_path}, {json_path} and {out / 'compare.md'} (runs in {out / 'runs'})")
    return EXIT_RUN_FAILED if agg["failed"] else EXIT_OK


def _run_front(args, seeds, out: Path, overrides, results, name: str) -> dict | int:
    """`compare --pareto`: the knob runs of every method (experiments/pareto.py), after the
    compare's own runs; the front's rows, pareto.csv and its figure."""
    from experiments import pareto, plots
    from orchestrator.scenario import load_scenario
    flag = "--matched" if args.matched else "--pareto"
    specs = pareto.plan(args.scenario, seeds, out, args.methods, results, extra=overrides,
                        matched_only=args.matched)
    front_results = _run_batch(f"compare {flag}", specs, out,
                               _Progress(len(specs), f"{'matched-arrival runs' if args.matched else 'energy-time fronts'} {name}"),
                               jobs=args.jobs, reuse_services=not args.fresh_processes)
    if isinstance(front_results, int):
        return front_results
    rows = pareto.rows(args.scenario, results, front_results, extra=overrides)
    csv_path = pareto.write_csv(out / "pareto.csv", rows)
    figure = None if args.matched else plots.figure_front(csv_path, out / "figures")
    failed = [r for r in front_results if r.get("status") != "ok"]
    if failed:
        print(f"cosim compare {flag}: {len(failed)} front runs failed (first: "
              f"{failed[0].get('out_dir')}: {str(failed[0].get('error', '')).splitlines()[0]})",
              file=sys.stderr)
    scenario, _ = load_scenario(args.scenario, overrides)
    return {"rows": rows, "csv": csv_path, "figure": figure,
            "matched": pareto.matched(rows, methods.order(args.methods),
                                      pareto.drain_J_per_Mb(scenario))}


def _print_entries(entries: dict, width: int, text, suffix=lambda info: "") -> None:
    """One line per registry entry (``text(info)``, where it comes from), and its error."""
    for name, info in entries.items():
        print(f"{name:{width}s}  {text(info)}  [{info.where()}]{suffix(info)}")
        if info.error:
            print(f"{'':{width}s}  cannot be used: {info.error}")


def cmd_methods(args) -> int:
    """`cosim methods`: what planner.method / --methods accept, and where each comes from."""
    from services.channel import plugins as channel_plugins
    from services.world import motion as obstacle_motions
    registered, channels = methods.methods(), channel_plugins.channels()
    motions = obstacle_motions.motions()
    if args.json:
        print(json.dumps({"methods": [m.as_dict() for m in registered.values()],
                          "channels": [c.as_dict() for c in channels.values()],
                          "obstacle_motions": [m.as_dict() for m in motions.values()]}, indent=2))
        return EXIT_OK
    width = max(len(n) for n in registered)
    default = methods.default_compare()
    _print_entries(registered, width, lambda m: f"{m.role:9s}  {m.label}: {m.description}",
                   lambda m: " (default compare)" if m.name in default else "")
    print("\nchannel models (channel.kind):")
    _print_entries(channels, width, lambda c: c.description + (
        "" if c.paper_prediction else " (the planners do not predict with it)"))
    print("\nobstacle motions (obstacle_motion):")
    _print_entries(motions, width, lambda m: m.description)
    print(f"\nplugins: entry points of the groups {methods.ENTRY_POINT_GROUP!r}, "
          f"{channel_plugins.ENTRY_POINT_GROUP!r} and {obstacle_motions.ENTRY_POINT_GROUP!r}, or "
          "planner.method / channel.kind / obstacle_motion = 'package.module:Class' "
          "(docs/extending.md)")
    return EXIT_OK


def cmd_scenario_random(args) -> int:
    from experiments import random_scenario
    try:
        path = check_output_file(args.out, replace=args.force)
    except OutputError as exc:
        print(f"cosim scenario random: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    scenario = random_scenario.write(args.seed, path)
    print(f"wrote {args.out}: {scenario.name}, base station {list(scenario.base_station.position)}, "
          f"{len(scenario.obstacles)} obstacles, start {list(scenario.robot.start[:2])} -> goal "
          f"{list(scenario.robot.goal)}")
    return EXIT_OK


def cmd_sweep(args) -> int:
    import itertools

    from experiments import reductions, sweep
    from orchestrator.scenario import load_scenario
    try:
        grid = [sweep.parse_grid(g) for g in args.grid]
        overrides = _overrides(args)
        # Validate every grid point before anything runs (exit 2, nothing written).
        points: dict = {}
        for combo in itertools.product(*(values for _, values in grid)):
            point = dict(zip([k for k, _ in grid], combo))
            scenario, _ = load_scenario(args.scenario, [*overrides, *point.items()])
            _safe_start(scenario, args)
            points[reductions.point_key(point)] = scenario
        if args.cluster:
            from experiments.batch import ClusterError, check_cluster_address
            try:
                check_cluster_address(args.cluster)
            except ClusterError as exc:
                raise OutputError(str(exc)) from None
        out = check_output_dir(Path(args.out) if args.out else Path("runs") / f"sweep-{scenario.name}")
    except ValueError as exc:  # ScenarioError and OutputError are ValueErrors
        print(f"cosim sweep: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    specs = sweep.plan(args.scenario, grid, args.methods, args.seeds, out, extra=overrides)
    from experiments.batch import ClusterError
    if args.cluster:
        print(f"cosim sweep: connecting to the Dask scheduler at {args.cluster} (up to 30 s)",
              file=sys.stderr, flush=True)
    try:
        results = _run_batch("sweep", specs, out, _Progress(len(specs), f"sweep {scenario.name}"),
                             jobs=args.jobs, cluster=args.cluster,
                             reuse_services=not args.fresh_processes)
    except ClusterError as exc:
        print(f"cosim sweep: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if isinstance(results, int):
        return results
    path = sweep.write_csv(out / "sweep.csv", [k for k, _ in grid], results)
    reused = sum(1 for r in results if r.get("reused"))
    failed = [r for r in results if r.get("status") != "ok"]
    paired = reductions.paired(results, points)
    if paired:   # the proposed method and a baseline in the sweep: its reductions per point
        red_path = reductions.write_csv(out / "sweep_reductions.csv", paired)
        print(reductions.format_rows(paired))
        print(f"wrote {red_path} (paired total-energy reductions of the proposed method)")
    print(f"{len(results)} runs ({reused} reused from an earlier sweep, {len(failed)} failed); "
          f"wrote {path}")
    for r in failed[:5]:
        print(f"  failed: {r.get('grid')} {r['method']} seed {r['seed']}: "
              f"{str(r.get('error')).splitlines()[0]}", file=sys.stderr)
    return EXIT_RUN_FAILED if failed else EXIT_OK


def cmd_retreat(args) -> int:
    from experiments import retreat
    from orchestrator.scenario import load_scenario
    try:
        overrides = _overrides(args)   # ends with planner.method = --method
        for path in args.scenarios:   # every file valid before anything runs (exit 2)
            load_scenario(path, overrides)
        out = check_output_dir(Path(args.out) if args.out else Path("runs") / "retreat")
    except ValueError as exc:  # ScenarioError and OutputError are ValueErrors
        print(f"cosim retreat: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    total = len(args.scenarios) * len(args.seeds)
    progress = _Progress(total, f"retreat {args.method}")
    try:
        results = retreat.analyse(args.scenarios, args.seeds, overrides,
                                  jobs=args.jobs or os.cpu_count() or 1,
                                  on_done=lambda r: progress({"status": "ok"}))
    except KeyboardInterrupt:
        print(f"\ncosim retreat: interrupted; nothing written to {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        progress.close()
    path = retreat.write(out / "retreat.json", results)
    print(retreat.format_table(retreat.table(results)))
    print(f"wrote {path} (`cosim plot {out}` draws the figure)")
    return EXIT_OK


def cmd_plot(args) -> int:
    from experiments.plots import plot_directory
    directory = Path(args.directory)
    try:
        if not directory.is_dir():
            raise FileNotFoundError(f"{directory}: no such directory")
        out = check_output_dir(Path(args.out) if args.out else directory / "figures")
        paths = plot_directory(directory, all_seeds=args.all_seeds, method=args.method,
                               times_s=args.times, out=out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"cosim plot: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in paths:
        print(path)
    return EXIT_OK


def cmd_service(args, rest: list[str]) -> int:
    from services.runtime import main as service_main
    return service_main(args.name, rest)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cosim",
        description="Multi-process co-simulator of a robot offloading data over a 28 GHz mmWave "
                    "link among moving obstacles (NMPC + CBF, lockstep over Zenoh, MCAP traces).")
    parser.add_argument("--version", action="version", version=_version())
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
    run.add_argument("--port", type=_port, help="the orchestrator's loopback port (default: a free one)")
    run.add_argument("--external-services", action="store_true",
                     help="do not start the services; wait for services started by hand with "
                          "`cosim service NAME --run-id ID --endpoint tcp/127.0.0.1:PORT "
                          "--secret-file FILE`")
    run.add_argument("--external", action="append", choices=p.SERVICES, metavar="SERVICE",
                     help="start every service but this one (repeatable: "
                          f"{', '.join(p.SERVICES)}) and wait for it to join: a service of "
                          "your own that speaks the protocol (docs/protocol.md; "
                          "examples/external_planner), started with --run-id, --endpoint and "
                          "--secret-file as `cosim service` is")
    run.add_argument("--secret-file", metavar="FILE",
                     help="with --external(-services): the run's secret, which every message is "
                          "authenticated with (read if it exists, else created with mode 600; "
                          "default DIR/run.secret). Give the same file to every service")
    run.add_argument("--zenoh-config", metavar="FILE",
                     help="the orchestrator's Zenoh JSON5 configuration (router with TLS and an ACL "
                          "for services on other hosts: see deploy/); implies --external-services")
    run.add_argument("--live", nargs="?", type=_port, const=8765, default=None, metavar="PORT",
                     help="serve the run's channels (the same as the trace's) over the Foxglove "
                          "WebSocket protocol on ws://127.0.0.1:PORT (default 8765) while it runs; "
                          "in Foxglove: Open connection > Foxglove WebSocket")
    run.add_argument("--realtime", action="store_true",
                     help="pace the cycle to 100 ms of wall-clock time; a planner that misses the "
                          "deadline (orchestrator.realtime_budget_ms) is replaced by a fallback "
                          "and counted (default: lockstep as fast as possible)")
    run.add_argument("--quiet", action="store_true", help="no progress line")
    run.add_argument("--json", action="store_true", help="also print the summary as JSON")
    run.set_defaults(func=cmd_run)

    cmp = sub.add_parser("compare", help="every method on the same seeds: tables like the paper's",
                         description="Run proposed, the paper's baselines (motion_baseline, comm_baseline) and "
                                     "the references beyond it (rate_only, best_fixed_rate, "
                                     "offline_optimum) on the same seeds "
                                     "under both power conventions (report: energies; clip: lost data) "
                                     "and print mean, 95% CI and median per method, and the paired "
                                     "total-energy reduction of the proposed method. Writes "
                                     "DIR/compare.csv, DIR/compare.json, DIR/compare.md and DIR/runs/*. "
                                     "Finished runs (same scenario, overrides, seed and code) are "
                                     "reused. On 2 cores 20 seeds of Scenario 1 (240 runs) took 7-11 min on 2026-12-21, 10 seeds "
                                     "10 min on 2026-12-22 with other work beside it (a shared VM whose speed varies).")
    _scenario_args(cmp, single_run=False)
    cmp.add_argument("--seeds", type=_seeds, default=None,
                     help="e.g. 1-20 (default for a scenario file), 1,4,9; with --random-scenarios "
                          "the default is one run per scenario with its own seed")
    cmp.add_argument("--random-scenarios", type=_scenario_count, metavar="N",
                     help="instead of SCENARIO: compare over N scenarios drawn from the random family "
                          "(cosim scenario random --seed 1..N)")
    _batch_args(cmp, default_methods=methods.default_compare())
    cmp.add_argument("--run-every-policy", action="store_true",
                     help="run every clip run (default: a clip run whose report twin never met "
                          "the power limit sends the same rates, so its trace is written from "
                          "the twin's messages: experiments/policy_twin.py)")
    cmp.add_argument("--pareto", action="store_true",
                     help="also sweep every method's time knob (NMPC methods: "
                          "planner.reference_speed_mps; best_fixed_rate: its arrival cap; "
                          "offline_optimum: its arrival time) under 'report', and write "
                          "DIR/pareto.csv, the energy-time front figure DIR/figures/fig9_* and "
                          "a matched-arrival table in compare.md (experiments/pareto.py). About "
                          "40 more runs per seed, the slowest ~50 s of simulated time")
    cmp.add_argument("--matched", action="store_true",
                     help="only the runs of --pareto's matched-arrival table (those that can "
                          "arrive by the proposed run's time: best_fixed_rate capped at it, "
                          "energy_nmpc and offline_optimum targeting 0.25, 0.5 and 1 s before "
                          "it, the other NMPC methods at faster reference speeds): the table "
                          "and DIR/pareto.csv, no front figure; a few runs per seed")
    cmp.add_argument("--out", help="output directory (default runs/compare-<name>)")
    cmp.set_defaults(func=cmd_compare)

    sw = sub.add_parser("sweep", help="a grid over scenario keys x methods x seeds, one CSV",
                        description="Run every point of a grid over scenario keys (several --grid "
                                    "options make a product) for each method and seed, and write "
                                    "DIR/sweep.csv with one row per run and the grid values as "
                                    "columns. Resumable: finished runs (same scenario, overrides, "
                                    "seed and code) are not run again.")
    _scenario_args(sw, single_run=False)
    sw.add_argument("--grid", action="append", required=True, metavar="SECTION.KEY=V1,V2,...",
                    help="one axis of the grid, e.g. buffer.psi_Mbps=100,500,1000 (repeatable)")
    sw.add_argument("--seeds", type=_seeds, default=_seeds("1"), help="e.g. 1-5 (default 1)")
    _batch_args(sw, default_methods=["proposed"])
    sw.add_argument("--cluster", metavar="tcp://HOST:8786",
                    help="run on an existing Dask distributed scheduler instead of a local pool")
    sw.add_argument("--out", help="output directory (default runs/sweep-<name>)")
    sw.set_defaults(func=cmd_sweep)

    plot = sub.add_parser("plot", help="the paper's figures (PNG) from the traces of a run, compare or sweep",
                          description="Draw, from the MCAP traces alone (every trace.mcap below DIR), "
                                      "trajectory snapshots over the CNR map (Fig. 2), transmit power, "
                                      "buffer and LOS over time (Fig. 3) and, for runs that differ in "
                                      "psi, trajectories per psi (Fig. 4) and, for a directory with several "
                                      "methods of a scenario, total energy against time to goal "
                                      "for every run (fig5) and the energy per method (fig7); from a "
                                      "sweep's sweep_reductions.csv the reductions against the base "
                                      "station's distance (fig6), from a `cosim retreat` result fig8, "
                                      "and from a `compare --pareto`'s pareto.csv every method's "
                                      "energy-time front (fig9). Writes DIR/figures/*.png.")
    plot.add_argument("directory", help="a run, compare or sweep directory")
    plot.add_argument("--all-seeds", action="store_true",
                      help="figures for every seed (default: the lowest seed per scenario)")
    plot.add_argument("--method", default="proposed", type=_method,
                      help="method of the psi figure (default proposed)")
    plot.add_argument("--out", help="directory for the PNG files (default DIR/figures)")
    plot.add_argument("--times", type=float, nargs="+", metavar="T_S",
                      help="snapshot times in seconds (default: spread over the runs)")
    plot.set_defaults(func=cmd_plot)

    rt = sub.add_parser("retreat", help="is reversing (or waiting) a method's cheapest plan? a search at every onset",
                        description="Run a method in process on each scenario and seed; wherever its "
                                    "NMPC starts to reverse (or to slow below 0.1 m/s mid-course), "
                                    "solve the same horizon problem again with v >= 0 (v >= 0.1 m/s) "
                                    "from seven starts, and compare the method's own objective J: a "
                                    "ratio J_moving / J_chosen above 1 says the chosen plan was the "
                                    "cheaper one. Prints a row per scenario and kind of onset and "
                                    "writes DIR/retreat.json; `cosim plot DIR` draws the robot's "
                                    "bearing beside the people's shadows with the reverse and slow "
                                    "segments (experiments/retreat.py).")
    rt.add_argument("scenarios", nargs="+", metavar="SCENARIO", help="scenario files (TOML)")
    rt.add_argument("--method", default="comm_baseline", choices=NMPC_METHODS,
                    help="the NMPC method to analyse (default comm_baseline)")
    rt.add_argument("--seeds", type=_seeds, default=_seeds("1-20"), help="e.g. 1-5 (default 1-20)")
    rt.add_argument("--psi-Mbps", dest="psi_Mbps", type=float,
                    help="override buffer.psi_Mbps, the incoming data rate")
    rt.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override any scenario key (repeatable); see docs/scenarios.md")
    rt.add_argument("--jobs", type=_positive_int, default=None,
                    help="runs in parallel (default: number of cores)")
    rt.add_argument("--out", help="output directory (default runs/retreat)")
    rt.set_defaults(func=cmd_retreat, seed=None)

    mt = sub.add_parser("methods", help="the planner methods: built-in and plugins, with their roles",
                        description="List every planner method that planner.method and --methods "
                                    "accept, every channel model of channel.kind and every obstacle "
                                    "motion of obstacle_motion: the built-in ones and those of "
                                    "installed plugins (entry points of the groups "
                                    f"{methods.ENTRY_POINT_GROUP!r}, 'mmwave_cosim.channels' and "
                                    "'mmwave_cosim.motions'), "
                                    "with role, label, description and where each comes from. A "
                                    "default compare runs the roles proposed, baseline and reference.")
    mt.add_argument("--json", action="store_true", help="as JSON (one object per method)")
    mt.set_defaults(func=cmd_methods)

    scen = sub.add_parser("scenario", help="scenario tools (random families)")
    scen_sub = scen.add_subparsers(dest="scenario_command", required=True)
    rnd = scen_sub.add_parser("random", help="draw a valid scenario from the documented random family",
                              description="Draw a scenario in the spirit of the paper: base station on the "
                                          "boundary, a crossing start -> goal, 3-6 obstacles whose shadows "
                                          "lie on the reference path, goal in LOS at arrival. The "
                                          "distribution is documented in experiments/random_scenario.py "
                                          "and docs/scenarios.md.")
    rnd.add_argument("--seed", type=_seed, required=True, help="family seed (also the scenario's seed)")
    rnd.add_argument("--out", required=True, help="TOML file to write (refused if it exists)")
    rnd.add_argument("--force", action="store_true", help="replace an existing --out file")
    rnd.set_defaults(func=cmd_scenario_random)

    add_trace_commands(sub)

    service = sub.add_parser("service", help="serve one component (started by `cosim run`)",
                             add_help=False,
                             description="Serve one component of a run over Zenoh: `cosim service "
                                         "NAME --help` lists its options.")
    service.add_argument("name", choices=p.SERVICES)
    service.set_defaults(func=None)
    parser.service_parser = service   # `cosim service --help` prints it (see main)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        parser = build_parser()   # imports what the commands' options need
    except KeyboardInterrupt:
        print("cosim: interrupted while starting; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    if argv[:1] == ["service"]:
        if argv[1:2] in (["-h"], ["--help"]):
            parser.service_parser.print_help()
            return EXIT_OK
        args, rest = parser.parse_known_args(argv)
        return cmd_service(args, rest)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except BrokenPipeError:   # `cosim ... | head`: the reader left; no traceback for that
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except KeyboardInterrupt:
        # Outside a run's or a batch's own handling (which close the trace and say what is
        # on disk): while a scenario loads, a plot draws, a trace is read.
        print(f"\ncosim {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    raise SystemExit(main())
