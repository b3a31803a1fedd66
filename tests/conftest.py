"""Suite-wide guard: a test never draws noise from fresh entropy; and ``pytest --reverse``.

Every bench and env in the tests is seeded, so each run of the suite computes the same numbers
(a noisy reading drawn from fresh entropy made a test pass or fail by chance). The guard fails a
test at the moment it draws unseeded noise:

* a bench's sensor chain (:class:`needlesim.sensor_chain.SensorChain`) samples noisy readings
  (F/T or guide noise, ultrasound speckle) after a reset without a seed: pass ``seed=`` to the
  bench, or ``reset(seed)`` before stepping;
* a Gymnasium env draws from a generator made from fresh entropy (``np_random`` before any
  ``reset(seed=...)``, as Gymnasium's ``check_env`` does with its first ``reset()``): reset it
  with a seed first.

One exemption, :func:`unseeded_noise_allowed`: Gymnasium's and stable-baselines3's ``check_env``
make fresh envs of their own (the render-mode check, ``env.spec.make``) and reset them without a
seed; what they check there is types and render modes, not numbers.

``pytest --reverse`` runs the tests in the reverse of the collected order: a test whose result
depends on what ran before it (shared state, a cache, a global) shows itself as a difference from
the usual order.
"""

from contextlib import contextmanager

import gymnasium
import pytest

from needlesim.sensor_chain import SensorChain


def pytest_addoption(parser):
    parser.addoption("--reverse", action="store_true", help="run the tests in the reverse of the collected order")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--reverse"):
        items.reverse()


_ALLOWED = [0]  # depth of unseeded_noise_allowed blocks


@contextmanager
def unseeded_noise_allowed():
    """Inside: unseeded draws pass (only around a third-party checker, module docstring)."""
    _ALLOWED[0] += 1
    try:
        yield
    finally:
        _ALLOWED[0] -= 1


def _unseeded(what: str) -> None:
    if _ALLOWED[0]:
        return
    pytest.fail(f"unseeded noise: {what} (seed it so that the test computes the same numbers on every run)",
                pytrace=True)


@pytest.fixture(autouse=True)
def no_unseeded_noise(monkeypatch):
    sample_forces, ultrasound_frame = SensorChain.sample_forces, SensorChain._ultrasound_frame
    np_random = gymnasium.Env.np_random

    def guarded_forces(self, source):
        if self.seed is None and self.draws_noise:
            _unseeded(f"{type(source).__name__} sampled noisy sensors after a reset without a seed")
        return sample_forces(self, source)

    def guarded_frame(self, source):
        if self.seed is None and self.draws_noise:
            _unseeded(f"{type(source).__name__} imaged speckle after a reset without a seed")
        return ultrasound_frame(self, source)

    def guarded_np_random(self):
        if self._np_random is None:
            _unseeded(f"{type(self).__name__} drew from np_random before reset(seed=...)")
        return np_random.fget(self)

    monkeypatch.setattr(SensorChain, "sample_forces", guarded_forces)
    monkeypatch.setattr(SensorChain, "_ultrasound_frame", guarded_frame)
    monkeypatch.setattr(gymnasium.Env, "np_random", property(guarded_np_random, np_random.fset))
