"""Tests of needlesim.ultrasound (thesis Section 2.3.2, 5.4.1, 8.4.3) against independent references.

References: analytic plane intersections of straight lines and circular arcs; the true needle
centre handed to the image synthesis (the tracker never sees it); the exponential decay law of the
comet tail; the piecewise-linear probe motion written out by hand; the thesis's published pixel
size (0.064 mm/pixel, Section 2.3.2), needle radius (0.635 mm, Section 8.4.3) and probe speeds
(15 mm/s, Section 5.4.1; 1 mm/s, Section 8.4.3).
"""

import numpy as np
import pytest

from needlesim.conventions import MM
from needlesim.ultrasound import (
    ImageGeometry,
    NeedleTracker,
    UltrasoundProbe,
    needle_cross_section_m,
    probe_z_mm,
    scan_duration_s,
)

PIXEL_MM = 0.064  # thesis Section 2.3.2
RADIUS_MM = 0.635  # thesis Section 8.4.3


@pytest.fixture(scope="module")
def clean_probe():
    return UltrasoundProbe(speckle=False)


@pytest.fixture(scope="module")
def speckle_probe():
    return UltrasoundProbe(seed=7)


# ---------------------------------------------------------------- slice geometry


def test_straight_line_intersection_is_exact():
    base, direction = np.array([0.001, -0.002, 0.0]), np.array([0.01, 0.03, 1.0])
    s = np.sort(np.random.default_rng(0).uniform(0.0, 0.15, 9))
    line = base + np.outer(np.r_[0.0, s, 0.15], direction)
    for z in (0.0, 0.037, 0.1, 0.15):
        expected = base[:2] + z * direction[:2]
        np.testing.assert_allclose(needle_cross_section_m(line, z), expected, rtol=0, atol=1e-15)


def test_arc_intersection_within_chord_error():
    radius, h = 0.5, 0.002  # m; bent needle y(z) = R - sqrt(R^2 - z^2), 2 mm point spacing
    z_points = np.arange(0.0, 0.14 + 1e-12, h)
    arc = np.column_stack([np.zeros_like(z_points), radius - np.sqrt(radius**2 - z_points**2),
                           z_points])
    # linear interpolation error <= h^2/8 max|y''|, y'' = R^2 / (R^2 - z^2)^(3/2) (largest at the end)
    bound = h**2 / 8 * radius**2 / (radius**2 - z_points[-1] ** 2) ** 1.5
    for z in np.linspace(0.0005, 0.139, 23):
        x, y = needle_cross_section_m(arc, z)
        assert x == 0.0
        assert abs(y - (radius - np.sqrt(radius**2 - z**2))) <= bound
    # and it is not exact between points (the test can see the interpolation)
    _, y = needle_cross_section_m(arc, 0.139)
    assert abs(y - (radius - np.sqrt(radius**2 - 0.139**2))) > 0.1 * bound


def test_plane_outside_needle_gives_none():
    line = np.array([[0.0, 0.0, 0.01], [0.0, 0.001, 0.05], [0.0, 0.003, 0.09]])
    assert needle_cross_section_m(line, 0.0901) is None  # beyond the tip
    assert needle_cross_section_m(line, 0.0099) is None  # before the first point
    np.testing.assert_allclose(needle_cross_section_m(line, 0.09), (0.0, 0.003))  # at the tip


def test_probe_image_of_needle_reports_true_centre_in_mm(clean_probe):
    line = np.array([[0.0, 0.0, 0.0], [0.001, 0.002, 0.1]])
    image, centre = clean_probe.image_of_needle(line, 50.0, frame_index=3)
    np.testing.assert_allclose(centre, (0.5, 1.0), atol=1e-12)
    np.testing.assert_array_equal(image, clean_probe.image((0.5, 1.0), 3))
    image, centre = clean_probe.image_of_needle(line, 100.5, frame_index=3)
    assert centre is None
    np.testing.assert_array_equal(image, clean_probe.image(None, 3))


# ---------------------------------------------------------------- image synthesis


def test_image_format_and_seeded_determinism():
    a, b, c = UltrasoundProbe(seed=3), UltrasoundProbe(seed=3), UltrasoundProbe(seed=4)
    image = a.image((0.3, -0.7), frame_index=11)
    assert image.shape == (128, 128) and image.dtype == np.float32
    assert image.min() >= 0.0 and image.max() <= 1.0
    np.testing.assert_array_equal(image, b.image((0.3, -0.7), frame_index=11))
    assert not np.array_equal(image, c.image((0.3, -0.7), frame_index=11))
    assert not np.array_equal(a.image(None, 11), a.image(None, 12))  # speckle changes per frame
    # speckle: unit-mean Rayleigh times the tissue level, so std/mean = sqrt(4/pi - 1) = 0.523
    background = a.image(None, 0)
    assert background.mean() == pytest.approx(0.15, rel=0.1)
    assert background.std() / background.mean() == pytest.approx(np.sqrt(4 / np.pi - 1), rel=0.15)


def test_clean_image_disc_has_needle_radius(clean_probe):
    geometry = clean_probe.geometry
    assert geometry.pixel_mm == PIXEL_MM
    image = clean_probe.image((0.0, 0.0))
    row, col = geometry.pixel_of(0.0, 0.0)
    # along the row through the centre (lateral, no tail) the half-level crossing is the edge
    level = 0.15 + 0.5 * (1.0 - 0.15)
    profile = image[int(row), :]  # row 63 is 0.5 px above the centre; the chord is ~a
    bright = np.flatnonzero(profile >= level)
    width_mm = (bright[-1] - bright[0] + 1) * PIXEL_MM
    assert width_mm == pytest.approx(2 * RADIUS_MM, abs=2 * PIXEL_MM)
    assert image[0, 0] == pytest.approx(0.15)  # background far from the needle


def test_comet_tail_below_needle_decays_exponentially():
    decay_mm = 1.0
    probe = UltrasoundProbe(speckle=False, shape_px=(160, 96), centre_mm=(2.5, 0.0),
                            tail_decay_mm=decay_mm)
    image = probe.image((0.0, 0.0)).astype(float) - 0.15
    row, col = probe.geometry.pixel_of(0.0, 0.0)
    centre_col = image[:, int(round(col))]
    above = centre_col[: int(row) - 20]  # more than 1.28 mm above the centre: nothing
    assert np.all(above < 1e-6)
    # tail below: from wall + 0.5 mm to wall + 3 mm, log-linear with slope -1/L (closed form of the
    # exponential's convolution with a Gaussian far from its onset)
    x_mm = (np.arange(probe.geometry.shape_px[0]) - row) * PIXEL_MM
    window = (x_mm > RADIUS_MM + 0.5) & (x_mm < RADIUS_MM + 3.0)
    slope = np.polyfit(x_mm[window], np.log(centre_col[window]), 1)[0]
    assert -1.0 / slope == pytest.approx(decay_mm, rel=0.03)
    assert np.all(np.diff(centre_col[window]) < 0)
    # the tail is as wide as the needle: nothing beside it
    tail_row = int(round(row + (RADIUS_MM + 1.0) / PIXEL_MM))
    assert image[tail_row, int(round(col))] > 0.1
    assert image[tail_row, int(round(col + 2 * RADIUS_MM / PIXEL_MM))] < 1e-3
    # the tail biases a naive intensity centroid downward by several pixels
    rows = np.arange(image.shape[0])
    centroid_row = (image.sum(axis=1) * rows).sum() / image.sum()
    assert centroid_row - row > 3.0


def test_needle_near_edge_is_clipped_not_an_error(clean_probe):
    image = clean_probe.image((4.3, -4.3))  # centre just outside the 8.2 mm field of view
    assert image.max() > 0.5 and image[0, 0] == pytest.approx(0.15)
    np.testing.assert_array_equal(clean_probe.image((30.0, 0.0)), clean_probe.image(None))


# ---------------------------------------------------------------- tracker


def _errors_px(probe, centres_mm, start_jitter_mm, seed):
    rng = np.random.default_rng(seed)
    errors = []
    for k, centre in enumerate(centres_mm):
        tracker = NeedleTracker(probe.geometry, centre + rng.uniform(-1, 1, 2) * start_jitter_mm)
        found = tracker.update(probe.image(centre, frame_index=k))
        assert found is not None and not tracker.lost
        errors.append(np.subtract(found, centre) / PIXEL_MM)
    return np.array(errors)


def _subpixel_centres():
    """A grid across the field of view times all sub-pixel phases in a 1/10 px lattice."""
    grid = np.linspace(-3.2, 3.2, 5)
    phases = np.arange(10) / 10 * PIXEL_MM
    return np.array([(gx + px, gy + py) for gx in grid for gy in grid[::2]
                     for px, py in zip(phases, np.roll(phases, 3))])


def test_tracker_clean_images_within_half_pixel(clean_probe):
    errors = _errors_px(clean_probe, _subpixel_centres(), 0.5, seed=1)
    # brief: within 2 px. Measured: lateral |e| <= 0.2 px; axial bias +0.29 px (the tail adds to
    # the blurred lower edge), |e| <= 0.48 px.
    assert np.abs(errors).max() < 0.6
    assert np.abs(errors[:, 1]).max() < 0.3
    assert 0.0 < errors[:, 0].mean() < 0.4


def test_tracker_without_tail_is_unbiased():
    probe = UltrasoundProbe(speckle=False, tail_level=0.0)
    errors = _errors_px(probe, _subpixel_centres(), 0.5, seed=2)
    assert np.abs(errors.mean(axis=0)).max() < 0.03
    assert np.abs(errors).max() < 0.25


def test_tracker_speckle_images_honest_bound(speckle_probe):
    errors = _errors_px(speckle_probe, _subpixel_centres(), 0.5, seed=3)
    distance = np.hypot(*errors.T)
    # measured over seeds 0-3: rms axial 0.41 px, lateral 0.23 px, max |e| 1.3 px (0.08 mm)
    assert np.sqrt(np.mean(errors**2, axis=0)).max() < 0.6
    assert distance.max() < 2.0
    assert np.percentile(distance, 95) < 1.0


def test_tracker_follows_moving_needle(speckle_probe):
    frames = 120
    t = np.arange(frames) / frames
    path = np.column_stack([2.5 * np.sin(2 * np.pi * t), -3.0 + 6.0 * t])  # up to 0.13 mm/frame
    tracker = NeedleTracker(speckle_probe.geometry, path[0] + (0.3, -0.3))
    errors = []
    for k, centre in enumerate(path):
        found = tracker.update(speckle_probe.image(centre, frame_index=100 + k))
        assert found is not None
        errors.append(np.subtract(found, centre) / PIXEL_MM)
    errors = np.array(errors)
    assert np.hypot(*errors.T).max() < 2.0
    assert np.sqrt(np.mean(errors**2, axis=0)).max() < 0.6


def test_tracker_reports_loss_and_recovers(speckle_probe):
    tracker = NeedleTracker(speckle_probe.geometry, (0.5, 0.5))
    assert tracker.update(speckle_probe.image((0.5, 0.5), 0)) is not None
    for k in range(1, 200):  # speckle only: lost every time, no false detection
        assert tracker.update(speckle_probe.image(None, k)) is None
        assert tracker.lost
    assert tracker.update(np.zeros((128, 128), np.float32)) is None
    np.testing.assert_allclose(tracker.position_mm, (0.5, 0.5), atol=0.1)  # ROI kept
    found = tracker.update(speckle_probe.image((0.9, 0.2), 300))  # back, inside the ROI
    assert found is not None and not tracker.lost
    assert np.hypot(found[0] - 0.9, found[1] - 0.2) < 2 * PIXEL_MM


def test_tracker_on_its_roi_window_finds_what_it_finds_in_the_whole_image(speckle_probe):
    """The ROI window (worked out once per position) moves with every detection and with the ROI
    size; the probe's frame_image of that window gives the tracker the whole image's detection."""
    whole, windowed = (NeedleTracker(speckle_probe.geometry, (0.4, -1.0)) for _ in range(2))
    for k, centre in enumerate(((0.4, -1.0), (0.5, -0.8), (0.7, -0.5), (0.9, -0.1))):
        window = windowed.roi_window()
        assert window == NeedleTracker(speckle_probe.geometry, windowed.position_mm).roi_window()
        image = speckle_probe.frame_image(centre, k, window)
        np.testing.assert_array_equal(image, speckle_probe.image(centre, k, window=window))
        assert windowed.update(image, window=window) == whole.update(speckle_probe.image(centre, k))
    windowed.roi_half_px = 10
    r_lo, r_hi, c_lo, c_hi = windowed.roi_window()
    assert (r_hi - r_lo, c_hi - c_lo) == (21, 21)


# ---------------------------------------------------------------- probe motion


def test_follow_tip_and_scans_piecewise_linear():
    t = np.array([0.0, 1.0, 2.0, 3.0, 25.0])
    tip = 140.0  # mm, insertion stopped
    np.testing.assert_allclose(probe_z_mm(t, tip, entry_z_mm=10.0, offset_mm=1.0), 139.0)
    # Section 5.4.1: back from the tip at 15 mm/s, starting at t = 1 s, stopping at the entry
    back = probe_z_mm(t, tip, mode="scan_back", entry_z_mm=10.0, offset_mm=1.0,
                      speed_mm_s=15.0, scan_start_s=1.0)
    np.testing.assert_allclose(back, [139.0, 139.0, 124.0, 109.0, 10.0])
    # Section 8.4.3: entry to tip at 1 mm/s (d = 20 mm), stopping behind the tip
    forward = probe_z_mm(t, 50.0, mode="scan_forward", entry_z_mm=30.0, offset_mm=0.5,
                         speed_mm_s=1.0, scan_start_s=1.0)
    np.testing.assert_allclose(forward, [30.0, 30.0, 31.0, 32.0, 49.5])
    assert scan_duration_s(50.0, entry_z_mm=30.0, offset_mm=0.5, speed_mm_s=1.0) == 19.5
    # following a moving tip; the plane waits at the entry until the tip is offset_mm deep
    tips = 10.0 + 5.0 * t
    np.testing.assert_allclose(probe_z_mm(t, tips, entry_z_mm=10.0, offset_mm=7.0),
                               [10.0, 10.0, 13.0, 18.0, 128.0])


# ---------------------------------------------------------------- invalid arguments


@pytest.mark.parametrize("call, name", [
    (lambda: needle_cross_section_m(np.zeros((5, 2)), 0.0), "centreline_m"),
    (lambda: needle_cross_section_m([[0, 0, 0], [0, 0, np.nan]], 0.0), "centreline_m"),
    (lambda: needle_cross_section_m(np.zeros((3, 3)), np.inf), "z_m"),
    (lambda: UltrasoundProbe(pixel_mm=0.0), "pixel_mm"),
    (lambda: UltrasoundProbe(shape_px=(4, 128)), "shape_px"),
    (lambda: UltrasoundProbe(psf_sigma_mm=(0.1, -0.2)), "psf_sigma_mm"),
    (lambda: UltrasoundProbe(tissue_level=1.5), "tissue_level"),
    (lambda: UltrasoundProbe(tail_decay_mm=0.0), "tail_decay_mm"),
    (lambda: UltrasoundProbe(seed=-1), "seed"),
    (lambda: UltrasoundProbe(phases=2.5), "phases"),
    (lambda: UltrasoundProbe(speckle=False).image((0.0, 0.0), frame_index=-1), "frame_index"),
    (lambda: UltrasoundProbe(speckle=False).image((0.0,), 0), "needle_xy_mm"),
    (lambda: UltrasoundProbe(speckle=False).image_of_needle(np.zeros((3, 3)), np.nan), "z_mm"),
    (lambda: NeedleTracker(ImageGeometry((128, 128), 0.064, (0.0, 0.0)), (9.0, 0.0)), "start_mm"),
    (lambda: NeedleTracker(ImageGeometry((128, 128), 0.064, (0.0, 0.0)), (0.0, 0.0),
                           threshold=1.2), "threshold"),
    (lambda: NeedleTracker(ImageGeometry((128, 128), 0.064, (0.0, 0.0)), (0.0, 0.0),
                           roi_half_mm=0.0), "roi_half_mm"),
    (lambda: NeedleTracker(ImageGeometry((128, 128), 0.064, (0.0, 0.0)), (0.0, 0.0)).update(
        np.zeros((64, 64))), "image"),
    (lambda: probe_z_mm(0.0, 10.0, mode="hover"), "mode"),
    (lambda: probe_z_mm(0.0, 10.0, mode="scan_back", speed_mm_s=0.0), "speed_mm_s"),
    (lambda: probe_z_mm(0.0, 10.0, offset_mm=-1.0), "offset_mm"),
    (lambda: probe_z_mm([0.0, 1.0, 2.0], [10.0, 11.0]), "arguments"),
    (lambda: scan_duration_s(np.nan), "tip_z_mm"),
])
def test_invalid_arguments_raise_naming_them(call, name):
    with pytest.raises(ValueError, match=f"^{name}"):
        call()


def test_metre_units_at_the_boundary(clean_probe):
    # the centreline is in metres, the plane and the image in mm: 1 mm lateral offset at z = 20 mm
    line = np.array([[0.0, 0.0, 0.0], [0.0, 1.0 * MM, 20.0 * MM], [0.0, 2.0 * MM, 40.0 * MM]])
    _, centre = clean_probe.image_of_needle(line, 20.0)
    np.testing.assert_allclose(centre, (0.0, 1.0), atol=1e-12)
