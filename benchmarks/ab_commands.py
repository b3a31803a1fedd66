"""Same-moment comparison of the user-facing commands between this checkout and another one.

Run: python benchmarks/ab_commands.py OTHER [CASE ...] [--pairs N]

``OTHER`` is the Python interpreter of another install (a venv with an older needlesim installed:
``.../bin/python``) or another checkout (a ``git worktree`` of an older commit: its ``needlesim``
imported through ``PYTHONPATH``, its scenarios and scene found beside the package; only where this
interpreter's needlesim is not an editable install, whose import finder maps ``needlesim.scenarios``
to this checkout whatever ``PYTHONPATH`` says). Each case is one
whole command in a fresh process, run from an empty scratch folder, as a user runs it; the two
sides alternate, and which goes first alternates too, so that each pair of wall times is taken at
the same moment (on a shared host the absolute times move by tens of percent within an hour).
Printed per case: each side's median and best wall time and the median ratio of the pairs (other
over this: above 1, this checkout is faster).

Cases (default: all but ``report``): ``import`` (``import needlesim``), ``list``, ``help``
(``needlesim --help``), ``run-model`` / ``run-sim`` (``needlesim run ch6/scenario3`` on each
engine), ``sweep`` (``needlesim sweep ch6/sensitivity --engine model``), ``report``
(``needlesim report``, minutes). ``--pairs``: pairs per case (default 5; 2 for ``report``).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

THIS = Path(__file__).resolve().parent.parent
CASES = {
    "import": ["-c", "import needlesim"],
    "list": ["-m", "needlesim", "list"],
    "help": ["-m", "needlesim", "--help"],
    "run-model": ["-m", "needlesim", "run", "ch6/scenario3", "--engine", "model", "--out", "{out}"],
    "run-sim": ["-m", "needlesim", "run", "ch6/scenario3", "--engine", "sim", "--out", "{out}"],
    "sweep": ["-m", "needlesim", "sweep", "ch6/sensitivity", "--engine", "model", "--out", "{out}"],
    "report": ["-m", "needlesim", "report", "--out", "{out}"],
}
DEFAULT_CASES = [case for case in CASES if case != "report"]


def side(other: str) -> tuple[str, dict]:
    """``(python, environment)`` that runs ``other``'s needlesim: a checkout through PYTHONPATH with
    this interpreter, or another interpreter as it is installed."""
    path = Path(other)
    if (path / "needlesim" / "__init__.py").is_file():
        if path.resolve() != THIS and any(getattr(finder, "__module__", "").startswith("__editable__")
                                          for finder in sys.meta_path):
            raise SystemExit(f"OTHER: {other} is a checkout, but this interpreter's needlesim is an editable "
                             "install, whose finder would serve the other side this checkout's scenarios and "
                             "scene; pass the python of a venv with the other commit installed instead")
        return sys.executable, dict(os.environ, PYTHONPATH=str(path.resolve()))
    if path.is_file() and os.access(path, os.X_OK):
        environment = dict(os.environ)
        environment.pop("PYTHONPATH", None)
        return str(path), environment
    raise SystemExit(f"OTHER: {other} is neither a checkout with a needlesim package nor a Python interpreter")


def timed(python: str, environment: dict, case: str) -> float:
    """Wall time [s] of one command, from an empty scratch folder (its output inside it)."""
    with tempfile.TemporaryDirectory() as scratch:
        arguments = [a.format(out=str(Path(scratch) / "out")) for a in CASES[case]]
        start = time.perf_counter()
        done = subprocess.run([python, *arguments], cwd=scratch, env=environment, capture_output=True, text=True)
        seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{case} failed ({python}): {done.stderr.strip().splitlines()[-1:]}")
    return seconds


def main(argv: list[str]) -> None:
    pairs = None
    if "--pairs" in argv:
        at = argv.index("--pairs")
        pairs = int(argv[at + 1])
        argv = argv[:at] + argv[at + 2:]
    if not argv:
        raise SystemExit(f"usage: python benchmarks/ab_commands.py OTHER [{'|'.join(CASES)} ...] [--pairs N]")
    other, cases = argv[0], argv[1:] or DEFAULT_CASES
    unknown = [case for case in cases if case not in CASES]
    if unknown:
        raise SystemExit(f"unknown case {unknown[0]!r}; cases: {', '.join(CASES)}")
    sides = {"this": side(str(THIS)), "other": side(other)}
    print(f"this: {THIS}\nother: {other}")
    print("| case | this: median / best [s] | other: median / best [s] | other / this (median of pairs) |")
    print("|---|---|---|---|")
    for case in cases:
        count = pairs or (2 if case == "report" else 5)
        times = {"this": [], "other": []}
        for pair in range(count):
            order = ("this", "other") if pair % 2 == 0 else ("other", "this")
            for name in order:
                times[name].append(timed(*sides[name], case))
        ratios = [o / t for o, t in zip(times["other"], times["this"])]
        cells = [f"{statistics.median(times[n]):.3f} / {min(times[n]):.3f}" for n in ("this", "other")]
        print(f"| {case} | {cells[0]} | {cells[1]} | {statistics.median(ratios):.2f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
