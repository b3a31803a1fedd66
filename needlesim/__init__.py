"""needlesim: a physics-simulated testbed for needle insertion and steering in soft tissue.

The analytic models of T. D. Lehmann's thesis (University of Alberta, 2018) live in
:mod:`needlesim.models`; conventions (units, axes, signs, depth) in :mod:`needlesim.conventions`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("needlesim")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = ["load_scenario", "run", "__version__"]


def __getattr__(name):
    """``needlesim.run`` and ``needlesim.load_scenario``, imported on first use (PEP 562), so that
    ``import needlesim`` (and the CLI's ``list`` and ``--help``) stays cheap."""
    if name == "run":
        from needlesim.runner import run
        return run
    if name == "load_scenario":
        from needlesim.scenario import load_scenario
        return load_scenario
    raise AttributeError(f"module 'needlesim' has no attribute {name!r}")
