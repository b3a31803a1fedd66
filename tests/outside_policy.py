"""An outside policy module for ``needlesim evaluate module:attribute``, written into a test's
tmp_path (:func:`write_policy_module`) so that it is found only through ``sys.path`` /
``PYTHONPATH``, as a user's own module would be. Its policies: ``wrapped_bangbang`` (a factory
returning the built-in Section 6.4 baseline: its rows must equal ``evaluate("bangbang")``'s),
``ConstantPush`` (a ``Controller`` subclass, -2 N), ``make_push`` (a bare ``act`` object sending
the normalized -0.2, the same -2 N at the 10 N limit) and ``make_push_function`` (the same as a
plain function), and broken ones for the error paths."""

import os
from pathlib import Path

SOURCE = '''
import numpy as np

from needlesim.controllers import BangBangPI
from needlesim.controllers.base import Controller


def wrapped_bangbang():
    return BangBangPI()


class ConstantPush(Controller):
    def _reset(self, observation, info):
        pass

    def _command(self, observation):
        return -2.0, False


class _Push:
    def act(self, observation):
        return np.array([-0.2, -1.0], np.float32)


def make_push():
    return _Push()


def make_push_function():
    return _Push().act


class _NanOnFifthStep:
    def reset(self, observation, info):
        self.steps = 0

    def act(self, observation):
        self.steps += 1
        return np.array([np.nan if self.steps == 5 else 0.0, -1.0])


def nan_on_fifth_step():
    return _NanOnFifthStep()


class _ThreeRows:
    def act(self, observation):
        return np.zeros(3)


def three_rows():
    return _ThreeRows()


def no_act():
    return object()


NOT_CALLABLE = 3
'''


def write_policy_module(folder: Path, name: str = "outside_policies") -> str:
    """Write the module as ``folder/<name>.py``; return ``name``."""
    (Path(folder) / f"{name}.py").write_text(SOURCE)
    return name


def pythonpath_with(folder) -> str:
    """``PYTHONPATH`` with ``folder`` first and no empty entry (an empty one would put the working
    folder, the checkout, on ``sys.path`` and shadow an installed needlesim with the source tree)."""
    return os.pathsep.join(part for part in (str(folder), os.environ.get("PYTHONPATH", "")) if part)
