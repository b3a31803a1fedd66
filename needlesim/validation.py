"""Argument checks shared by the models.

Every check raises :class:`ValueError` whose message starts with the argument's name and says what
was expected, e.g. ``inserted_mm must be > 0, got -3.0``. The functions return the value as a
float ``numpy`` array (0-d for a scalar), ready for vectorised arithmetic.
"""

from __future__ import annotations

import math

import numpy as np


def _describe(value: np.ndarray) -> str:
    if value.ndim == 0:
        return repr(float(value))
    bad = value.ravel()
    return f"array of shape {value.shape} (first values {bad[:3].tolist()})"


def finite(name: str, value) -> np.ndarray:
    """``value`` as a float array; ValueError unless every entry is finite."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number or array of numbers, got {value!r}") from None
    finite_values = math.isfinite(array) if array.ndim == 0 else np.isfinite(array).all()
    if not finite_values:
        raise ValueError(f"{name} must be finite, got {_describe(array)}")
    return array


def positive(name: str, value) -> np.ndarray:
    """Finite and strictly greater than zero."""
    array = finite(name, value)
    if not (array > 0).all():
        raise ValueError(f"{name} must be > 0, got {_describe(array)}")
    return array


def nonnegative(name: str, value) -> np.ndarray:
    """Finite and greater than or equal to zero."""
    array = finite(name, value)
    if not (array >= 0).all():
        raise ValueError(f"{name} must be >= 0, got {_describe(array)}")
    return array


def at_most(name: str, value, limit, limit_name: str) -> np.ndarray:
    """Finite and not larger than ``limit`` (elementwise); the message names ``limit_name``."""
    array = finite(name, value)
    if not (array <= limit).all():
        raise ValueError(f"{name} must be <= {limit_name}, got {_describe(array)}")
    return array


def one_of(name: str, value, allowed) -> object:
    """``value`` if it is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {sorted(allowed)}, got {value!r}")
    return value


def same_shape(**arrays: np.ndarray) -> tuple[int, ...]:
    """The common broadcast shape; ValueError naming the arguments when they do not broadcast."""
    try:
        return np.broadcast_shapes(*(np.shape(a) for a in arrays.values()))
    except ValueError:
        shapes = ", ".join(f"{k} {np.shape(v)}" for k, v in arrays.items())
        raise ValueError(f"arguments must be scalars or equal-length arrays, got {shapes}") from None


def strictly_increasing(name: str, value, *, min_samples: int = 0, check=finite) -> np.ndarray:
    """A 1-D, strictly increasing array of at least ``min_samples`` values passing ``check``."""
    array = check(name, value)
    if array.ndim != 1 or array.size < min_samples:
        raise ValueError(f"{name} must be a 1-D sequence of at least {min_samples} values, got shape {array.shape}")
    if np.any(np.diff(array) <= 0):
        raise ValueError(f"{name} must be strictly increasing, got {_describe(array)}")
    return array


def curve(x_name: str, x, y_name: str, y, *, min_samples: int = 1, increasing: bool = False,
          x_check=finite) -> tuple[np.ndarray, np.ndarray]:
    """A sampled curve ``y(x)``: both 1-D of equal length (at least ``min_samples``), finite,
    ``x`` also passing ``x_check`` and, with ``increasing``, strictly increasing."""
    x = x_check(x_name, x)
    y = finite(y_name, y)
    if x.ndim != 1 or x.size < min_samples:
        raise ValueError(f"{x_name} must be a 1-D array of at least {min_samples} samples, got shape {x.shape}")
    if y.shape != x.shape:
        raise ValueError(f"{y_name} must have the shape of {x_name} {x.shape}, got {y.shape}")
    if increasing:
        strictly_increasing(x_name, x)
    return x, y
