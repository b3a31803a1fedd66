"""Tests of needlesim.models.profiles against hand-computed values.

References: the thesis's force profile (7.1), F_l(d) = F_lc [h(d - d_l1) - h(d - d_l2)], and the
Table 6.1 scenarios (F_l = -2.5 N from 20 mm, removed at 100 mm; rotation at 100 mm), evaluated by
hand at chosen depths; a linear ramp of the bevel sign (Section 6.2.1: the sign change is gradual).
"""

import math

import numpy as np
import pytest

from needlesim.models.profiles import bevel_sign, lateral_force_profile


def test_single_segment_is_the_step_profile_7_1():
    depth = np.array([0.0, 19.999, 20.0, 50.0, 99.999, 100.0, 140.0])
    expected = np.array([0.0, 0.0, -2.5, -2.5, -2.5, 0.0, 0.0])  # start inclusive, end exclusive
    assert lateral_force_profile(depth, [(20.0, 100.0, -2.5)]) == pytest.approx(expected)


def test_segments_add_and_accept_mappings_and_open_ends():
    depth = np.array([5.0, 15.0, 25.0, 1000.0])
    segments = [(10.0, 30.0, -1.0), {"start_mm": 20.0, "end_mm": None, "force_N": -0.5}]
    assert lateral_force_profile(depth, segments) == pytest.approx([0.0, -1.0, -1.5, -0.5])
    assert lateral_force_profile(depth, [(0.0, math.inf, 2.0)]) == pytest.approx([2.0] * 4)
    assert lateral_force_profile(depth, []) == pytest.approx([0.0] * 4)


def test_profiles_keep_the_depth_shape():
    depth = np.arange(12.0).reshape(3, 4)
    assert lateral_force_profile(depth, [(3.0, 7.0, 1.0)]).shape == (3, 4)
    assert bevel_sign(depth, [5.0]).shape == (3, 4)
    assert float(lateral_force_profile(25.0, [(20.0, 100.0, -2.5)])) == -2.5
    assert bevel_sign(99.0, [100.0]).ndim == 0


def test_bevel_sign_flips_at_each_rotation():
    depth = np.array([0.0, 99.9, 100.0, 119.9, 120.0, 140.0])
    assert bevel_sign(depth) == pytest.approx([1.0] * 6)
    assert bevel_sign(depth, [100.0]) == pytest.approx([1, 1, -1, -1, -1, -1])
    assert bevel_sign(depth, [100.0, 120.0]) == pytest.approx([1, 1, -1, -1, 1, 1])


def test_bevel_sign_ramps_linearly():
    depth = np.array([99.0, 100.0, 101.0, 101.5, 102.0, 103.0, 110.0])
    # over [100, 102]: 1 -> -1 linearly
    assert bevel_sign(depth, [100.0], ramp_mm=2.0) == pytest.approx([1, 1, 0, -0.5, -1, -1, -1])
    # a second rotation during the first ramp: the ramps superpose and stay within [-1, 1]
    close = bevel_sign(np.linspace(95.0, 110.0, 301), [100.0, 101.0], ramp_mm=4.0)
    assert np.all(np.abs(close) <= 1.0 + 1e-12)
    assert close[0] == 1.0 and close[-1] == pytest.approx(1.0)
    assert bevel_sign(102.0, [100.0, 101.0], ramp_mm=4.0) == pytest.approx(1 - 2 * 0.5 + 2 * 0.25)


@pytest.mark.parametrize("segments, message", [
    ([(10.0, 10.0, 1.0)], r"^segments\[0\]\.end_mm"),
    ([(10.0, 5.0, 1.0)], r"^segments\[0\]\.end_mm"),
    ([(-1.0, 5.0, 1.0)], r"^segments\[0\]\.start_mm"),
    ([(0.0, 5.0, math.nan)], r"^segments\[0\]\.force_N"),
    ([(0.0, 5.0)], r"^segments\[0\]"),
    ([{"start_mm": 0.0, "force_N": 1.0}], r"^segments\[0\]"),
    ([(0.0, 5.0, 1.0), 3.0], r"^segments\[1\]"),
])
def test_invalid_segments(segments, message):
    with pytest.raises(ValueError, match=message):
        lateral_force_profile(np.array([1.0]), segments)


def test_invalid_bevel_arguments_and_depths():
    with pytest.raises(ValueError, match="^rotations_mm"):
        bevel_sign(1.0, [100.0, 90.0])
    with pytest.raises(ValueError, match="^rotations_mm"):
        bevel_sign(1.0, [-5.0])
    with pytest.raises(ValueError, match="^ramp_mm"):
        bevel_sign(1.0, [10.0], ramp_mm=-1.0)
    with pytest.raises(ValueError, match="^depth_mm"):
        bevel_sign([1.0, math.inf], [10.0])
    with pytest.raises(ValueError, match="^depth_mm"):
        lateral_force_profile([math.nan], [(0.0, 1.0, 1.0)])
