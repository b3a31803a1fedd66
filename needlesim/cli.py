"""The ``needlesim`` command line.

Each subcommand is a small function that parses nothing itself; argument parsing lives in
:func:`build_parser`. Errors a user can fix (a bad value, an unknown name) print one line,
``needlesim: error: ...``, and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from needlesim import __version__


def _cmd_demo(args: argparse.Namespace) -> int:
    from needlesim.demo import demo_report

    print(demo_report())
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    from needlesim.scenario import bundled_scenarios, load_scenario
    from needlesim.sweep import is_sweep_file, load_sweep

    rows = []
    for name in bundled_scenarios():
        item = load_sweep(name) if is_sweep_file(name) else load_scenario(name)
        kind = "sweep" if is_sweep_file(name) else item.experiment
        rows.append((name, kind, item.reference))
    width = max(len(r[0]) for r in rows)
    kind_width = max(len(r[1]) for r in rows)
    for name, kind, reference in rows:
        print(f"{name:<{width}}  {kind:<{kind_width}}  {reference}")
    return 0


def _format_value(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.3f}"
    return str(value)


def print_result_table(result) -> None:
    """The short table ``needlesim run`` prints: metrics, then published-vs-ours rows."""
    from needlesim.results import flatten

    print(f"{result.scenario}  [{result.engine} engine]  {result.reference}")
    for key, value in flatten(result.metrics).items():
        print(f"  {key:<36} {_format_value(value)}")
    if result.comparison:
        print(f"  {'published quantity':<36} {'thesis':>9} {'ours':>9} {'diff':>9}")
        for row in result.comparison:
            print(f"  {row['quantity']:<36} {_format_value(row['published']):>9} "
                  f"{_format_value(row['ours']):>9} {_format_value(row['difference']):>9}")


def _default_out(scenario: str) -> Path:
    """``out/<name>``: the file's stem for a path, the bundled name with ``-`` for ``/`` otherwise."""
    path = Path(scenario)
    return Path("out") / (path.stem if path.suffix == ".toml" else scenario.replace("/", "-"))


def _cmd_run(args: argparse.Namespace) -> int:
    from needlesim.runner import run, write_run
    from needlesim.scenario import load_scenario, parse_overrides
    from needlesim.sweep import is_sweep_file

    if is_sweep_file(args.scenario):
        if args.record:
            raise ValueError("--record: records one scenario run, not a sweep file")
        return _cmd_sweep(args)
    if args.record and args.record.suffix != ".rrd":
        raise ValueError(f"--record: the recording file must end in .rrd, got {args.record}")
    scenario = load_scenario(args.scenario, parse_overrides(args.set))
    if args.record:
        from needlesim.recording import run_recorded

        try:
            result = run_recorded(scenario, args.engine, args.record, runs=args.runs)
        except KeyboardInterrupt:
            print(f"needlesim: interrupted; {args.record} holds the run so far", file=sys.stderr)
            raise
    else:
        result = run(scenario, engine=args.engine, runs=args.runs)
    written = write_run(result, args.out or _default_out(args.scenario), scenario.published)
    print_result_table(result)
    print(f"wrote {written / 'result.json'} and {written / 'figure.png'}")
    if args.record:
        print(f"wrote {args.record} (open it with: needlesim view {args.record})")
    return 0


def _has_display() -> bool:
    """Whether a viewer window can open: always on macOS and Windows, with X11/Wayland elsewhere."""
    import os

    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _cmd_view(args: argparse.Namespace) -> int:
    import subprocess

    from rerun.chunk import RrdReader

    path = args.file
    if not path.is_file():
        raise ValueError(f"FILE: no such recording: {path}")
    try:
        RrdReader(path).recordings()
    except Exception as error:  # the reader raises its own error types for a damaged file
        raise ValueError(f"FILE: {path} is not a readable Rerun recording ({error})") from error
    if not _has_display():
        print(f"needlesim: no display here; open the recording where there is one: rerun {path} "
              "(rerun-sdk's viewer), or drop the file on the web viewer at https://rerun.io/viewer",
              file=sys.stderr)
        return 2
    return subprocess.call([sys.executable, "-m", "rerun_cli", str(path)])


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from needlesim.evaluate import evaluate

    env_kwargs = {"scenario": args.scenario} if args.scenario else {}
    evaluate(args.controller, episodes=args.episodes, seed=args.seed, workers=args.workers,
             engine=args.engine, env_engine=args.env_engine, **env_kwargs)
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from needlesim.report import write_report

    write_report(args.out, workers=args.workers, record=args.record, executor=args.executor)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from needlesim.scenario import parse_overrides
    from needlesim.sweep import load_sweep, print_sweep_table, run_sweep, write_sweep

    sweep = load_sweep(args.scenario, parse_overrides(args.set))
    result = run_sweep(sweep, workers=getattr(args, "workers", None), engine=args.engine, progress=True,
                       executor=getattr(args, "executor", "local"))
    written = write_sweep(result, args.out or _default_out(args.scenario))
    print_sweep_table(result)
    print(f"wrote {written / 'sweep.json'}")
    return 0


def _add_common(command: argparse.ArgumentParser) -> None:
    command.add_argument("scenario", metavar="SCENARIO", help="a bundled name such as ch6/scenario3, or a TOML path")
    command.add_argument("--engine", default="sim", help="sim (the MuJoCo testbed with the models in lockstep; default) or model (the analytic models alone: milliseconds)")
    command.add_argument("--out", type=Path, help="result directory (default: out/<scenario>)")
    command.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                         help="override a scenario key, e.g. --set tissue.tip_force_N=0.3 (TOML value syntax)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlesim",
        description="Physics-simulated testbed for needle insertion and steering in soft tissue.",
    )
    parser.add_argument("--version", action="version", version=f"needlesim {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = commands.add_parser("demo", help="print a short demonstration of the Chapter 3-5 models")
    demo.set_defaults(handler=_cmd_demo)
    listing = commands.add_parser("list", help="list the bundled scenarios with their thesis reference")
    listing.set_defaults(handler=_cmd_list)
    run = commands.add_parser("run", help="run one scenario and write result.json and figure.png")
    _add_common(run)
    run.add_argument("--record", type=Path, metavar="FILE.rrd",
                     help="also write a Rerun recording of the run (headless; open it with needlesim view)")
    run.add_argument("--runs", type=int, default=1, metavar="N",
                     help="sim engine: N trials with seeded sensor noise and varied tissue; mean and std")
    run.set_defaults(handler=_cmd_run)
    sweep = commands.add_parser("sweep", help="run a sweep file in parallel processes and print one summary table")
    _add_common(sweep)
    sweep.add_argument("--workers", type=int, default=None, help="worker processes (default: one per core)")
    sweep.set_defaults(handler=_cmd_sweep, record=None)
    view = commands.add_parser("view", help="open a Rerun recording (needlesim run --record) in the Rerun viewer")
    view.add_argument("file", type=Path, metavar="FILE.rrd", help="the recording")
    view.set_defaults(handler=_cmd_view)
    report = commands.add_parser("report", help="run every bundled scenario; write a Markdown page with figures")
    report.add_argument("--out", type=Path, default=Path("report"), help="output folder (default: report/)")
    report.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    report.add_argument("--executor", default="local", help="local processes, or ray (a Ray cluster; needs needlesim[ray])")
    report.add_argument("--record", action="store_true",
                        help="also write a Rerun recording of every run into DIR/recordings (sim ones ~30 MB each)")
    report.set_defaults(handler=_cmd_report)
    evaluation = commands.add_parser(
        "evaluate", help="run a baseline controller on the steering env over a fixed seed set; print a table")
    evaluation.add_argument("controller", metavar="CONTROLLER", help="none, bangbang, planned or mpc")
    evaluation.add_argument("--episodes", type=int, default=10, help="episodes (seeds SEED, SEED+1, ...)")
    evaluation.add_argument("--seed", type=int, default=0, help="first seed")
    evaluation.add_argument("--workers", type=int, default=None, help="processes (default: one per core)")
    evaluation.add_argument("--scenario", default=None, help="scenario configuring the env (default: the controller's)")
    evaluation.add_argument("--engine", default="local", help="where episodes run: local processes or ray (needs needlesim[ray])")
    evaluation.add_argument("--env-engine", default=None, help="the env's engine: sim (MuJoCo, default) or model (Chapter 6 model)")
    evaluation.set_defaults(handler=_cmd_evaluate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        return args.handler(args)
    except ValueError as error:
        print(f"needlesim: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("needlesim: interrupted", file=sys.stderr)
        return 130
