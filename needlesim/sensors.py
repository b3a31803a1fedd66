"""Sensor models of the simulated testbed: the base force/torque sensor and the guide force sensor.

Both testbeds of the thesis carry a six-axis JR3 50M31A3-I25 force/torque sensor:

* Section 2.1 (automatic insertion, Chapters 3 and 4): between the needle clamp and the rotation
  motor. It reads the lateral shear forces and bending moments at the needle base. "The
  force/torque sensor's data is filtered by a fourth order Butterworth low-pass filter with a
  cut-off frequency of roughly 30 Hz."
* Section 2.2 (semi-automated insertion, Chapters 5 to 8): at the base of the actuated needle
  guide 2, where it measures the lateral force the guide exerts on the needle (the PID force
  controller's feedback). The thesis names no filter for it.

Sensor model
------------
Per sample ``k`` and channel ``i``: ``raw_i[k] = true_i[k] + sigma_i n_i[k]`` with independent
standard normal ``n_i[k]`` (white, zero mean: a tared sensor has no bias), then
``reading_i = H(raw_i)`` with the causal filter ``H`` (:class:`StreamingButterworth`) or no filter.

Base sensor (Section 2.1). The true inputs are the tissue-load resultants about the clamp
``F_b, M_b`` of :mod:`needlesim.conventions`, in both lateral planes. The sensor measures moments
about its own centre, which sits ``c = 52.75 mm`` behind the clamp tip (Section 3.2.1), so its
"true" moment channels are ``M_R = M_b + F_b c`` (the inverse of the thesis's correction
``M_b = M_R - F_b c``). The reading therefore still needs that clamp-offset correction downstream
(:func:`needlesim.models.quasistatic.clamp_moment`), exactly as on the real testbed. The noise is
added to the sensor's own channels ``F`` and ``M_R``.

Moment axes. Index ``x`` or ``y`` names the lateral plane of a pair ``(F, M)``: ``F_y, M_y`` lie in
the ``y``-``z`` steering plane, ``F_x, M_x`` in the ``x``-``z`` plane, and each pair follows the
sign rule of :mod:`needlesim.conventions` in its own plane: a lone point load ``P`` toward ``+y``
(``+x``) at ``z`` gives ``F_y = P, M_y = P z`` (``F_x = P, M_x = P z``). For the right-handed frame
of the conventions the physical torque vector about the reference point is therefore
``tau = (-M_y, +M_x, .)``: ``M_x`` is the torque about the ``+y`` axis, ``M_y`` minus the torque
about the ``+x`` axis. Using the plane-wise sign keeps ``M_R = M_b + F_b c`` identical in both
planes and lets a planar model use either pair unchanged.

Noise defaults. The thesis gives no sensor noise. The JR3 model code ``I25`` denotes a 25 lbf
lateral force rating (about 111 N) with 25 lbf in (about 2.8 N m) moment rating; taking a raw,
per-sample white-noise standard deviation of about 0.5 % of those ratings gives the defaults
:data:`DEFAULT_NOISE_FORCE_N` = 0.55 N and :data:`DEFAULT_NOISE_MOMENT_NM` = 0.014 N m (ratings not
stated in the thesis: an assumption from the vendor's model code). At 1 kHz the 30 Hz filter
passes about 6 % of the white-noise power (noise bandwidth about 31 Hz of the 500 Hz Nyquist
band), so the filtered reading's noise is about a quarter of the raw one (0.14 N, 0.0035 N m).

Guide sensor (Section 2.2). Two lateral force channels ``(F_x, F_y)``, the force the guide exerts
on the needle with the load sign of the conventions (the thesis's ``F_l = -2.5 N`` pushes toward
``-y``); same noise model, optional filter.

Filter. ``scipy.signal.butter(order, cutoff_hz, fs=sample_rate_hz, output="sos")`` (bilinear
transform with pre-warping, so the digital response is exactly -3 dB at the cut-off) realised as
a cascade of second-order sections in transposed direct form II, the form ``scipy.signal.sosfilt``
uses; per section with input ``x`` and state ``(z0, z1)``::

    y  = b0 x + z0
    z0 = b1 x - a1 y + z1
    z1 = b2 x - a2 y

The per-sample path evaluates this recursion on Python floats (about 1 us for one channel and
4 us for four per call, 7 to 25 times faster than one ``sosfilt`` call per sample; see
``benchmarks/bench_sensors.py``); the block path calls ``sosfilt`` with the carried state and gives
the same numbers as the per-sample path (same operations in the same order). A sensor filters its
true inputs and its noise apart and adds them (``H(true + noise) = H(true) + H(noise)``, the filter
being linear and starting at rest; the same reading to rounding): the noise as blocks of
:data:`_NOISE_BLOCK` samples, and a true input that stays exactly zero (the template's chuck) with
no arithmetic at all.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from needlesim import validation
from needlesim.conventions import MM
from needlesim.models.quasistatic import CLAMP_OFFSET_MM

DEFAULT_NOISE_FORCE_N = 0.55
"""Raw per-sample force noise (std), about 0.5 % of the JR3 50M31A3-I25's ~111 N rating."""

DEFAULT_NOISE_MOMENT_NM = 0.014
"""Raw per-sample moment noise (std), about 0.5 % of the JR3 50M31A3-I25's ~2.8 N m rating."""

THESIS_FILTER = "thesis"
"""``filter`` value selecting the Section 2.1 filter: 4th-order Butterworth, 30 Hz, at 1 kHz."""

_SCALAR_TYPES = (float, int, np.floating, np.integer)

_NOISE_BLOCK = 256
"""Noise samples a sensor draws from its generator at a time."""


def _integer(name: str, value, minimum: int) -> int:
    """``value`` as an ``int`` if it is an integer ``>= minimum``; ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _finite_floats(name: str, values) -> list[float]:
    """``values`` (a flat sequence of numbers) as Python floats; ValueError naming ``name``."""
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a flat sequence of real numbers, got {values!r}") from None
    for v in out:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {out}")
    return out


class StreamingButterworth:
    """Causal Butterworth low-pass filter that keeps its state between calls.

    ``order``: filter order (positive integer; the thesis uses 4). ``cutoff_hz``: -3 dB frequency
    in Hz, below the Nyquist frequency ``sample_rate_hz / 2``. ``sample_rate_hz``: Hz.
    ``channels``: number of independent signals filtered in parallel with the same coefficients.
    The filter starts at rest (zero state); see :meth:`reset`.
    """

    def __init__(self, order=4, cutoff_hz=30.0, sample_rate_hz=1000.0, channels=1):
        fs = float(validation.positive("sample_rate_hz", sample_rate_hz))
        fc = float(validation.positive("cutoff_hz", cutoff_hz))
        if not fc < 0.5 * fs:
            raise ValueError(
                f"cutoff_hz must be < sample_rate_hz / 2 = {0.5 * fs!r} Hz, got {fc!r}")
        self.order = _integer("order", order, 1)
        self.cutoff_hz = fc
        self.sample_rate_hz = fs
        self.channels = _integer("channels", channels, 1)
        self._sos = signal.butter(self.order, fc, fs=fs, output="sos")
        self._coefficients = tuple(
            (float(b0), float(b1), float(b2), float(a1), float(a2))
            for b0, b1, b2, _, a1, a2 in self._sos
        )
        self._zi_unit = signal.sosfilt_zi(self._sos)  # steady state for a unit constant input
        self.reset()

    @property
    def sos(self) -> np.ndarray:
        """Second-order sections ``(n_sections, 6)``, rows ``[b0, b1, b2, 1, a1, a2]`` (a copy)."""
        return self._sos.copy()

    @property
    def state(self) -> np.ndarray:
        """Current state ``(n_sections, 2, channels)``: the ``sosfilt`` ``zi`` layout (a copy)."""
        return np.array(self._state, dtype=float).transpose(1, 2, 0)

    def reset(self, initial_value=None) -> None:
        """Restart the filter.

        ``initial_value=None``: zero state (the filter has seen only zeros). A scalar or one value
        per channel: the steady state for that constant input (``scipy.signal.sosfilt_zi``), so a
        constant input equal to it passes without a start-up transient. Same unit as the signal.
        """
        if initial_value is None:
            level = np.zeros(self.channels)
        else:
            level = validation.finite("initial_value", initial_value)
            if level.shape not in ((), (self.channels,)):
                raise ValueError(
                    f"initial_value must be a scalar or have shape ({self.channels},), "
                    f"got shape {level.shape}")
            level = np.broadcast_to(level, (self.channels,))
        self._state = [
            [[float(z0 * v), float(z1 * v)] for z0, z1 in self._zi_unit] for v in level
        ]
        self._at_rest = not level.any()

    @property
    def at_rest(self) -> bool:
        """Whether the state is exactly zero because the filter has seen only zeros since a reset
        to rest (then a zero input gives a zero output and leaves it at rest, with no arithmetic)."""
        return self._at_rest

    def update(self, sample):
        """Filter one sample of every channel and return the filtered sample.

        ``sample``: a scalar (only when ``channels == 1``; a float comes back) or a sequence of
        ``channels`` values (an array of shape ``(channels,)`` comes back).
        """
        if isinstance(sample, _SCALAR_TYPES) or np.ndim(sample) == 0:
            if self.channels != 1:
                raise ValueError(f"sample must have shape ({self.channels},), got a scalar")
            return self._step(_finite_floats("sample", (sample,)))[0]
        if (isinstance(sample, np.ndarray) and sample.ndim != 1) or len(sample) != self.channels:
            raise ValueError(
                f"sample must have shape ({self.channels},), got shape {np.shape(sample)}")
        return np.array(self._step(_finite_floats("sample", sample)))

    def _step(self, values: list[float]) -> list[float]:
        """The per-sample recursion on already checked floats, one per channel."""
        if self._at_rest:
            if not any(values):
                return [0.0] * len(values)
            self._at_rest = False
        coefficients = self._coefficients
        out = []
        for x, sections in zip(values, self._state):
            for z, (b0, b1, b2, a1, a2) in zip(sections, coefficients):
                y = b0 * x + z[0]
                z[0] = b1 * x - a1 * y + z[1]
                z[1] = b2 * x - a2 * y
                x = y
            out.append(x)
        return out

    def process(self, block):
        """Filter a block of consecutive samples; the same result as :meth:`update` on each row.

        ``block``: shape ``(n,)`` when ``channels == 1``, or ``(n, channels)``. Returns an array of
        the same shape; the state carries over to the next call.
        """
        x = validation.finite("block", block)
        if x.ndim == 1 and self.channels == 1:
            zi = self.state[:, :, 0]
        elif x.ndim == 2 and x.shape[1] == self.channels:
            zi = self.state
        else:
            expected = "(n,) or (n, 1)" if self.channels == 1 else f"(n, {self.channels})"
            raise ValueError(f"block must have shape {expected}, got shape {x.shape}")
        if self._at_rest:
            if not x.any():
                return np.zeros(x.shape)
            self._at_rest = False
        y, zf = signal.sosfilt(self._sos, x, axis=0, zi=zi)
        if zf.ndim == 2:
            zf = zf[:, :, None]
        self._state = zf.transpose(2, 0, 1).tolist()
        return y


class _NoisySensor:
    """Shared core: seeded white Gaussian noise of per-channel std, then an optional filter.

    The filter is linear and starts at rest, so the reading ``H(true + noise)`` is computed as
    ``H(true) + H(noise)`` (superposition; the same numbers to rounding): the noise is drawn
    :data:`_NOISE_BLOCK` samples at a time and filtered as a block by a twin of the filter, and
    ``filter`` filters the true inputs alone. On a bench whose true load stays exactly zero (the
    template's chuck) the filter stays at rest and a sample costs no filter arithmetic."""

    def __init__(self, noise_std, filter, seed, default_filter_channels):
        if isinstance(filter, str) and filter == THESIS_FILTER:
            filter = StreamingButterworth(channels=default_filter_channels)
        elif filter is not None:
            if not isinstance(filter, StreamingButterworth):
                raise ValueError(
                    f"filter must be None, {THESIS_FILTER!r} or a StreamingButterworth, "
                    f"got {filter!r}")
            if filter.channels != len(noise_std):
                raise ValueError(
                    f"filter must have channels={len(noise_std)}, got channels={filter.channels}")
        self.filter = filter
        self._noise_filter = None if filter is None else StreamingButterworth(
            filter.order, filter.cutoff_hz, filter.sample_rate_hz, filter.channels)
        self._noise_std = np.array([float(sd) for sd in noise_std])
        self._seed_sequence = self._seed_sequence_for(seed)
        self.reset()

    @staticmethod
    def _seed_sequence_for(seed) -> np.random.SeedSequence:
        return np.random.SeedSequence(None if seed is None else _integer("seed", seed, 0))

    def reset(self, seed=None) -> None:
        """Restart the noise stream and put the filter at rest (zero load, as after taring).

        ``seed=None`` replays the stream of the current seed (the constructor's, or the last one
        given here; with no seed ever given, the entropy drawn at construction); an integer
        ``>= 0`` starts the stream of that seed.
        """
        if seed is not None:
            self._seed_sequence = self._seed_sequence_for(seed)
        self._rng = np.random.default_rng(self._seed_sequence)
        # drawn noise samples (times the std) not used yet, next last: (noise, filtered noise) rows
        self._pending: list[tuple[list[float], list[float]]] = []
        if self.filter is not None:
            self.filter.reset()
            self._noise_filter.reset()
        self._last = None  # (true, noise) of the last reading

    @property
    def raw(self):
        """The last noisy reading before the filter (a list of floats, or an ``(n, channels)``
        array after a block; None before the first reading or after :meth:`reset`)."""
        if self._last is None:
            return None
        true, noise = self._last
        return true + noise if isinstance(true, np.ndarray) else [t + n for t, n in zip(true, noise)]

    def _draw(self, n: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The next ``n`` noise samples ``(n, channels)`` and the noise filter's response to them
        (None without a filter)."""
        noise = self._rng.standard_normal((n, self._noise_std.size)) * self._noise_std
        return noise, None if self._noise_filter is None else self._noise_filter.process(noise)

    def sense_sample(self, true: list[float]) -> list[float]:
        """One sample (checked floats, one per channel): add noise, filter (class docstring).

        The noise is drawn :data:`_NOISE_BLOCK` samples at a time (one generator call instead of
        one per sample): numpy's generator gives the same stream either way."""
        if not self._pending:
            noise, filtered = self._draw(_NOISE_BLOCK)
            rows = noise.tolist()
            self._pending = list(zip(rows, rows if filtered is None else filtered.tolist()))
            self._pending.reverse()
        noise, filtered_noise = self._pending.pop()
        self._last = (true, noise)
        if self.filter is None:
            return [t + n for t, n in zip(true, noise)]
        if self.filter.at_rest and not any(true):
            return filtered_noise  # H(0) = 0 from rest
        return [a + b for a, b in zip(self.filter._step(true), filtered_noise)]

    def sense_block(self, true: np.ndarray) -> np.ndarray:
        """``(n, channels)`` samples in a row: the numbers of ``n`` :meth:`sense_sample` calls."""
        n = true.shape[0]
        drawn = self._pending[::-1][:n]
        del self._pending[max(len(self._pending) - n, 0):]
        noise, filtered = np.empty(true.shape), np.empty(true.shape)
        if drawn:
            noise[:len(drawn)] = [row for row, _ in drawn]
            filtered[:len(drawn)] = [row for _, row in drawn]
        if n > len(drawn):
            new_noise, new_filtered = self._draw(n - len(drawn))
            noise[len(drawn):] = new_noise
            filtered[len(drawn):] = new_noise if new_filtered is None else new_filtered
        self._last = (true.copy(), noise)
        if self.filter is None:
            return true + noise
        return self.filter.process(true) + filtered


def _is_pair(value) -> bool:
    """True for one lateral sample: a length-2 flat list, tuple or array."""
    if isinstance(value, np.ndarray):
        return value.shape == (2,)
    return (isinstance(value, (list, tuple)) and len(value) == 2
            and isinstance(value[0], _SCALAR_TYPES))


def _lateral_block(name: str, value) -> np.ndarray:
    """``value`` as an ``(n, 2)`` float array of consecutive ``(x, y)`` samples."""
    array = validation.finite(name, value)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(
            f"{name} must have shape (2,) or (n, 2) for the (x, y) axes, got shape {array.shape}")
    return array


class ForceTorqueSensor:
    """The base force/torque sensor of Section 2.1 (lateral channels), as the real one reports.

    ``noise_force_N`` / ``noise_moment_Nm``: raw per-sample noise std of the force (N) and moment
    (N m) channels (>= 0; defaults in the module docstring). ``offset_mm``: sensor centre to clamp
    tip, ``c`` (mm, Section 3.2.1). ``filter``: ``"thesis"`` (a fresh 4-channel 4th-order 30 Hz
    Butterworth at 1 kHz, Section 2.1), ``None`` (no filter) or a 4-channel
    :class:`StreamingButterworth` (channel order ``F_x, F_y, M_x, M_y``). ``seed``: noise seed
    (non-negative integer) or ``None``. One :meth:`measure` call per sample period of the filter.
    """

    def __init__(self, noise_force_N=DEFAULT_NOISE_FORCE_N, noise_moment_Nm=DEFAULT_NOISE_MOMENT_NM,
                 offset_mm=CLAMP_OFFSET_MM, filter=THESIS_FILTER, seed=None):
        force_std = float(validation.nonnegative("noise_force_N", noise_force_N))
        moment_std = float(validation.nonnegative("noise_moment_Nm", noise_moment_Nm))
        self.offset_mm = float(validation.nonnegative("offset_mm", offset_mm))
        self._offset_m = self.offset_mm * MM
        self._core = _NoisySensor((force_std, force_std, moment_std, moment_std), filter, seed, 4)

    @property
    def filter(self) -> StreamingButterworth | None:
        """The filter in use (``None``: unfiltered); its state is that of the true inputs (the
        noise goes through a twin of it, module docstring)."""
        return self._core.filter

    def reset(self, seed=None) -> None:
        """Restart noise and filter; ``seed`` as in the constructor (``None``: replay the last)."""
        self._core.reset(seed)

    def measure(self, force_N, moment_Nm):
        """Return the filtered reading ``(F, M_R)`` for the true clamp resultants ``(F_b, M_b)``.

        ``force_N``: ``F_b = (F_x, F_y)`` in N; ``moment_Nm``: ``M_b = (M_x, M_y)`` about the clamp
        in N m (plane-wise signs, module docstring). Shape ``(2,)`` for one sample or ``(n, 2)``
        for ``n`` consecutive samples. Returns the force (N) and the moment about the sensor
        centre (N m), each of the input's shape; apply ``M_b = M_R - F c`` to recover clamp
        moments.
        """
        c = self._offset_m
        single = _is_pair(force_N)
        if single != _is_pair(moment_Nm):
            raise ValueError(f"moment_Nm must have the shape of force_N {np.shape(force_N)}, "
                             f"got {np.shape(moment_Nm)}")
        if single:
            out = self.measure_sample(*_finite_floats("force_N", force_N), *_finite_floats("moment_Nm", moment_Nm))
            return np.array(out[:2]), np.array(out[2:])
        F = _lateral_block("force_N", force_N)
        M = _lateral_block("moment_Nm", moment_Nm)
        if F.shape != M.shape:
            raise ValueError(f"moment_Nm must have the shape of force_N {F.shape}, got {M.shape}")
        out = self._core.sense_block(np.concatenate((F, M + F * c), axis=1))
        return out[:, :2], out[:, 2:]

    def measure_sample(self, fx: float, fy: float, mx: float, my: float) -> list[float]:
        """One sample from plain floats, for per-step loops: :meth:`measure` of ``(fx, fy)``,
        ``(mx, my)`` as the list ``[F_x, F_y, M_Rx, M_Ry]`` (N, N m about the sensor centre)."""
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(mx) and math.isfinite(my)):
            raise ValueError(f"force and moment must be finite, got {(fx, fy)}, {(mx, my)}")
        c = self._offset_m
        return self._core.sense_sample([fx, fy, mx + fx * c, my + fy * c])

    @property
    def raw(self):
        """The last noisy reading before the filter, ``(F, M_R)`` shaped as :meth:`measure`
        returned it (``None`` before the first measurement or after :meth:`reset`)."""
        raw = self._core.raw
        if raw is None:
            return None
        raw = np.array(raw)
        return raw[..., :2], raw[..., 2:]


class GuideForceSensor:
    """The force sensor at the actuated needle guide of Section 2.2: lateral force ``(F_x, F_y)``.

    ``noise_N``: raw per-sample noise std (N, >= 0). ``filter``: ``None`` (default; the thesis
    names none), ``"thesis"`` (the 30 Hz Butterworth of Section 2.1 on both axes) or a 2-channel
    :class:`StreamingButterworth`. ``seed``: as for :class:`ForceTorqueSensor`.
    """

    def __init__(self, noise_N=DEFAULT_NOISE_FORCE_N, filter=None, seed=None):
        std = float(validation.nonnegative("noise_N", noise_N))
        self._core = _NoisySensor((std, std), filter, seed, 2)

    @property
    def filter(self) -> StreamingButterworth | None:
        """The filter in use (``None``: unfiltered)."""
        return self._core.filter

    def reset(self, seed=None) -> None:
        """Restart noise and filter; ``seed`` as in the constructor (``None``: replay the last)."""
        self._core.reset(seed)

    def measure(self, force_N) -> np.ndarray:
        """Reading (N) for the true guide force ``force_N`` (N, shape ``(2,)`` or ``(n, 2)``)."""
        if _is_pair(force_N):
            return np.array(self.measure_sample(*_finite_floats("force_N", force_N)))
        return self._core.sense_block(_lateral_block("force_N", force_N))

    def measure_sample(self, fx: float, fy: float) -> list[float]:
        """One sample from plain floats, for per-step loops: :meth:`measure` of ``(fx, fy)`` as the
        list ``[F_x, F_y]`` (N)."""
        if not (math.isfinite(fx) and math.isfinite(fy)):
            raise ValueError(f"force_N must be finite, got {(fx, fy)}")
        return self._core.sense_sample([fx, fy])

    @property
    def raw(self) -> np.ndarray | None:
        """The last noisy reading before the filter (``None`` before the first measurement or
        after :meth:`reset`)."""
        raw = self._core.raw
        return None if raw is None else np.array(raw)
