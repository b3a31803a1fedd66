"""The ``needlesim`` command line.

Each subcommand is a small function that parses nothing itself; argument parsing lives in
:func:`build_parser`. Errors a user can fix (a bad value, an unknown name, a path that cannot be
written, a simulation that diverges) print one line, ``needlesim: error: ...``, and exit with
status 2. Ctrl-C (SIGINT) exits with 130, SIGTERM with 143 and SIGHUP with 129, each after closing a
recording so it stays readable (a signal never cuts one of its writes: :mod:`needlesim.interrupts`)
and stopping any worker processes, and none leaves a result directory. Warnings about a run's
validity (a model outside its domain, a MuJoCo warning) are printed on stderr,
``needlesim: warning: ...``, and kept in the result's ``warnings``. Output into a pipe whose reader has left (``needlesim list | head -1``)
ends the command quietly with status 141, as a writer killed by SIGPIPE.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from needlesim import __version__
from needlesim.interrupts import handle_stop_signals
from needlesim.parallel import end_progress_line


def _cmd_demo(args: argparse.Namespace) -> int:
    from needlesim.demo import demo_report

    print(demo_report())
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    import tomllib

    from needlesim.bundled import bundled_scenarios, file_kind

    rows = []
    for name, resource in bundled_scenarios().items():  # as written: the suite validates every file
        data = tomllib.loads(resource.read_text(encoding="utf-8"))
        rows.append((name, file_kind(data), data.get("reference", "")))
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


def _print_warnings(warnings) -> None:
    for line in warnings:
        print(f"needlesim: warning: {line}", file=sys.stderr)


def _cmd_run(args: argparse.Namespace) -> int:
    from needlesim.results import claim_file, claim_out_dir
    from needlesim.runner import run, write_run
    from needlesim.scenario import load_scenario, parse_overrides
    from needlesim.sweep import is_sweep_file

    if is_sweep_file(args.scenario):
        if args.record:
            raise ValueError("--record: records one scenario run, not a sweep file")
        return _cmd_sweep(args)
    scenario = load_scenario(args.scenario, parse_overrides(args.set))
    recording = False  # a stop from the recorded run's start on names the recording (it holds the run so far)
    try:
        with claim_out_dir(args.out or _default_out(args.scenario), "--out") as out:
            if args.record:
                from needlesim.recording import check_record_path, run_recorded

                check_record_path(args.record, "--record", out_dir=out)
                with claim_file(args.record, "--record"):
                    recording = True
                    result = run_recorded(scenario, args.engine, args.record, runs=args.runs)
                if not Path(args.record).is_file():
                    raise ValueError(f"--record {args.record} was removed while the run wrote it")
            else:
                result = run(scenario, engine=args.engine, runs=args.runs)
            _print_warnings(result.warnings)
            written = write_run(result, out, scenario.published, key="--out")
    except KeyboardInterrupt as stop:
        if recording:
            stop.add_note(f"{args.record} holds the run so far")
        raise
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
    import warnings

    try:
        with warnings.catch_warnings():   # a file without footer is read by a whole-file scan: we read it anyway
            warnings.simplefilter("ignore")
            for _ in RrdReader(path).stream():   # every chunk decodes: a damaged middle is found here
                pass
    except Exception as error:  # the reader raises its own error types for a damaged file
        raise ValueError(f"FILE: {path} is not a readable Rerun recording ({' '.join(str(error).split())[:300]})") from error
    if not _has_display():
        print(f"needlesim: no display here; open the recording where there is one: rerun {path} "
              "(rerun-sdk's viewer), or drop the file on the web viewer at https://rerun.io/viewer",
              file=sys.stderr)
        return 2
    return subprocess.call([sys.executable, "-m", "rerun_cli", str(path)])


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from needlesim.evaluate import evaluate

    env_kwargs = {"scenario": args.scenario} if args.scenario else {}
    evaluate(args.controller, episodes=args.episodes, seed=args.seed, env_id=args.env, workers=args.workers,
             executor=args.executor, env_engine=args.engine, **env_kwargs)
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from needlesim.report import write_report

    write_report(args.out, workers=args.workers, record=args.record, executor=args.executor)
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from needlesim.results import claim_out_dir
    from needlesim.scenario import parse_overrides
    from needlesim.sweep import load_sweep, print_sweep_table, run_sweep, write_sweep

    sweep = load_sweep(args.scenario, parse_overrides(args.set))
    with claim_out_dir(args.out or _default_out(args.scenario), "--out") as out:
        result = run_sweep(sweep, workers=args.workers, engine=args.engine, progress=True, executor=args.executor)
        _print_warnings(result.warnings)
        written = write_sweep(result, out, key="--out")
    print_sweep_table(result)
    print(f"wrote {written / 'sweep.json'}")
    return 0


def _add_parallel(command: argparse.ArgumentParser) -> None:
    """``--workers`` and ``--executor``, the same on sweep, report and evaluate (and run, for sweep files)."""
    command.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    command.add_argument("--executor", default="local",
                         help="where jobs run: local processes (default) or ray (a Ray cluster; needs the ray extra, pip install .[ray])")


def _add_common(command: argparse.ArgumentParser) -> None:
    command.add_argument("scenario", metavar="SCENARIO", help="a bundled name such as ch6/scenario3, or a TOML path")
    command.add_argument("--engine", default="sim", help="the bench the models run in lockstep on: sim (the MuJoCo testbed; default) or model (the energy-model bench: a fraction of a second)")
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
                     help="N trials with seeded sensor noise and varied tissue; mean and std")
    _add_parallel(run)
    run.set_defaults(handler=_cmd_run)
    sweep = commands.add_parser("sweep", help="run a sweep file in parallel processes and print one summary table")
    _add_common(sweep)
    _add_parallel(sweep)
    sweep.set_defaults(handler=_cmd_sweep, record=None)
    view = commands.add_parser("view", help="open a Rerun recording (needlesim run --record) in the Rerun viewer")
    view.add_argument("file", type=Path, metavar="FILE.rrd", help="the recording")
    view.set_defaults(handler=_cmd_view)
    report = commands.add_parser("report", help="run every bundled scenario; write a Markdown page with figures")
    report.add_argument("--out", type=Path, default=Path("report"), help="output folder (default: report/)")
    _add_parallel(report)
    report.add_argument("--record", action="store_true",
                        help="also write a Rerun recording of every run into DIR/recordings (sim ones ~30 MB each)")
    report.set_defaults(handler=_cmd_report)
    evaluation = commands.add_parser(
        "evaluate", help="run a controller (a baseline or your own) on the steering env over a fixed seed set; print a table")
    evaluation.add_argument("controller", metavar="CONTROLLER",
                            help="a baseline (none, bangbang, planned, mpc, ...: needlesim.controllers.CONTROLLERS) "
                                 "or an outside policy module:attribute, a callable returning an object with "
                                 "act(obs) (and optionally reset(obs, info)), e.g. mypackage.policies:make_policy")
    evaluation.add_argument("--env", default=None, metavar="ENV_ID",
                            help="the env variant (default: the baseline's; needlesim/NeedleSteering-v0 for "
                                 "an outside policy)")
    evaluation.add_argument("--episodes", type=int, default=10, help="episodes (seeds SEED, SEED+1, ...)")
    evaluation.add_argument("--seed", type=int, default=0, help="first seed")
    evaluation.add_argument("--scenario", default=None, help="scenario configuring the env (default: the controller's)")
    evaluation.add_argument("--engine", default=None, help="the env's engine: sim (MuJoCo, default) or model (Chapter 6 model)")
    _add_parallel(evaluation)
    evaluation.set_defaults(handler=_cmd_evaluate)
    return parser


def _one_line(error: BaseException) -> str:
    """The message of an error a user can act on, on one line (OS errors name their file)."""
    if isinstance(error, OSError):
        name = f" {error.filename}" if error.filename else ""
        return f"cannot use{name}: {error.strerror or error}"
    if isinstance(error, RecursionError):
        return "input nested too deeply"
    return " ".join(str(error).split())


def _user_errors() -> tuple[type[BaseException], ...]:
    """What the CLI reports in one line: bad values, paths it cannot use, a diverged simulation, a
    missing optional extra (each names what to change), not programming errors."""
    errors = (ValueError, OSError, RecursionError, MemoryError)
    for module, name in (("needlesim.testbed", "SimulationDivergedError"), ("needlesim.parallel", "ExtraMissing")):
        if module in sys.modules:
            errors += (getattr(sys.modules[module], name),)
    return errors


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        with handle_stop_signals():
            return args.handler(args)
    except BrokenPipeError:   # the reader of our output left (`needlesim list | head -1`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())   # so that flushing stdout at exit raises nothing more
        return 141                               # 128 + SIGPIPE, what the shell reports for a killed writer
    except _user_errors() as error:
        end_progress_line()
        print(f"needlesim: error: {_one_line(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as stop:   # a plain one (before the handlers were installed) is Ctrl-C's
        notes = "".join(f"; {note}" for note in getattr(stop, "__notes__", ()))
        end_progress_line()
        print(f"needlesim: {getattr(stop, 'word', 'interrupted')}{notes}", file=sys.stderr)
        return getattr(stop, "exit_status", 130)
