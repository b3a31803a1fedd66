"""needlesim: a physics-simulated testbed for needle insertion and steering in soft tissue.

The analytic models of T. D. Lehmann's thesis (University of Alberta, 2018) live in
:mod:`needlesim.models`; conventions (units, axes, signs, depth) in :mod:`needlesim.conventions`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("needlesim")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

from needlesim.runner import run
from needlesim.scenario import load_scenario

__all__ = ["load_scenario", "run", "__version__"]
