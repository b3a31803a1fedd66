"""Steering input profiles over insertion depth: the lateral guide force and the bevel sign.

Signs follow :mod:`needlesim.conventions`. Both functions take depths in mm (scalar or array) and
return a float array of the same shape, so a whole insertion's inputs come from one call.

* :func:`lateral_force_profile`: piecewise-constant guide force ``F_l(d)``. Each segment applies its
  force for ``start_mm <= d < end_mm``; overlapping segments add. One segment is the thesis's force
  profile (7.1), ``F_l(d) = F_lc [h(d - d_l1) - h(d - d_l2)]`` with the unit step ``h``.
* :func:`bevel_sign`: +1 before the first 180-degree rotation, flipping at each rotation depth. Thesis
  Section 6.2.1 says the sign change of ``F_t`` must be gradual; with ``ramp_mm > 0`` the sign moves
  linearly from the old to the new value over ``[r, r + ramp_mm]`` after each rotation depth ``r``
  (overlapping ramps superpose, which keeps the sign within [-1, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from needlesim import validation

_SEGMENT_KEYS = ("start_mm", "end_mm", "force_N")


def _segment(index: int, segment) -> tuple[float, float, float]:
    name = f"segments[{index}]"
    if isinstance(segment, Mapping):
        missing = [key for key in _SEGMENT_KEYS if key not in segment]
        if missing:
            raise ValueError(f"{name} must have the keys {list(_SEGMENT_KEYS)}, missing {missing}")
        values = [segment[key] for key in _SEGMENT_KEYS]
    else:
        try:
            values = list(segment)
        except TypeError:
            raise ValueError(f"{name} must be (start_mm, end_mm, force_N) or a mapping, "
                             f"got {segment!r}") from None
        if len(values) != 3:
            raise ValueError(f"{name} must be (start_mm, end_mm, force_N), got {segment!r}")
    start = float(validation.nonnegative(f"{name}.start_mm", values[0]))
    end_value = values[1]
    if end_value is None or (np.ndim(end_value) == 0 and float(end_value) == math.inf):
        end = math.inf
    else:
        end = float(validation.finite(f"{name}.end_mm", end_value))
    if not end > start:
        raise ValueError(f"{name}.end_mm must be > start_mm, got start {start}, end {end}")
    force = float(validation.finite(f"{name}.force_N", values[2]))
    return start, end, force


def lateral_force_profile(depth_mm, segments) -> np.ndarray:
    """Lateral guide force ``F_l`` [N] at each insertion depth.

    ``segments``: a sequence of ``(start_mm, end_mm, force_N)`` tuples or mappings with those keys.
    A segment applies ``force_N`` for ``start_mm <= depth < end_mm``; ``end_mm`` may be ``None`` or
    ``math.inf`` (held to the end of the insertion). Overlapping segments add; no segment gives 0.
    Example, Table 6.1 scenario 2: ``[(20.0, 100.0, -2.5)]``.
    """
    depth = validation.finite("depth_mm", depth_mm)
    force = np.zeros_like(depth)
    for index, segment in enumerate(segments):
        start, end, value = _segment(index, segment)
        force = force + np.where((depth >= start) & (depth < end), value, 0.0)
    return force


def bevel_sign(depth_mm, rotations_mm: Sequence[float] = (), ramp_mm: float = 0.0) -> np.ndarray:
    """Bevel sign at each insertion depth: +1 initially, flipped at each rotation depth.

    ``rotations_mm``: strictly increasing depths [mm] of the 180-degree rotations. With
    ``ramp_mm == 0`` the new sign applies from the rotation depth on (``depth >= r``); with
    ``ramp_mm > 0`` it goes linearly from the old to the new sign over ``r <= depth <= r + ramp_mm``.
    Multiply by the tip force magnitude ``F_t`` to get the signed tip force the models take.
    """
    depth = validation.finite("depth_mm", depth_mm)
    rotations = validation.strictly_increasing("rotations_mm", np.atleast_1d(rotations_mm), check=validation.nonnegative)
    ramp = float(validation.nonnegative("ramp_mm", ramp_mm))
    sign = np.ones_like(depth)
    for index, rotation in enumerate(rotations):
        change = -2.0 if index % 2 == 0 else 2.0
        if ramp > 0:
            progress = np.clip((depth - rotation) / ramp, 0.0, 1.0)
        else:
            progress = (depth >= rotation).astype(float)
        sign = sign + change * progress
    return sign
