"""Virtual transverse ultrasound probe: slice geometry, image synthesis and needle tracking.

Thesis Section 2.3.2 (probe, tracker, 0.064 mm/pixel), Section 5.4.1 and Section 8.4.3 (moving the
probe along the shaft). Axes, units and the meaning of ``z`` follow :mod:`needlesim.conventions`;
everything here is pure numpy/scipy and is fed the needle centreline by the caller every frame.

Slice geometry
--------------
The probe images the plane ``z = z_probe``. The needle centreline is a polyline ``p_0 .. p_{N-1}``
(base to tip). The cross-section centre is the first segment (from the base) that reaches the
plane, linearly interpolated: ``p = p_i + t (p_{i+1} - p_i)``, ``t = (z_probe - z_i) / (z_{i+1} -
z_i)``. No segment reaches the plane when it lies beyond the tip or before the first point: then
there is no needle in the image (:func:`needle_cross_section_m` returns ``None``).

Image model (the thesis describes the real images only; this model is ours)
-----------------------------------------------------------------------------
Image axes: row index ``r`` grows with ``x`` (the beam direction, depth into tissue: the probe face
lies on the tissue surface on the ``-x`` side, so row 0 is nearest the probe, as a scanner displays
it); column index ``c`` grows with ``y`` (the steering plane is horizontal in the image). Pixel
``(r, c)`` is centred at ``x = x_0 + (r - (R-1)/2) p``, ``y = y_0 + (c - (C-1)/2) p`` for an
``R x C`` image of pixel size ``p`` centred on ``(x_0, y_0)`` (:class:`ImageGeometry`).

The image is float32 in ``[0, 1]`` (1 = the scanner's saturation)::

    I = min(1, b S + N * h)

* ``b S``: tissue background of mean level ``b`` times unit-mean speckle ``S = |g * w| / mean``,
  ``w`` complex white Gaussian noise and ``g`` the point-spread function (PSF), so ``S`` is Rayleigh
  distributed with the PSF's grain size. One speckle tile of twice the image size is drawn per
  seed; frame ``k`` shows a window of it at a seeded offset (a pure function of ``seed`` and ``k``).
* ``N``: the needle pattern centred on its cross-section ``(x_c, y_c)``, radius ``a`` (0.635 mm,
  the 18G needle's outer radius, Section 8.4.3): level ``n`` inside the disc, and the comet tail
  (reverberation between the needle walls) behind each A-line's far wall
  ``x_w(y) = x_c + sqrt(a^2 - (y - y_c)^2)``::

      N_tail(x, y) = t_0 cos(alpha) exp(-(x - x_w) / L),   x > x_w,  |y - y_c| < a,
      cos(alpha) = sqrt(1 - ((y - y_c) / a)^2)   (normal incidence gives the strongest echo)

* ``h``: a Gaussian PSF with separate axial (rows) and lateral (columns) widths.

``N * h`` is drawn from precomputed stamps: the pattern is rendered once on a grid ``Q`` times finer
than the pixels, blurred there, and box-averaged into ``Q x Q`` stamps, one per sub-pixel phase
(1/Q pixel). A frame is one copy of the speckle window plus one stamp addition, no convolution.

Tracker (Section 2.3.2, after Waine et al.)
-------------------------------------------
Per image: a region of interest (ROI) around the last detection (the start is given by the user);
the intensity transform ``J = ((I - I_min) / (I_max - I_min))^gamma`` over the ROI (contrast
stretch with gamma, as MATLAB's ``imadjust``); the blob ``J >= threshold``; and the centre as the
horizontal and vertical median of the blob pixels. Because ``J`` is monotone in ``I`` the blob is
computed as ``I >= I_min + (I_max - I_min) threshold^(1/gamma)``, which is the same set.

The comet tail makes the bright region longer below the needle, so a centroid (or the median of a
low threshold blob) lands below the centre. With the defaults the threshold (0.71 of the ROI
range) lies above the tail's start level (0.35 plus background) and below the saturated disc, so the
blob is the disc's core. What remains is the tail's blurred onset adding to the disc's lower edge:
on clean images the centre lands 0.29 px (0.019 mm) below the true centre on average (0.003 px
with the tail switched off), against about 5 px for an intensity centroid of the image. The median is the *area* median: each pixel
is a unit square and the median row (column) is where the cumulative blob area reaches one half,
interpolated inside the pixel, which gives sub-pixel positions instead of the half-pixel steps of
the median of integer indices.

The needle is lost when the ROI's peak is below ``min_peak`` or the blob has fewer than
``min_blob_px`` pixels: :meth:`NeedleTracker.update` then returns ``None`` and keeps the ROI at the
last detection, so the needle is picked up again when it comes back.

Probe motion (Sections 2.3.2, 5.4.1, 8.4.3)
-------------------------------------------
:func:`probe_z_mm` gives the imaging plane over time: following the tip (the plane ``offset`` behind
it), scanning back from the tip to the entry point after ``scan_start_s`` (15 mm/s in Section
5.4.1), or scanning forward from the entry point to the tip (1 mm/s in Section 8.4.3).

Deviations from the thesis: the thesis publishes no image model; the one above is ours. The tracker
of Chapters 5-8 (Carriere's) is not published in enough detail to reproduce; the Waine-type
tracker described in Section 2.3.2 serves all chapters.
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from needlesim import validation
from needlesim.conventions import MM

PIXEL_MM = 0.064
"""Ultrasound pixel size, mm per pixel (thesis Section 2.3.2)."""

NEEDLE_RADIUS_MM = 0.635
"""Outer radius of the 18G brachytherapy needle (thesis Section 8.4.3)."""

SCAN_BACK_SPEED_MM_S = 15.0
"""Probe speed when scanning back from the tip to the entry point (thesis Section 5.4.1)."""

SCAN_FORWARD_SPEED_MM_S = 1.0
"""Probe speed when scanning from the entry point to the tip (thesis Section 8.4.3)."""

PROBE_MODES = ("follow_tip", "scan_back", "scan_forward")

_OFFSET_TABLE = 4096  # distinct speckle windows before the sequence repeats


def _centreline(centreline_m) -> np.ndarray:
    points = validation.finite("centreline_m", centreline_m)
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 2:
        raise ValueError(f"centreline_m must be an (N, 3) array with N >= 2, got shape {points.shape}")
    return points


def needle_cross_section_m(centreline_m, z_m) -> tuple[float, float] | None:
    """Centre ``(x_m, y_m)`` [m] of the needle in the plane ``z = z_m`` [m], or ``None``.

    ``centreline_m``: (N, 3) points [m], ordered base to tip. The first segment from the base that
    reaches the plane is interpolated linearly; ``None`` when no segment does (plane beyond the tip
    or before the first point).
    """
    points = _centreline(centreline_m)
    z_plane = float(validation.finite("z_m", z_m))
    s = points[:, 2] - z_plane
    crossing = np.flatnonzero(((s[:-1] <= 0) & (s[1:] >= 0)) | ((s[:-1] >= 0) & (s[1:] <= 0)))
    if crossing.size == 0:
        return None
    i = crossing[0]
    dz = points[i + 1, 2] - points[i, 2]
    t = 0.0 if dz == 0 else -s[i] / dz
    x, y = points[i, :2] + t * (points[i + 1, :2] - points[i, :2])
    return float(x), float(y)


@dataclass(frozen=True)
class ImageGeometry:
    """Pixel grid of a transverse image: ``shape_px`` (rows, cols), ``pixel_mm``, ``centre_mm``.

    Rows follow ``x`` (depth from the probe), columns ``y``; see the module docstring.
    """

    shape_px: tuple[int, int]
    pixel_mm: float
    centre_mm: tuple[float, float]

    def pixel_of(self, x_mm, y_mm) -> tuple[float, float]:
        """Continuous (row, col) of the point ``(x_mm, y_mm)``; pixel centres are integers."""
        rows, cols = self.shape_px
        row = (x_mm - self.centre_mm[0]) / self.pixel_mm + (rows - 1) / 2
        col = (y_mm - self.centre_mm[1]) / self.pixel_mm + (cols - 1) / 2
        return row, col

    def mm_of(self, row, col) -> tuple[float, float]:
        """``(x_mm, y_mm)`` of the continuous pixel position ``(row, col)``."""
        rows, cols = self.shape_px
        x_mm = self.centre_mm[0] + (row - (rows - 1) / 2) * self.pixel_mm
        y_mm = self.centre_mm[1] + (col - (cols - 1) / 2) * self.pixel_mm
        return x_mm, y_mm


class UltrasoundProbe:
    """Synthesises transverse ultrasound images of the needle (model in the module docstring).

    Parameters (lengths in mm, levels on the image's 0..1 scale):
    ``shape_px`` (rows, cols); ``pixel_mm``; ``centre_mm`` (x, y) of the image centre (default the
    insertion axis); ``needle_radius_mm``; ``psf_sigma_mm`` (axial, lateral) Gaussian PSF widths;
    ``tissue_level`` (mean background ``b``); ``needle_level`` (``n``); ``tail_level`` (``t_0``)
    and ``tail_decay_mm`` (``L``) of the comet tail; ``speckle`` (False: uniform background, a
    clean image); ``seed`` of the speckle; ``phases`` (``Q``) sub-pixel stamp positions per pixel.
    A probe is immutable once made (its images depend on their arguments only), so it may be shared.
    """

    def __init__(self, *, shape_px=(128, 128), pixel_mm=PIXEL_MM, centre_mm=(0.0, 0.0),
                 needle_radius_mm=NEEDLE_RADIUS_MM, psf_sigma_mm=(0.10, 0.20), tissue_level=0.15,
                 needle_level=1.0, tail_level=0.35, tail_decay_mm=1.0, speckle=True, seed=0,
                 phases=8):
        shape = validation.positive("shape_px", shape_px)
        if shape.shape != (2,) or np.any(shape != np.round(shape)) or np.any(shape < 8):
            raise ValueError(f"shape_px must be two integers >= 8, got {shape_px!r}")
        centre = validation.finite("centre_mm", centre_mm)
        if centre.shape != (2,):
            raise ValueError(f"centre_mm must be (x, y), got {centre_mm!r}")
        sigma = validation.positive("psf_sigma_mm", psf_sigma_mm)
        if sigma.shape != (2,):
            raise ValueError(f"psf_sigma_mm must be (axial, lateral), got {psf_sigma_mm!r}")
        self.geometry = ImageGeometry((int(shape[0]), int(shape[1])),
                                      float(validation.positive("pixel_mm", pixel_mm)),
                                      (float(centre[0]), float(centre[1])))
        self.needle_radius_mm = float(validation.positive("needle_radius_mm", needle_radius_mm))
        self.tissue_level = float(validation.at_most(
            "tissue_level", validation.nonnegative("tissue_level", tissue_level), 1.0, "1"))
        self.needle_level = float(validation.positive("needle_level", needle_level))
        self.tail_level = float(validation.nonnegative("tail_level", tail_level))
        self.tail_decay_mm = float(validation.positive("tail_decay_mm", tail_decay_mm))
        q = validation.positive("phases", phases)
        if q != np.round(q):
            raise ValueError(f"phases must be a positive integer, got {phases!r}")
        seed_value = validation.nonnegative("seed", seed)
        if seed_value != np.round(seed_value):
            raise ValueError(f"seed must be a nonnegative integer, got {seed!r}")
        sigma_px = sigma / self.geometry.pixel_mm
        rng = np.random.default_rng(int(seed_value))
        self._background = self._speckle_tile(rng, sigma_px, bool(speckle))
        rows, cols = self.geometry.shape_px
        # the speckle window of each frame: (row, col) of its corner in the tile, as Python ints
        self._offsets = tuple(zip(rng.integers(0, rows + 1, _OFFSET_TABLE).tolist(),
                                  rng.integers(0, cols + 1, _OFFSET_TABLE).tolist()))
        self._phases = int(q)
        self._stamps, self._anchor = self._needle_stamps(sigma_px, int(q))
        # immutable once made (frames copy the tile), so one probe may serve many sensor chains
        self._background.setflags(write=False)
        self._stamps.setflags(write=False)

    def _speckle_tile(self, rng, sigma_px, speckle) -> np.ndarray:
        rows, cols = self.geometry.shape_px
        if not speckle:
            return np.full((2 * rows, 2 * cols), self.tissue_level, dtype=np.float32)
        noise = rng.standard_normal((2, 2 * rows, 2 * cols))
        field = np.hypot(gaussian_filter(noise[0], sigma_px, mode="wrap"),
                         gaussian_filter(noise[1], sigma_px, mode="wrap"))
        tile = self.tissue_level * field / field.mean()
        return np.minimum(tile, 1.0).astype(np.float32)

    def _needle_stamps(self, sigma_px, q) -> tuple[np.ndarray, tuple[int, int]]:
        """Blurred needle pattern for each of q x q sub-pixel phases, and its anchor pixel."""
        radius = self.needle_radius_mm / self.geometry.pixel_mm
        decay = self.tail_decay_mm / self.geometry.pixel_mm
        above = int(np.ceil(radius + 4 * sigma_px[0])) + 1
        below = int(np.ceil(radius + 6 * decay + 4 * sigma_px[0])) + 1
        side = int(np.ceil(radius + 4 * sigma_px[1])) + 1
        size = (above + below + 1, 2 * side + 1)
        # fine cell m spans [u0 + m/q, u0 + (m+1)/q] pixels from the needle centre, with
        # u0 = -anchor - 1/2 - (q-1)/q, so that stamp phase i, pixel k averages cells
        # k q + q-1-i .. k q + 2q-2-i, i.e. the pixel centred at k - anchor - i/q.
        u = [-anchor - 0.5 - (q - 1) / q + (np.arange((n + 1) * q) + 0.5) / q
             for anchor, n in zip((above, side), size)]
        x, y = np.meshgrid(u[0], u[1], indexing="ij")
        lateral = np.clip(1.0 - (y / radius) ** 2, 0.0, None)
        wall = np.sqrt(lateral) * radius
        pattern = np.where(x ** 2 + y ** 2 <= radius ** 2, self.needle_level, 0.0)
        behind = (x > wall) & (lateral > 0)
        pattern += np.where(behind, self.tail_level * np.sqrt(lateral)
                            * np.exp(-np.where(behind, x - wall, 0.0) / decay), 0.0)
        pattern = gaussian_filter(pattern, sigma_px * q, mode="constant")
        stamps = np.empty((q, q, *size), dtype=np.float32)
        for i in range(q):
            rows = pattern[q - 1 - i:q - 1 - i + size[0] * q].reshape(size[0], q, -1).mean(axis=1)
            for j in range(q):
                block = rows[:, q - 1 - j:q - 1 - j + size[1] * q]
                stamps[i, j] = block.reshape(size[0], size[1], q).mean(axis=2)
        return stamps, (above, side)

    def image(self, needle_xy_mm=None, frame_index=0, window=None) -> np.ndarray:
        """The float32 image (rows, cols) in [0, 1] with the needle centred at ``needle_xy_mm``.

        ``needle_xy_mm``: (x, y) [mm] of the cross-section, or ``None`` for speckle only.
        ``frame_index`` (integer >= 0) selects the speckle window; equal arguments give equal images.
        ``window``: None (the whole image) or pixel bounds ``(row_lo, row_hi, col_lo, col_hi)``
        with ``0 <= lo <= hi <= size``: only the pixels ``[row_lo:row_hi, col_lo:col_hi]`` of the
        same image are made (e.g. a tracker's region of interest).
        """
        frame = validation.nonnegative("frame_index", frame_index)
        if frame != np.round(frame):
            raise ValueError(f"frame_index must be a nonnegative integer, got {frame_index!r}")
        rows, cols = self.geometry.shape_px
        bounds = (0, rows, 0, cols) if window is None else _window(window, rows, cols)
        if needle_xy_mm is None:
            return self.frame_image(None, int(frame), bounds)
        centre = validation.finite("needle_xy_mm", needle_xy_mm)
        if centre.shape != (2,):
            raise ValueError(f"needle_xy_mm must be (x, y) or None, got {needle_xy_mm!r}")
        return self.frame_image((float(centre[0]), float(centre[1])), int(frame), bounds)

    def frame_image(self, needle_xy_mm: tuple[float, float] | None, frame_index: int,
                    window: tuple[int, int, int, int]) -> np.ndarray:
        """:meth:`image` on arguments already checked (no validation): the per-frame path of the
        sensor chain (:mod:`needlesim.sensor_chain`). ``needle_xy_mm``: (x, y) [mm] floats or None;
        ``frame_index``: an int >= 0; ``window``: int pixel bounds ``(row_lo, row_hi, col_lo,
        col_hi)`` inside the image (the whole image: ``(0, rows, 0, cols)``)."""
        w_r0, w_r1, w_c0, w_c1 = window
        r0, c0 = self._offsets[frame_index % _OFFSET_TABLE]
        image = self._background[r0 + w_r0:r0 + w_r1, c0 + w_c0:c0 + w_c1].copy()
        if needle_xy_mm is None:
            return image
        q = self._phases
        pixel = self.geometry.pixel_of(*needle_xy_mm)
        index, phase = [], []
        for position in pixel:
            whole = math.floor(position)
            fraction = round((position - whole) * q)
            index.append(whole + fraction // q)
            phase.append(fraction % q)
        stamp = self._stamps[phase[0], phase[1]]
        top, left = index[0] - self._anchor[0], index[1] - self._anchor[1]
        r_lo, r_hi = max(top, w_r0), min(top + stamp.shape[0], w_r1)
        c_lo, c_hi = max(left, w_c0), min(left + stamp.shape[1], w_c1)
        if r_lo < r_hi and c_lo < c_hi:
            pixels = image[r_lo - w_r0:r_hi - w_r0, c_lo - w_c0:c_hi - w_c0]
            pixels += stamp[r_lo - top:r_hi - top, c_lo - left:c_hi - left]
            np.minimum(pixels, 1.0, out=pixels)
        return image

    def image_of_needle(self, centreline_m, z_mm, frame_index=0):
        """Image the plane ``z = z_mm`` [mm] of the needle ``centreline_m`` ((N, 3) [m], base to tip).

        Returns ``(image, needle_xy_mm)``: the image of :meth:`image` and the true cross-section
        centre (x, y) [mm], ``None`` (and a speckle-only image) when the plane misses the needle.
        """
        section = needle_cross_section_m(centreline_m, validation.finite("z_mm", z_mm) * MM)
        needle_xy_mm = None if section is None else (section[0] / MM, section[1] / MM)
        return self.image(needle_xy_mm, frame_index), needle_xy_mm


class NeedleTracker:
    """Tracks the needle cross-section in successive images (Section 2.3.2; module docstring).

    ``geometry``: the images' :class:`ImageGeometry` (``UltrasoundProbe.geometry``);
    ``start_mm``: (x, y) [mm] of the needle in the first image (the user's initial ROI);
    ``roi_half_mm``: half the ROI's side; ``gamma``, ``threshold``: the intensity transform and the
    threshold on it (0..1); ``min_peak``: lowest ROI peak intensity that can be a needle;
    ``min_blob_px``: fewest blob pixels that count as a detection.
    """

    def __init__(self, geometry: ImageGeometry, start_mm, *, roi_half_mm=2.0, gamma=2.0,
                 threshold=0.5, min_peak=0.8, min_blob_px=40):
        start = validation.finite("start_mm", start_mm)
        if start.shape != (2,):
            raise ValueError(f"start_mm must be (x, y), got {start_mm!r}")
        row, col = geometry.pixel_of(float(start[0]), float(start[1]))
        rows, cols = geometry.shape_px
        if not (-0.5 <= row <= rows - 0.5 and -0.5 <= col <= cols - 0.5):
            raise ValueError(f"start_mm must lie inside the image, got {start_mm!r}")
        self.geometry = geometry
        self.roi_half_px = int(round(float(validation.positive("roi_half_mm", roi_half_mm))
                                     / geometry.pixel_mm))
        gamma_value = float(validation.positive("gamma", gamma))
        level = float(validation.at_most("threshold", validation.positive("threshold", threshold),
                                         1.0, "1"))
        self._relative_threshold = level ** (1.0 / gamma_value)
        self.min_peak = float(validation.nonnegative("min_peak", min_peak))
        self.min_blob_px = int(validation.positive("min_blob_px", min_blob_px))
        self.position_mm = (float(start[0]), float(start[1]))
        self.lost = False
        self._ones = np.ones(2 * self.roi_half_px + 1, dtype=np.float32)  # at least an ROI side long
        self._window = (None, None)  # ((position_mm, roi_half_px), their roi_window)

    def roi_window(self) -> tuple[int, int, int, int]:
        """Pixel bounds ``(row_lo, row_hi, col_lo, col_hi)`` of the ROI the next :meth:`update`
        searches: ``roi_half_px`` around the last detection, clipped to the image (worked out once
        per position)."""
        key = (self.position_mm, self.roi_half_px)
        if self._window[0] != key:
            row, col = self.geometry.pixel_of(*self.position_mm)
            rows, cols = self.geometry.shape_px
            half, r, c = self.roi_half_px, int(round(row)), int(round(col))
            r_lo, c_lo = min(max(r - half, 0), rows), min(max(c - half, 0), cols)
            self._window = (key, (r_lo, max(min(r + half + 1, rows), r_lo),
                                  c_lo, max(min(c + half + 1, cols), c_lo)))
        return self._window[1]

    def update(self, image, window=None) -> tuple[float, float] | None:
        """Detect the needle in ``image``; ``(x_mm, y_mm)`` or ``None`` when lost.

        ``image``: (rows, cols) of :attr:`geometry`, on the 0..1 scale of
        :meth:`UltrasoundProbe.image` (``min_peak`` is on that scale); or, with ``window`` (the
        current :meth:`roi_window`), only those pixels (``UltrasoundProbe.image(..., window=...)``).

        On a detection the ROI moves there; when lost it stays at the last detection.
        """
        bounds = self.roi_window()
        r_lo, r_hi, c_lo, c_hi = bounds
        if window is None:
            if np.shape(image) != self.geometry.shape_px:
                raise ValueError(f"image must have shape {self.geometry.shape_px}, got {np.shape(image)}")
            roi = image[r_lo:r_hi, c_lo:c_hi]
        else:
            if window is not bounds and tuple(window) != bounds:
                raise ValueError(f"window must be the tracker's roi_window() {bounds}, got {window!r}")
            if np.shape(image) != (r_hi - r_lo, c_hi - c_lo):
                raise ValueError(f"image must have the window's shape {(r_hi - r_lo, c_hi - c_lo)}, "
                                 f"got {np.shape(image)}")
            roi = image
        self.lost = True
        if roi.size == 0:
            return None
        low, peak = float(roi.min()), float(roi.max())
        if peak < self.min_peak:
            return None
        # the blob's pixels as 1.0 (0.0 elsewhere): its pixel counts per row and per column as two
        # products with ones (exact: whole numbers far below 2^24), quicker than boolean sums
        blob = (roi >= low + (peak - low) * self._relative_threshold).astype(np.float32)
        if self._ones.size < max(blob.shape):
            self._ones = np.ones(max(blob.shape), dtype=np.float32)
        ones = self._ones
        row_counts = (blob @ ones[:blob.shape[1]]).tolist()
        total = sum(row_counts)
        if total < self.min_blob_px:
            return None
        blob_row = _area_median(row_counts, total)
        blob_col = _area_median((ones[:blob.shape[0]] @ blob).tolist(), total)
        self.position_mm = self.geometry.mm_of(r_lo + blob_row, c_lo + blob_col)
        self.lost = False
        return self.position_mm


def _window(window, rows: int, cols: int) -> tuple[int, int, int, int]:
    """``window`` checked as pixel bounds ``(row_lo, row_hi, col_lo, col_hi)`` of a (rows, cols) image."""
    try:
        bounds = tuple(int(v) for v in window)
        whole = all(v == int(v) for v in window)
    except (TypeError, ValueError):
        bounds, whole = (), False
    if not whole or len(bounds) != 4 or not (0 <= bounds[0] <= bounds[1] <= rows
                                             and 0 <= bounds[2] <= bounds[3] <= cols):
        raise ValueError(f"window must be integers (row_lo, row_hi, col_lo, col_hi) with "
                         f"0 <= lo <= hi <= {(rows, cols)}, got {window!r}")
    return bounds


def _area_median(counts: list[int], total: int) -> float:
    """Where the cumulative pixel area of ``counts`` (pixels per row or column, ``total`` in all,
    > 0) reaches total/2, pixel k spanning [k - 1/2, k + 1/2]."""
    cumulative = list(itertools.accumulate(counts))
    half = 0.5 * total
    k = bisect.bisect_left(cumulative, half)
    before = cumulative[k - 1] if k > 0 else 0
    return k - 0.5 + (half - before) / counts[k]


def probe_z_mm(time_s, tip_z_mm, *, mode="follow_tip", entry_z_mm=0.0, offset_mm=1.0,
               speed_mm_s=SCAN_BACK_SPEED_MM_S, scan_start_s=0.0) -> np.ndarray:
    """Position ``z`` [mm] of the imaging plane at ``time_s`` [s] (broadcasts over arrays).

    ``tip_z_mm``: the tip's ``z`` at that time (constant while a scan runs, insertion stopped);
    ``entry_z_mm``: ``z`` of the tissue surface (entry point); the plane never leaves
    ``[entry_z_mm, tip_z_mm - offset_mm]`` (it sits at the entry until the tip is ``offset_mm`` deep).

    * ``"follow_tip"``: ``z = tip - offset`` (Section 2.3.2).
    * ``"scan_back"``: follows the tip until ``scan_start_s``, then moves toward the entry point at
      ``speed_mm_s`` (15 mm/s in Section 5.4.1) and stops there.
    * ``"scan_forward"``: waits at the entry point until ``scan_start_s``, then moves toward the tip
      at ``speed_mm_s`` (1 mm/s in Section 8.4.3) and stops at ``tip - offset``.
    """
    validation.one_of("mode", mode, PROBE_MODES)
    t = validation.finite("time_s", time_s)
    tip = validation.finite("tip_z_mm", tip_z_mm)
    entry = validation.finite("entry_z_mm", entry_z_mm)
    offset = validation.nonnegative("offset_mm", offset_mm)
    speed = validation.positive("speed_mm_s", speed_mm_s)
    start = validation.finite("scan_start_s", scan_start_s)
    validation.same_shape(time_s=t, tip_z_mm=tip, entry_z_mm=entry)
    return probe_plane_z_mm(t, tip, mode, entry, offset, speed, start)


def probe_plane_z_mm(time_s, tip_z_mm, mode, entry_z_mm, offset_mm, speed_mm_s, scan_start_s):
    """:func:`probe_z_mm` on arguments already checked (floats or arrays; no validation): the
    per-frame path of the sensor chain (:mod:`needlesim.sensor_chain`)."""
    behind_tip = np.maximum(tip_z_mm - offset_mm, entry_z_mm)
    if mode == "follow_tip":
        return behind_tip
    travelled = speed_mm_s * np.maximum(time_s - scan_start_s, 0.0)
    if mode == "scan_back":
        return np.maximum(behind_tip - travelled, entry_z_mm)
    return np.minimum(entry_z_mm + travelled, behind_tip)


def scan_duration_s(tip_z_mm, *, entry_z_mm=0.0, offset_mm=1.0,
                    speed_mm_s=SCAN_BACK_SPEED_MM_S) -> np.ndarray:
    """Time [s] a scan (back or forward) takes between ``tip_z_mm - offset_mm`` and the entry."""
    tip = validation.finite("tip_z_mm", tip_z_mm)
    entry = validation.finite("entry_z_mm", entry_z_mm)
    offset = validation.nonnegative("offset_mm", offset_mm)
    speed = validation.positive("speed_mm_s", speed_mm_s)
    return np.maximum(tip - offset - entry, 0.0) / speed
