"""Kinematic bicycle model of the needle tip path and the optimal rotation depth (thesis Chapter 4).

Model (eq. 4.1)
---------------
The needle tip is the centre of the bicycle's back wheel. With ``s`` the insertion (arc) length
(``ds = v dt`` at constant insertion speed ``v``)::

    dz/ds = cos(theta),   dy/ds = sin(theta),   dtheta/ds = tan(phi) / l = kappa

``z`` is the depth (see :mod:`needlesim.conventions`; here the horizontal position of the back
wheel measured from the tissue entry), ``y`` the lateral tip offset (positive toward the side the
bevel pushes the tip before any rotation), ``theta`` the heading, ``l`` the wheel distance and
``phi`` the front-wheel steering angle; ``phi`` is constant between rotations (``omega = 0``).
The path starts at ``z = 0, y = 0`` with heading ``theta_0``.

A 180-degree axial rotation at depth ``d_r`` flips the sign of ``phi`` (so of ``kappa``); with
``reset_heading=True`` the heading is set to 0 there as well (Sections 4.1.1 and 4.1.3, where the
thesis reports that the reset predicted the rotated insertions best).

Closed form
-----------
Between rotations ``kappa`` is constant, so the path is a circular arc (a straight line for
``kappa = 0``). Integrating from the segment start ``(z_a, y_a, theta_a)`` and eliminating ``s``::

    sin(theta) = sin(theta_a) + kappa (z - z_a)
    y - y_a    = (cos(theta_a) - cos(theta)) / kappa
               = (z - z_a) (sin(theta_a) + sin(theta)) / (cos(theta_a) + cos(theta))

The last form follows from ``cos^2 a - cos^2 b = sin^2 b - sin^2 a`` and has no ``0/0`` at
``kappa = 0`` (it becomes ``(z - z_a) tan(theta_a)``). ``z`` is monotone in ``s`` only while
``|theta| < 90`` degrees; a depth that needs ``|sin(theta)| >= 1`` is never reached, and the
public functions raise ``ValueError`` for it.

Parameter fitting (Section 4.1.2)
---------------------------------
The thesis fits ``l``, ``phi`` and ``theta_0`` to the tip trajectory of an unrotated insertion
(MATLAB ``lsqcurvefit``) after Savitzky-Golay smoothing. On the back wheel's path ``l`` and
``phi`` enter only through ``kappa = tan(phi) / l``: the three-parameter problem is rank deficient
and the split of ``kappa`` into ``l`` and ``phi`` is set by the solver's start point, not by the
data. This fits the large standard deviation of ``l`` and the small one of ``phi`` in Table 4.1.
:func:`fit_bicycle` therefore fits the identifiable pair ``(kappa, theta_0)`` and holds one of
``phi`` (default 0.03 rad, the Table 4.1 mean in both tissues) or ``l`` to split ``kappa``.

Optimal rotation depth (Algorithm 4.1, Section 4.1.3)
-----------------------------------------------------
Candidate rotation depths ``0, g, 2g, ...`` up to the target depth (``g = 2 mm`` in the thesis);
for each one the tip offset at the target depth after one rotation there; the candidate with the
smallest distance to the target offset wins (the shallowest one on a tie, as MATLAB's ``min``).

Deviations from the printed thesis: none in eq. 4.1. Algorithm 4.1 evaluates the candidate at
"ABSMIN(u_t,f)", i.e. a target at offset 0; ``target_offset_mm`` generalises this.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_filter

from needlesim import validation
from needlesim.conventions import MM

DEFAULT_PHI_RAD = 0.03
"""Steering angle held by :func:`fit_bicycle` unless told otherwise: the Table 4.1 mean of both tissues."""

SAVGOL_ORDER = 2
"""Polynomial order of the Savitzky-Golay smoothing before the fit (as in the thesis)."""

_MAX_CANDIDATES = 1_000_000
_SPACING_RTOL = 0.01
_HALF_PI = 0.5 * np.pi


# ----------------------------------------------------------------------------------------------
# closed-form trajectory (SI inside)
# ----------------------------------------------------------------------------------------------
def _advance(z_a, y_a, theta_a, kappa, z):
    """Offset and heading at depth ``z`` on the arc that starts at ``(z_a, y_a, theta_a)``.

    NaN where the heading reaches +-90 degrees before ``z`` (depth never reached).
    """
    sin_a, cos_a = np.sin(theta_a), np.cos(theta_a)
    dz = z - z_a
    sin_z = sin_a + kappa * dz
    reachable = np.abs(sin_z) < 1.0
    sin_z = np.where(reachable, sin_z, np.nan)
    cos_z = np.sqrt(1.0 - sin_z**2)
    y = y_a + dz * (sin_a + sin_z) / (cos_a + cos_z)
    return y, np.arcsin(sin_z)


def _offsets_m(depth_m, kappa, theta0, rotations_m, reset_heading):
    """Lateral tip offsets [m] for a batch of rotation schedules.

    ``depth_m``: (N,) depths; ``rotations_m``: (B, m) sorted rotation depths per schedule.
    Returns offsets (B, N), NaN where a depth is not reached, and (B, m) reachability of the
    rotation depths themselves.
    """
    n_batch, n_rot = rotations_m.shape
    z_start = np.zeros((n_batch, n_rot + 1))
    y_start = np.zeros((n_batch, n_rot + 1))
    theta_start = np.full((n_batch, n_rot + 1), float(theta0))
    kappa_start = kappa * (-1.0) ** np.arange(n_rot + 1)
    for j in range(n_rot):
        r = rotations_m[:, j]
        y_r, theta_r = _advance(z_start[:, j], y_start[:, j], theta_start[:, j], kappa_start[j], r)
        z_start[:, j + 1] = r
        y_start[:, j + 1] = y_r
        theta_start[:, j + 1] = np.where(np.isnan(theta_r), np.nan, 0.0) if reset_heading else theta_r
    rotation_reached = ~np.isnan(y_start[:, 1:])

    segment = (rotations_m[:, None, :] <= depth_m[None, :, None]).sum(axis=-1)  # (B, N)
    z_a, y_a, theta_a = (np.take_along_axis(a, segment, axis=1) for a in (z_start, y_start, theta_start))
    offsets, _ = _advance(z_a, y_a, theta_a, kappa_start[segment], depth_m)
    return offsets, rotation_reached


# ----------------------------------------------------------------------------------------------
# argument checks
# ----------------------------------------------------------------------------------------------
def _check_angle(name, value):
    angle = validation.finite(name, value)
    if angle.ndim != 0 or not abs(float(angle)) < _HALF_PI:
        raise ValueError(f"{name} must be a scalar with |{name}| < pi/2, got {value!r}")
    return float(angle)


def _check_bicycle(l_mm, phi_rad, theta0_rad, reset_heading):
    l_mm = validation.positive("l_mm", l_mm)
    if l_mm.ndim != 0:
        raise ValueError(f"l_mm must be a scalar, got shape {l_mm.shape}")
    phi = _check_angle("phi_rad", phi_rad)
    theta0 = _check_angle("theta0_rad", theta0_rad)
    validation.one_of("reset_heading", reset_heading, (True, False))
    return np.tan(phi) / (float(l_mm) * MM), theta0


def _check_rotations(rotations_mm):
    rotations = validation.strictly_increasing("rotations_mm", np.atleast_1d(rotations_mm), check=validation.nonnegative)
    return rotations * MM


# ----------------------------------------------------------------------------------------------
# public API
# ----------------------------------------------------------------------------------------------
def tip_trajectory(depth_mm, l_mm, phi_rad, theta0_rad, rotations_mm=(), reset_heading=True):
    """Lateral tip offset [mm] of the kinematic bicycle model (eq. 4.1) at the given depths.

    Parameters
    ----------
    depth_mm : float or array
        Depths [mm] (>= 0, any shape, any order) at which to evaluate the tip; see
        :mod:`needlesim.conventions`. The path starts at depth 0 with offset 0.
    l_mm : float
        Bicycle wheel distance ``l`` [mm] (> 0).
    phi_rad : float
        Front-wheel steering angle ``phi`` [rad], ``|phi| < pi/2``; positive bends toward ``+y``.
    theta0_rad : float
        Heading at depth 0 [rad], ``|theta0| < pi/2``.
    rotations_mm : sequence of float
        Depths [mm] of 180-degree axial rotations, strictly increasing, >= 0. Each flips ``phi``.
    reset_heading : bool
        Set the heading to 0 at each rotation depth (thesis Sections 4.1.1/4.1.3).

    Returns
    -------
    float or ndarray
        Offsets ``y`` [mm], the shape of ``depth_mm`` (a float for a scalar depth).

    Raises
    ------
    ValueError
        For invalid arguments (the message starts with the argument's name), or when the heading
        reaches 90 degrees before a requested depth or rotation depth (the depth along the path is
        no longer monotone there, so the depth is never reached).
    """
    depth = validation.nonnegative("depth_mm", depth_mm)
    kappa, theta0 = _check_bicycle(l_mm, phi_rad, theta0_rad, reset_heading)
    rotations = _check_rotations(rotations_mm)
    offsets, rotation_reached = _offsets_m(
        (depth * MM).ravel(), kappa, theta0, rotations[None, :], reset_heading
    )
    if not rotation_reached.all():
        first = rotations[~rotation_reached[0]][0] / MM
        raise ValueError(
            f"rotations_mm: the heading reaches 90 degrees before the rotation depth {first:g} mm, "
            "so the bicycle never gets there (curvature too large for this depth)"
        )
    if np.isnan(offsets).any():
        first = depth.ravel()[np.isnan(offsets[0])].min()
        raise ValueError(
            f"depth_mm: the heading reaches 90 degrees before depth {first:g} mm, so the bicycle "
            "never gets there (curvature too large for this depth)"
        )
    offsets_mm = offsets[0].reshape(depth.shape) / MM
    return float(offsets_mm) if offsets_mm.ndim == 0 else offsets_mm


def optimal_rotation_depth(
    l_mm, phi_rad, theta0_rad, target_depth_mm, target_offset_mm=0.0, grid_mm=2.0, reset_heading=True
):
    """Rotation depth [mm] that brings the tip closest to the target (Algorithm 4.1).

    Candidates are ``0, grid_mm, 2 grid_mm, ...`` up to ``target_depth_mm`` (inclusive when it is
    a multiple). For each, :func:`tip_trajectory` with one 180-degree rotation at the candidate
    depth gives the tip offset at ``target_depth_mm``; the candidate with the smallest
    ``|offset - target_offset_mm|`` is returned (the shallowest on a tie). Candidates whose path
    never reaches the target depth (heading reaches 90 degrees) are skipped.

    Parameters
    ----------
    l_mm, phi_rad, theta0_rad, reset_heading
        Bicycle parameters, as in :func:`tip_trajectory`.
    target_depth_mm : float
        Final insertion depth [mm] at which the target lies (> 0).
    target_offset_mm : float
        Lateral target position [mm] at that depth (0: on the insertion axis, as in the thesis).
    grid_mm : float
        Candidate spacing [mm] (> 0; 2 mm in the thesis).

    Returns
    -------
    float
        The chosen rotation depth [mm], a multiple of ``grid_mm``.

    Raises
    ------
    ValueError
        For invalid arguments (named in the message), or when no candidate reaches the target depth.
    """
    kappa, theta0 = _check_bicycle(l_mm, phi_rad, theta0_rad, reset_heading)
    target_depth = validation.positive("target_depth_mm", target_depth_mm)
    target_offset = validation.finite("target_offset_mm", target_offset_mm)
    grid = validation.positive("grid_mm", grid_mm)
    scalars = {"target_depth_mm": target_depth, "target_offset_mm": target_offset, "grid_mm": grid}
    for name, value in scalars.items():
        if value.ndim != 0:
            raise ValueError(f"{name} must be a scalar, got shape {value.shape}")
    n_steps = int(np.floor(float(target_depth) / float(grid) * (1.0 + 1e-12)))
    if n_steps + 1 > _MAX_CANDIDATES:
        raise ValueError(
            f"grid_mm gives {n_steps + 1} candidates (more than {_MAX_CANDIDATES}); use a coarser grid"
        )
    candidates_mm = float(grid) * np.arange(n_steps + 1)
    offsets, _ = _offsets_m(
        np.array([float(target_depth) * MM]), kappa, theta0, candidates_mm[:, None] * MM, reset_heading
    )
    miss = np.abs(offsets[:, 0] / MM - float(target_offset))
    if np.isnan(miss).all():
        raise ValueError(
            "target_depth_mm: no candidate rotation depth reaches it (the heading reaches 90 degrees)"
        )
    return float(candidates_mm[np.nanargmin(miss)])


@dataclass(frozen=True)
class BicycleFit:
    """Result of :func:`fit_bicycle`.

    ``kappa_per_mm`` and ``theta0_rad`` are what the data determine. ``l_mm`` and ``phi_rad`` are
    one split of ``kappa = tan(phi) / l`` (the held one is the value passed in, its sign following
    ``kappa``); any other split gives the same path. ``radius_mm = 1 / |kappa|`` (inf for a
    straight path, where ``l_mm`` is inf too when ``phi`` is held). ``rms_mm`` and ``max_abs_mm``
    compare the fitted path with the *unsmoothed* samples. ``fitted_tip_mm`` is what the fit saw
    (the smoothed samples, or a copy of the raw ones), ``window_samples`` the smoothing window
    (0 without smoothing).
    """

    l_mm: float
    phi_rad: float
    theta0_rad: float
    kappa_per_mm: float
    radius_mm: float
    rms_mm: float
    max_abs_mm: float
    fitted_tip_mm: np.ndarray
    window_samples: int


def _window_samples(depth_mm, window_mm, window_samples):
    spacing = np.diff(depth_mm)
    median = float(np.median(spacing))
    if np.max(np.abs(spacing - median)) > _SPACING_RTOL * median:
        raise ValueError(
            "depth_mm must be evenly spaced (within 1%) for smoothing; resample or pass smooth=False"
        )
    if window_samples is None:
        window = validation.positive("window_mm", window_mm)
        window_samples = max(int(round(float(window) / median)) | 1, SAVGOL_ORDER + 1)
    elif isinstance(window_samples, bool) or not isinstance(window_samples, (int, np.integer)):
        raise ValueError(f"window_samples must be an odd integer, got {window_samples!r}")
    if window_samples % 2 == 0 or not SAVGOL_ORDER < window_samples <= depth_mm.size:
        raise ValueError(
            f"window_samples must be odd, > {SAVGOL_ORDER} and <= the number of samples "
            f"({depth_mm.size}), got {window_samples}"
        )
    return int(window_samples)


def fit_bicycle(
    depth_mm, tip_mm, *, phi_rad=None, l_mm=None, smooth=True, window_mm=10.0, window_samples=None
):
    """Fit the bicycle model to the tip trajectory of an unrotated insertion (Section 4.1.2).

    Non-identifiability: the back wheel's path depends on ``l`` and ``phi`` only through the
    curvature ``kappa = tan(phi) / l``, so only ``kappa`` and ``theta_0`` can be fitted (the thesis's
    three-parameter fit is rank deficient, which shows as the large sigma on ``l`` in Table 4.1).
    This function fits ``(kappa, theta_0)`` by :func:`scipy.optimize.least_squares` (started from
    the linear least-squares fit of the small-angle path ``y = theta_0 z + kappa z^2 / 2``) and then
    splits ``kappa`` by holding either ``phi_rad`` (default :data:`DEFAULT_PHI_RAD`, the Table 4.1
    value) or ``l_mm``; give at most one of them.

    Parameters
    ----------
    depth_mm, tip_mm : array
        Tip depths [mm] (strictly increasing, >= 0; need not start at 0, e.g. after a
        pre-insertion) and lateral tip offsets [mm], at least 3 samples. The model path starts at
        depth 0 with offset 0, as in :func:`tip_trajectory`.
    phi_rad : float, optional
        Steering angle [rad] to hold, ``0 < |phi| < pi/2`` (only its magnitude is used).
    l_mm : float, optional
        Wheel distance [mm] to hold instead (> 0).
    smooth : bool
        Savitzky-Golay-smooth ``tip_mm`` (order :data:`SAVGOL_ORDER`, ``mode="interp"``) before the
        fit, as the thesis does. Needs evenly spaced depths (within 1%).
    window_mm : float
        Smoothing window length [mm]; converted to the nearest odd number of samples (at least 3).
    window_samples : int, optional
        Smoothing window as an odd number of samples; overrides ``window_mm``.

    Returns
    -------
    BicycleFit
    """
    depth, tip = validation.curve("depth_mm", depth_mm, "tip_mm", tip_mm, min_samples=3, increasing=True,
                                  x_check=validation.nonnegative)
    if phi_rad is not None and l_mm is not None:
        raise ValueError(
            "phi_rad and l_mm: give at most one of them to hold (kappa = tan(phi)/l is what is fitted)"
        )
    if l_mm is not None:
        held_l_m = float(validation.positive("l_mm", l_mm)) * MM
    else:
        held_phi = abs(_check_angle("phi_rad", DEFAULT_PHI_RAD if phi_rad is None else phi_rad))
        if held_phi == 0.0:
            raise ValueError("phi_rad must be nonzero to split kappa into l and phi")
    validation.one_of("smooth", smooth, (True, False))

    window = _window_samples(depth, window_mm, window_samples) if smooth else 0
    fitted_mm = savgol_filter(tip, window, SAVGOL_ORDER, mode="interp") if smooth else tip.copy()

    z = depth * MM
    y = fitted_mm * MM
    design = np.column_stack([z, 0.5 * z**2])
    theta0_start, kappa_start = np.linalg.lstsq(design, y, rcond=None)[0]
    theta0_start = float(np.clip(theta0_start, -0.9 * _HALF_PI, 0.9 * _HALF_PI))
    no_rotation = np.empty((1, 0))
    penalty = 1.0 + np.max(np.abs(y))  # [m]: far worse than any reachable path

    def residuals(params):
        theta0, kappa = params
        model, _ = _offsets_m(z, kappa, theta0, no_rotation, False)
        return np.where(np.isnan(model[0]), penalty, model[0] - y)

    solution = least_squares(
        residuals,
        x0=[theta0_start, kappa_start],
        bounds=([-_HALF_PI, -np.inf], [_HALF_PI, np.inf]),
        x_scale="jac",
        xtol=1e-12,
        ftol=1e-12,
        gtol=1e-12,
    )
    theta0, kappa = (float(v) for v in solution.x)
    model, _ = _offsets_m(z, kappa, theta0, no_rotation, False)
    if np.isnan(model).any():
        raise ValueError("tip_mm: no bicycle path with |heading| < 90 degrees fits these samples")
    error_mm = model[0] / MM - tip

    sign = 1.0 if kappa >= 0 else -1.0
    if l_mm is not None:
        l_fit_m, phi_fit = held_l_m, float(np.arctan(kappa * held_l_m))
    else:
        l_fit_m = np.tan(held_phi) / abs(kappa) if kappa != 0 else np.inf
        phi_fit = sign * held_phi
    kappa_per_mm = kappa * MM
    return BicycleFit(
        l_mm=float(l_fit_m / MM),
        phi_rad=phi_fit,
        theta0_rad=theta0,
        kappa_per_mm=kappa_per_mm,
        radius_mm=float(1.0 / abs(kappa_per_mm)) if kappa != 0 else np.inf,
        rms_mm=float(np.sqrt(np.mean(error_mm**2))),
        max_abs_mm=float(np.max(np.abs(error_mm))),
        fitted_tip_mm=fitted_mm,
        window_samples=window,
    )
