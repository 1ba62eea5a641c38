"""Linear raw decoding and exposure-bracket merging (HDR) in the Bayer domain.

Merging happens per raw pixel, before demosaicing, so that clipping is judged on the values
the sensor actually recorded; the merged mosaic is then demosaiced once (float): bilinear for
calibration, gradient-corrected (Malvar, He and Cutler 2004) for the rectified images.
Units: digital numbers above black at nominal exposure factor 1, i.e. at the reference level
(footage.reference_level; level 0 of a ladder that starts at factor 1): "reference DN".
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .footage import Sensor

# A level is "noise-dominated" for a pixel below this fraction of the range when a longer
# exposure of the same pixel is unclipped (its relative noise is then at least 4x larger).
NOISE_FLOOR_FRACTION = 0.01
# Stay this far below the white level: the top codes are where a real sensor turns nonlinear.
CLIP_MARGIN_FRACTION = 0.005


def bayer_masks(height: int, width: int, pattern: str = "RGGB") -> np.ndarray:
    """(3, H, W) float32 masks of the R, G, B sites of a Bayer mosaic; `pattern` names the
    colours of the top-left 2 x 2 pixels row by row (RGGB, BGGR, GRBG, GBRG)."""
    m = np.zeros((3, height, width), np.float32)
    for k, colour in enumerate(pattern):
        m["RGB".index(colour), k // 2::2, k % 2::2] = 1
    return m


_KERNEL_RB = np.array([[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]], np.float32)
_KERNEL_G = np.array([[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]], np.float32)


def demosaic_float(mosaic: np.ndarray, weights: np.ndarray | None = None,
                   pattern: str = "RGGB") -> tuple[np.ndarray, np.ndarray]:
    """Bilinear demosaicing of a float Bayer mosaic: (H, W, 3) image and (H, W, 3) validity.

    `weights` (H, W) in [0, 1] marks usable raw pixels (0: clipped or missing); each output
    value is the normalised weighted average of the same-colour neighbours, and its validity
    the fraction of neighbour weight that was usable (1 where none was lost).
    """
    h, w = mosaic.shape
    masks = bayer_masks(h, w, pattern)
    if weights is None:
        weights = np.ones((h, w), np.float32)
    out = np.empty((h, w, 3), np.float32)
    valid = np.empty((h, w, 3), np.float32)
    for c, kernel in ((0, _KERNEL_RB), (1, _KERNEL_G), (2, _KERNEL_RB)):
        site = masks[c]
        num = cv2.filter2D(mosaic * site * weights, -1, kernel, borderType=cv2.BORDER_REFLECT)
        den = cv2.filter2D(site * weights, -1, kernel, borderType=cv2.BORDER_REFLECT)
        full = cv2.filter2D(site, -1, kernel, borderType=cv2.BORDER_REFLECT)
        out[:, :, c] = num / np.maximum(den, 1e-12)
        valid[:, :, c] = np.where(full > 0, den / full, 0)
    return out, valid


# Malvar, He & Cutler (2004), "High-quality linear interpolation for demosaicing of
# Bayer-patterned colour images": the bilinear estimate corrected by the Laplacian of the
# colour the site did record (all /8). A 75-degree view's mirror highlight on scratched car
# paint is sharp detail in every channel at once, which bilinear blurs across two pixels.
_G_AT_RB = np.array([[0, 0, -1, 0, 0], [0, 0, 2, 0, 0], [-1, 2, 4, 2, -1], [0, 0, 2, 0, 0],
                     [0, 0, -1, 0, 0]], np.float32) / 8
# red (blue) at a green site whose row holds red (blue): its colour neighbours are left and right
_RB_AT_G_IN_ROW = np.array([[0, 0, 0.5, 0, 0], [0, -1, 0, -1, 0], [-1, 4, 5, 4, -1], [0, -1, 0, -1, 0],
                            [0, 0, 0.5, 0, 0]], np.float32) / 8
_RB_AT_G_IN_COLUMN = np.ascontiguousarray(_RB_AT_G_IN_ROW.T)
_RB_AT_BR = np.array([[0, 0, -1.5, 0, 0], [0, 2, 0, 2, 0], [-1.5, 0, 6, 0, -1.5], [0, 2, 0, 2, 0],
                      [0, 0, -1.5, 0, 0]], np.float32) / 8


def demosaic_gradient_corrected(mosaic: np.ndarray, weights: np.ndarray | None = None,
                                pattern: str = "RGGB") -> tuple[np.ndarray, np.ndarray]:
    """Malvar-He-Cutler demosaicing of a float Bayer mosaic: (H, W, 3) image and validity as
    demosaic_float's. Linear (noise stays unbiased, HDR values stay in their units); where a
    5 x 5 neighbourhood holds an unusable pixel (clipped at every level) the value is
    demosaic_float's normalised bilinear one, so clipped pixels never enter."""
    h, w = mosaic.shape
    usable = None if weights is None else np.asarray(weights) >= 1
    if usable is not None and not usable.all():
        bilinear, valid = demosaic_float(mosaic, weights, pattern)
    else:  # nothing clipped: demosaic_float's validity would be 1 everywhere
        bilinear, valid = None, np.ones((h, w, 3), np.float32)
    m = np.ascontiguousarray(mosaic, np.float32)

    def filtered(kernel):
        # reflect about the edge pixel (gfedcb|abcdefgh): the mirrored sites keep their colours
        return cv2.filter2D(m, -1, kernel, borderType=cv2.BORDER_REFLECT_101)

    g_at_rb, in_row, in_column, at_br = (filtered(k) for k in (_G_AT_RB, _RB_AT_G_IN_ROW, _RB_AT_G_IN_COLUMN, _RB_AT_BR))
    out = np.empty((h, w, 3), np.float32)
    for k, colour in enumerate(pattern):  # the four sites of the 2 x 2 cell, as strided views
        site = (slice(k // 2, None, 2), slice(k % 2, None, 2))
        if colour == "G":
            in_this_row = "RGB".index(pattern[(k // 2) * 2 + 1 - k % 2])  # the other site of the row
            out[site + (1,)] = m[site]
            out[site + (in_this_row,)] = in_row[site]
            out[site + (2 - in_this_row,)] = in_column[site]
        else:
            c = "RGB".index(colour)
            out[site + (c,)] = m[site]
            out[site + (1,)] = g_at_rb[site]
            out[site + (2 - c,)] = at_br[site]
    if bilinear is not None:
        whole = cv2.erode(usable.astype(np.uint8), np.ones((5, 5), np.uint8), borderType=cv2.BORDER_REFLECT) > 0
        out = np.where(whole[:, :, None], out, bilinear)
    return out, valid


@dataclass
class MergedShot:
    """One shot's HDR mosaic in reference DN above black, and which raw pixels had any usable level."""

    mosaic: np.ndarray  # (H, W) float32
    usable: np.ndarray  # (H, W) float32 in {0, 1}
    factors: np.ndarray  # (E,) exposure factors used (the reference level's is its nominal factor)
    pattern: str = "RGGB"  # the sensor's CFA

    def demosaic(self, sharp: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear, or gradient-corrected with `sharp` (the rectified images)."""
        if sharp:
            return demosaic_gradient_corrected(self.mosaic, self.usable, self.pattern)
        return demosaic_float(self.mosaic, self.usable, self.pattern)


def clip_threshold(sensor: Sensor) -> float:
    """DN above black from which a raw value counts as clipped."""
    span = sensor.white_level - sensor.black_level
    return span * (1.0 - CLIP_MARGIN_FRACTION)


def measure_exposure_factors(levels: list[np.ndarray], sensor: Sensor, regions: list[np.ndarray],
                             nominal: np.ndarray, min_mean_dn: float = 10.0) -> np.ndarray:
    """Exposure factor of each level, measured on uniform regions (the reflectance targets),
    chained level to level (ratio of the regions' summed signal) both ways from the reference
    level (footage.reference_level: nominal factor closest to 1), which keeps its nominal factor.

    A region takes part in a pair of levels when it is wholly unclipped in both and its mean in
    the shorter one is above `min_mean_dn`. The choice is made per region, never per pixel:
    selecting pixels by their noisy values would bias the ratio. Where no region qualifies the
    nominal ratio is used. levels: (E) mosaics in DN above black; regions: boolean masks or
    flat pixel indices (faster for many small regions)."""
    clip = clip_threshold(sensor)
    from .footage import reference_level

    nominal = np.asarray(nominal, dtype=np.float64)
    ref = reference_level(nominal)
    factors = np.ones(len(levels))
    factors[ref] = nominal[ref]
    # every region's pixels gathered once per level, reduced per region (52 regions one by one
    # cost 5 x the rest of the measurement)
    indices = [np.flatnonzero(r) if r.dtype == bool else np.asarray(r, dtype=np.int64) for r in regions]
    indices = [i for i in indices if i.size]
    sizes = np.array([i.size for i in indices], dtype=np.int64)
    starts = np.cumsum(sizes) - sizes
    flat = np.concatenate(indices) if indices else np.zeros(0, np.int64)
    stats = []
    for level in levels:
        v = np.asarray(level).ravel()[flat].astype(np.float64)
        # (no region: empty statistics, so every pair takes the nominal ratio below)
        stats.append((np.maximum.reduceat(v, starts), np.add.reduceat(v, starts)) if indices else (v, v))
    def ratio(k):  # level k over level k - 1
        (lo_max, lo_sum), (hi_max, hi_sum) = stats[k - 1], stats[k]
        ok = (hi_max < clip) & (lo_max < clip) & (lo_sum / sizes > min_mean_dn)
        return hi_sum[ok].sum() / lo_sum[ok].sum() if ok.any() and lo_sum[ok].sum() > 0 else nominal[k] / nominal[k - 1]

    for k in range(ref + 1, len(levels)):
        factors[k] = factors[k - 1] * ratio(k)
    for k in range(ref - 1, -1, -1):
        factors[k] = factors[k + 1] / ratio(k + 1)
    return factors


def merge_bracket(levels: list[np.ndarray], sensor: Sensor, factors: np.ndarray, iso=None) -> MergedShot:
    """HDR-merge a bracket of mosaics (DN above black, darkest level first).

    Per raw pixel, each unclipped level estimates value / factor; levels are weighted by their
    factor, and a level below the noise floor is dropped wherever a longer unclipped level
    exists. When the sensor has a noise model and the levels' ISO is given, that merge only
    sets the signal at which the levels are then weighted by their inverse variance. A pixel
    clipped at every level keeps the darkest level's (clipped) value and is marked unusable.
    """
    clip = np.float32(clip_threshold(sensor))
    floor = np.float32(NOISE_FLOOR_FRACTION * (sensor.white_level - sensor.black_level))
    # float32 throughout (a merged value has 24 bits; the raws have at most 16) and in place:
    # the merge runs on every pixel of every shot, and float64 temporaries made it cost more
    # than decoding the raws (bench/bench_rectify.py)
    levels = [np.asarray(lv, dtype=np.float32) for lv in levels]
    shape = levels[0].shape
    num = np.zeros(shape, np.float32)
    den = np.zeros(shape, np.float32)
    unclipped = [lv < clip for lv in levels]
    longer_ok = np.zeros(shape, bool)
    use = np.empty(shape, bool)
    for k in range(len(levels) - 1, -1, -1):
        # weighted by its factor, a level adds factor * (value / factor) = value to the sum
        np.less(levels[k], floor, out=use)
        use &= longer_ok
        np.logical_not(use, out=use)
        use &= unclipped[k]
        np.add(num, levels[k], out=num, where=use)
        np.add(den, np.float32(factors[k]), out=den, where=use)
        longer_ok |= unclipped[k]
    usable = den > 0
    np.divide(num, den, out=num, where=usable)
    merged = np.where(usable, num, levels[0] / np.float32(factors[0]))
    if iso is not None and sensor.dn_per_electron is not None and usable.any():
        merged = _inverse_variance(levels, sensor, np.asarray(factors, float), np.asarray(iso, float), merged,
                                   unclipped, usable)
    return MergedShot(merged.astype(np.float32, copy=False), usable.astype(np.float32),
                      np.asarray(factors, dtype=np.float64), sensor.cfa)


def _inverse_variance(levels, sensor: Sensor, factors, iso, first, unclipped, usable) -> np.ndarray:
    """Every unclipped level weighted by the inverse of its variance in reference units, from the
    sensor's noise model at the first merge's value (not at each level's own noisy value, which
    would bias the weights): shot noise g * DN, read noise (g * R)^2 and ADC noise A^2 in DN at
    the level's gain g. A dark pixel then takes its short levels too, each by how little it
    knows, instead of only the longest one above the noise floor."""
    x = np.maximum(first, np.float32(0.0))
    num = np.zeros(x.shape, np.float32)
    den = np.zeros(x.shape, np.float32)
    w = np.empty(x.shape, np.float32)
    term = np.empty(x.shape, np.float32)
    for k, level in enumerate(levels):
        g = sensor.dn_per_electron * iso[k] / 100.0
        f = np.float32(factors[k])
        # weight f^2 / var on the value level / f: the sums take (f / var) * level and (f / var) * f
        np.multiply(x, np.float32(g * factors[k]), out=w)
        w += np.float32((g * sensor.read_noise_e) ** 2 + sensor.adc_noise_dn ** 2)
        np.divide(f, w, out=w)
        w *= unclipped[k]
        np.multiply(w, level, out=term)
        num += term
        w *= f
        den += w
    np.divide(num, den, out=num, where=den > 0)
    return np.where(usable, num, first)
