"""Small dense solves on one BLAS thread.

The energy models (:mod:`needlesim.models.energy` and everything built on it: the model engine's
bench, the lockstep models, the planners) solve systems of a few dozen unknowns through LAPACK
(``getrf``/``getrs`` from SciPy and NumPy). OpenBLAS hands every ``getrs`` to its thread pool
whatever its size; on a machine whose cores are busy, the pool's threads wait for a core and a
solve of 2 us takes milliseconds (9.8 ms per call was measured in a model-engine run beside two
busy processes, 83 % of the run). Threads cannot pay for systems this small, so :func:`one_blas_thread`
bounds the BLAS libraries the process has loaded to one thread for the duration of a block, with
threadpoolctl (the library made for this: it finds the loaded BLAS libraries and sets their thread
counts through their own APIs), and restores them after it: outside the block, the user's own
NumPy work keeps its threads.

Blocks nest, also across threads (the thread count is the process's): the first one open sets the
limit (about 12 us with the last to close restoring it), another costs a lock and a counter. The
runner holds one around a whole run (:func:`needlesim.run`), the model engine's bench one around
each :meth:`~needlesim.model_bench.ModelBench.step`, so an env or a user's script stepping the
bench directly is covered too.
"""

from __future__ import annotations

import functools
import threading
from contextlib import contextmanager

_lock = threading.Lock()
_depth = 0          # blocks open, in any thread (the BLAS thread count is the process's)
_limiter = None     # threadpoolctl's limiter while a block is open


@functools.cache
def _controller():
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


@contextmanager
def one_blas_thread():
    """Inside the block, BLAS and LAPACK calls run on the calling thread alone (module docstring)."""
    global _depth, _limiter
    with _lock:
        if _depth == 0:
            _limiter = _controller().limit(limits=1, user_api="blas")
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                _limiter.restore_original_limits()
                _limiter = None
