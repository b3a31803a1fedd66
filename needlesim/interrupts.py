"""Stop signals that never cut a write in half: SIGINT (Ctrl-C), SIGTERM (``timeout``, ``kill``,
container stops, schedulers) and SIGHUP (the terminal or SSH session closed).

Python runs a signal handler between two bytecodes of the main thread, wherever that is. Raising
from the handler there (Python's default for SIGINT, this project's before for SIGTERM) can stop a
recorder halfway through buffering one row of columns, or inside Rerun's ``send_columns``, and
the file is then closed holding columns of different lengths (Rerun: "All columns must have the
same length"), which its own reader rejects. So:

* :func:`handle_stop_signals` (the CLI's ``main``) installs :func:`_on_stop_signal` for the three
  signals;
* code that must not be cut, a recorder's writes (one time step's rows and frame, an ultrasound
  frame, a flush, closing the file), runs inside ``with atomic:`` (or in a function decorated
  ``@atomic``). There the handler only records
  the signal; the section raises it when it ends, i.e. at the next time-step boundary of the run.
  Outside a section the handler raises at once (a simulation step, a solve, a wait on worker
  processes carries nothing a reader could find half written), so a run stops within one time step;
  but not inside an import (a module's first use, e.g. NumPy's lazily loaded ``numpy.random``):
  there C code that calls back into Python may clear the exception and the stop would be lost (or
  an extension be left half initialised: MuJoCo's "initialization failed"), so the signal is
  delivered again :data:`IMPORT_RETRY_S` later, until the import is done.

The exception is :class:`Interrupted` (SIGINT), :class:`Terminated` (SIGTERM) or :class:`HungUp`
(SIGHUP), all ``KeyboardInterrupt`` so every ``finally`` and ``with`` on the way out runs (a
recording is closed, a result directory's staging is removed, worker processes are stopped); the
CLI turns them into exit status 130, 143 and 129 (128 + the signal's number).
Signals are delivered to the main thread only; sections in other threads are atomic as well
(the count is per process), which only delays a stop to the end of their write.
"""

from __future__ import annotations

import functools
import signal
import threading
from contextlib import contextmanager

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""The signals that stop a command."""


class Interrupted(KeyboardInterrupt):
    """SIGINT (Ctrl-C): exit status 130."""

    exit_status = 130
    word = "interrupted"


class Terminated(Interrupted):
    """SIGTERM: exit status 143."""

    exit_status = 143
    word = "terminated"


class HungUp(Interrupted):
    """SIGHUP: exit status 129."""

    exit_status = 129
    word = "hung up"


class _Atomic:
    """``with atomic:`` defers a stop signal to the end of the block (module docstring); blocks nest."""

    __slots__ = ("depth", "pending")

    def __init__(self):
        self.depth = 0
        self.pending: int | None = None   # the signal received inside the outermost block, if any

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, *exc) -> None:
        self.depth -= 1
        if self.depth == 0 and self.pending is not None:
            signum, self.pending = self.pending, None
            raise _exception(signum)

    def __call__(self, function):
        """``@atomic``: the whole call is one atomic section."""
        @functools.wraps(function)
        def uninterrupted(*args, **kwargs):
            with self:
                return function(*args, **kwargs)
        return uninterrupted


atomic = _Atomic()
"""The process's one atomic-section guard (module docstring)."""


def _exception(signum: int) -> Interrupted:
    return {signal.SIGTERM: Terminated, signal.SIGHUP: HungUp}.get(signum, Interrupted)()


IMPORT_RETRY_S = 0.01
"""How soon a stop signal that arrived inside an import is delivered again [s] (module docstring)."""


def _inside_import(frame) -> bool:
    """Whether ``frame`` runs inside Python's import machinery (a module being executed)."""
    while frame is not None:
        if frame.f_code.co_filename.startswith("<frozen importlib"):
            return True
        frame = frame.f_back
    return False


def _on_stop_signal(signum, frame) -> None:
    if atomic.depth:
        if atomic.pending is None:   # the first signal decides the exit status
            atomic.pending = signum
        return
    if _inside_import(frame):
        # Raising here can be lost: a module's top-level code runs C that calls back into Python and
        # clears any error (NumPy's ctypes checks, abc registration), and the run goes on as if no
        # signal came. Deliver it again once the import is done.
        retry = threading.Timer(IMPORT_RETRY_S, signal.raise_signal, (signum,))
        retry.daemon = True
        retry.start()
        return
    raise _exception(signum)


@contextmanager
def handle_stop_signals():
    """Install the stop handler for SIGINT and SIGTERM for the duration of the block (main thread
    only; elsewhere a no-op), and restore the previous handlers afterwards."""
    try:
        previous = {signum: signal.signal(signum, _on_stop_signal) for signum in STOP_SIGNALS}
    except ValueError:   # not the main thread: signals are not ours to handle
        yield
        return
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        atomic.pending = None
