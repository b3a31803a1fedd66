"""Obstacles: signed distances and the needle's clearance, in template coordinates (mm).

A scenario's ``[[obstacles]]`` (:class:`needlesim.scenario.Obstacle`) are finite cylinders and
axis-aligned boxes given in the template coordinates of :mod:`needlesim.conventions`: points
``(x, y, depth)`` [mm], ``depth`` below the tissue surface. They are measurement objects: the
needle passes through them unhindered (in the MuJoCo scene they are geoms that collide with
nothing), and the run reports how close it came.

Clearance. For a needle of radius ``r`` whose centreline is the polyline ``p``, and an obstacle
``O`` with the safety margin ``clearance_mm``::

    clearance = min over the polyline of sdf_O(p) - r - clearance_mm

with ``sdf_O`` the signed distance to ``O`` (positive outside: the distance to the solid; negative
inside: minus the distance to its surface). While the needle stays outside, ``sdf - r`` is the gap
between the needle's surface and the obstacle's; once they overlap it is minus how deep the
centreline went in, minus ``r``. ``clearance > 0``: outside the safety margin; ``< 0``: inside it,
or colliding when below ``-clearance_mm``. The metric ``min_obstacle_clearance_mm`` of a run is the
minimum over time and obstacles (:class:`ClearanceTracker`).

Exactness. The signed distance to a convex solid is a convex, 1-Lipschitz function, so along each
straight segment of the polyline it has one minimum, bracketed by nested grids to 1e-6 mm (a
grid's smallest sample has the minimum between its neighbours); a segment of length ``L`` whose
ends are at ``f0`` and ``f1`` cannot come closer than ``(f0 + f1 - L) / 2``, so only the segments
that could beat the best value so far are searched.
"""

from __future__ import annotations

import math

import numpy as np


class Cylinder:
    """A finite solid cylinder: centre ``c`` [mm], unit axis ``a``, radius ``R``, half-length ``H``."""

    def __init__(self, center_mm, axis, radius_mm: float, length_mm: float):
        self.center = np.asarray(center_mm, dtype=float)
        axis = np.asarray(axis, dtype=float)
        axis = axis / np.max(np.abs(axis))  # scaled first, so that huge components do not overflow
        self.axis = axis / np.linalg.norm(axis)
        self.radius = float(radius_mm)
        self.half_length = 0.5 * float(length_mm)

    def sdf(self, points_mm) -> np.ndarray:
        """Signed distance [mm] of each point (shape (..., 3)) to the cylinder."""
        rel = np.asarray(points_mm, dtype=float) - self.center
        along = rel @ self.axis
        radial = np.linalg.norm(rel - along[..., None] * self.axis, axis=-1) - self.radius
        axial = np.abs(along) - self.half_length
        return np.minimum(np.maximum(radial, axial), 0.0) + np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0))


class Box:
    """An axis-aligned solid box: centre [mm] and half-sizes [mm] along x, y and depth."""

    def __init__(self, center_mm, half_size_mm):
        self.center = np.asarray(center_mm, dtype=float)
        self.half_size = np.asarray(half_size_mm, dtype=float)

    def sdf(self, points_mm) -> np.ndarray:
        """Signed distance [mm] of each point (shape (..., 3)) to the box."""
        q = np.abs(np.asarray(points_mm, dtype=float) - self.center) - self.half_size
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(np.max(q, axis=-1), 0.0)


def solid(obstacle) -> Cylinder | Box:
    """The solid of a scenario's :class:`~needlesim.scenario.Obstacle`."""
    if obstacle.kind == "cylinder":
        return Cylinder(obstacle.center_mm, obstacle.axis, obstacle.radius_mm, obstacle.length_mm)
    return Box(obstacle.center_mm, obstacle.half_size_mm)


def polyline_distance_mm(shape: Cylinder | Box, points_mm, below_mm: float = math.inf) -> float:
    """The minimum signed distance [mm] from the polyline ``points_mm`` (shape (n, 3), n >= 1) to
    ``shape``, exact to 1e-6 mm (module docstring); segments that cannot come below ``below_mm``
    are not searched (a result above ``below_mm`` is then only an upper bound)."""
    points = np.asarray(points_mm, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 1:
        raise ValueError(f"points_mm must have shape (n, 3) with n >= 1, got {points.shape}")
    ends = shape.sdf(points)
    best = float(ends.min())
    if points.shape[0] == 1:
        return best
    a, b = points[:-1], points[1:]
    bound = 0.5 * (ends[:-1] + ends[1:] - np.linalg.norm(b - a, axis=1))
    search = np.flatnonzero(bound < min(best, below_mm))
    if search.size:
        best = min(best, float(_segments_minimum(shape, a[search], b[search]).min()))
    return best


_GRID = np.linspace(0.0, 1.0, 33)
_ROUNDS = 7
"""The nested grids of :func:`_segments_minimum`: 33 samples per round, each round narrowing the
bracket 16 times, so 7 rounds leave ``16**-7 = 4e-9`` of the segment (2e-8 mm of a 5 mm segment)."""


def _segments_minimum(shape, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimum of the convex ``shape.sdf`` along each segment ``a[i]`` to ``b[i]`` (shape
    (m, 3)): sampled on a grid, the minimum lies between the neighbours of the smallest sample, where
    the next, finer grid is laid (all segments at once)."""
    rows = np.arange(a.shape[0])
    lo, hi = np.zeros(a.shape[0]), np.ones(a.shape[0])
    direction = b - a
    for _ in range(_ROUNDS):
        t = lo[:, None] + (hi - lo)[:, None] * _GRID
        values = shape.sdf(a[:, None, :] + t[..., None] * direction[:, None, :])
        k = values.argmin(axis=1)
        lo, hi = t[rows, np.maximum(k - 1, 0)], t[rows, np.minimum(k + 1, _GRID.size - 1)]
    return values[rows, k]


class ClearanceTracker:
    """The minimum clearance of a needle to each obstacle over a run (module docstring).

    ``obstacles``: the scenario's; ``needle_radius_mm``: the needle's outer radius. Call
    :meth:`update` with the needle's centreline in template coordinates at every instant of the
    run; :attr:`clearance_mm` holds the minimum so far per obstacle name.
    """

    def __init__(self, obstacles, needle_radius_mm: float):
        self._solids = [(o.name, solid(o), float(o.clearance_mm)) for o in obstacles]
        self._radius = float(needle_radius_mm)
        self._distance = {name: math.inf for name, _, _ in self._solids}

    def update(self, points_mm) -> None:
        """Take the needle's centreline now, ``points_mm`` (shape (n, 3), template coordinates)."""
        for name, shape, _ in self._solids:
            self._distance[name] = min(self._distance[name],
                                       polyline_distance_mm(shape, points_mm, self._distance[name]))

    @property
    def clearance_mm(self) -> dict[str, float]:
        """Per obstacle name, the minimum so far of the needle-to-obstacle surface distance minus
        its ``clearance_mm`` [mm] (negative: inside the margin or colliding)."""
        return {name: self._distance[name] - self._radius - margin for name, _, margin in self._solids}
