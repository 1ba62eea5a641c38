"""Per-texel time warping between two measured aging steps: each texel changes when it changes.

Linear interpolation fades every texel at the same pace (a new scratch as a ghost, rust as a
veil). Here each texel gets, per interval between neighbouring steps, an onset (the fraction
of the interval at which it is half-way between its two measured states) and a transition
width; its weight toward the later step at interval fraction tau is

    w = clip((tau - lo) / (hi - lo), 0, 1)

clipped to the interval: the ramp runs from lo = max(0, onset - width/2) to
hi = min(1, onset + width/2), so every texel is exactly at its measured state at both ends,
and onset 1/2 with width 1 is exactly linear (what texels that do not change keep).

Estimated from the two steps alone, from how aging spreads:
- texels whose appearance changed markedly (Otsu threshold on the per-texel change, never
  below the noise floor; where one lump of change covers nearly the whole plate, the
  minimum-error split below it) are split into connected regions; samples that were not measured
  (clipped at every exposure for part of the sample: `unmeasured`) are left out, since their
  values are the compression's fill-in and change everywhere;
- a region next to texels that already look like its end state grows out of them: a
  front moving at a uniform pace, onset = d_new / (d_new + d_old), the distances to the
  nearest texel already in the new state and the nearest texel still in the old one;
- a region with no such neighbour nucleated inside the interval: it grows from its core,
  onset = (1 - d_old / rho_max)^(1 / NUCLEUS_GROWTH) (the widest nucleus started at the
  interval's beginning, all growing alike, fast at first);
- a thin region (nearly every texel at most two texels from its border: scratches, crossings
  allowed) appears scratch by scratch, the most weathered first: onsets in the order of how
  broad each texel's change is, half an even pace and half the pace of that broadness (its median over the samples,
  less each sample's noise, against its RMS, so whatever share of the texel the groove covers;
  averaged over its 3 x 3 scratch neighbours), since a groove that appeared early has been
  marred by more washes and scatters light everywhere, where a fresh one mostly takes the
  clear coat's highlight away. Per texel, not per region: scratches that cross or run side by
  side form one region but appeared apart. A thin region stays scratches where it runs along
  old ones.
- fronts and nuclei are then ordered by how far each texel has matured by the later step as
  well (order_by_maturity): texels that turned first have aged most since;
- each region's support (its cues' agreement, or a scratch order's split-half reliability)
  moves its ramps toward linear where it falls below FULL_SUPPORT.
Widths: fronts and nuclei the time they take to cross the edge blur of a texel (EDGE_TEXELS),
but at least FRONT_WIDTH of the interval; scratches SCRATCH_WIDTH widened by how uncertain the
interval's pace is, given how few scratches it has (scratch_width). Both hedge where the estimate
is least sure; `sharpness` divides them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..format.interp import ramp_weight

EDGE_TEXELS = 1.5  # how many texels an aging edge is blurred over (texel footprint)
# A front's or nucleus's ramp spans at least this share of the interval: when it passes a texel
# is uncertain (fronts slow down or speed up, nuclei start at unknown times), and a ramp that
# hedges beats a hard edge in the wrong place. Over 25 hold-outs (docs/compression.md) a
# minimum of 0.3 / 0.5 / 0.7 lost to linear on PSNR in 6 / 2 / 0; a width in texels (6 / front
# travel) instead made a coarse package's warp nearly linear.
FRONT_WIDTH = 0.7
MIN_WIDTH = 0.04
# Nuclei grow as (t - t0)^alpha, fast at first: growth that diffusion limits slows as the
# square root of time (the parabolic law of oxide growth). A prior, not fitted: the simulator's
# rust grows with 0.7. On rust's first interval (nuclei on a clean plate) uniform growth (1) lost
# to linear on PSNR in 3 of 5 hold-outs (by up to 0.2 dB); 0.5 wins all 5 (docs/compression.md)
NUCLEUS_GROWTH = 0.5
STRIP_BYTES = 8 << 20  # of one step's samples (float64) held at once
WORKING_BYTES_PER_TEXEL = 120  # the scalar maps estimate_interval keeps for the whole sample
NOISE_FACTOR = 4.0
MATURITY_WINDOW = 3  # texels over which maturity is averaged (5: tuning median +2.20 against +2.29 dB)
UNCHANGED_SHARE = 0.1  # the least-changed share of texels taken for the noise floor
# A region's cues for when its texels turned must agree this well (rank correlation of the
# geometric and the maturity order, order_by_maturity; split-half reliability of a scratch
# order) for its ramps to stand; below, they move toward linear in proportion, and cues that do
# not agree at all give linear. Chosen on the tuning set (bench/holdout.py --seeds tuning, 48
# hold-outs): 0.5 / 0.7 / 0.9 lost to linear in 1 / 0 / 0 (worst -0.67 / +0.01 / +0.24 dB),
# median gain +2.47 / +2.43 / +2.30 dB
FULL_SUPPORT = 0.7
THIN_TEXELS = 2.0  # regions (nearly) everywhere at most this far from their border are scratches
DEEP_SHARE = 0.1  # share of a thin region's texels that may lie deeper (where scratches cross)
# A scratch's ramp, as a share of the interval: the weathering order is right for about four
# texels in five (state accuracy 75-94 % on the simulator), and where it is wrong an abrupt
# change costs the whole difference squared against linear's quarter; a ramp over 30 % of the
# interval hedges the middle of the order (the least width: scratch_width adds the pace's
# uncertainty). Sharpness 7.5 makes the narrowest abrupt (MIN_WIDTH).
SCRATCH_WIDTH = 0.3
COHERENT_SHARE = 0.5  # of a change without two clear groups that must be solid regions to count
MIN_SEPARATION = 0.8  # Otsu's between-class share of variance needed to call a change distinct (a
# unimodal spread splits at about 2/pi = 0.64: a normal distribution at its median)


@dataclass
class IntervalWarp:
    onset: np.ndarray  # (H, W) fraction of the interval
    width: np.ndarray  # (H, W) fraction of the interval, in (0, 1]
    changed: np.ndarray  # (H, W) bool: texels that change distinctly in this interval
    kinds: dict  # how many regions of each kind: front, nucleus, scratch
    support: np.ndarray  # (H, W) in [0, 1]: each region's support (its cues' agreement; 1 where unchanged)

    def weight(self, tau: float, sharpness: float = 1.0) -> np.ndarray:
        """(H, W) weight of the later step at interval fraction tau."""
        return ramp_weight(tau, self.onset, self.width, self.changed.astype(np.float64), sharpness)

    def maps(self) -> np.ndarray:
        """(H, W, 3) float32 onset, width, changed: what a package stores per interval."""
        return np.stack([self.onset, self.width, self.changed], -1).astype(np.float32)


def change_magnitude(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) RMS difference over the samples (H, W, N) of two steps."""
    return np.sqrt(np.mean((np.asarray(b, np.float64) - np.asarray(a, np.float64)) ** 2, axis=-1))


def otsu_threshold(values: np.ndarray, bins: int = 256) -> tuple[float, float]:
    """(threshold, separation): Otsu's threshold of `values` and the share of their variance
    that the two classes explain (near 1: two distinct groups; small: one spread)."""
    v = values.ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 1e-12 * max(1.0, abs(hi)):
        return hi, 0.0
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    p = hist / hist.sum()
    centres = 0.5 * (edges[1:] + edges[:-1])
    w0 = np.cumsum(p)
    m0 = np.cumsum(p * centres)
    total_mean = m0[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (total_mean * w0 - m0) ** 2 / (w0 * (1 - w0))
    between = np.nan_to_num(between[:-1])
    i = int(np.argmax(between))
    var = float(v.var())
    return float(edges[i + 1]), float(between[i] / var) if var > 0 else 0.0


def minimum_error_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Kittler and Illingworth's minimum-error threshold of `values`: the split that best fits
    two normal classes of their own sizes and spreads. Where one class is a broad lump and the
    other a small tight group (nearly the whole plate changed), it splits between them; Otsu's
    equal-variance criterion splits the lump at its middle instead."""
    v = values.ravel()
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 1e-12 * max(1.0, abs(hi)):
        return hi
    hist, edges = np.histogram(v, bins=bins, range=(lo, hi))
    p = hist / hist.sum()
    centres = 0.5 * (edges[1:] + edges[:-1])
    floor = (edges[1] - edges[0]) ** 2  # a class's variance is at least a bin's: no zero spread
    w0, m0, s0 = np.cumsum(p), np.cumsum(p * centres), np.cumsum(p * centres ** 2)
    w1, m1, s1 = 1 - w0, m0[-1] - m0, s0[-1] - s0
    with np.errstate(divide="ignore", invalid="ignore"):
        var0 = np.maximum(s0 / w0 - (m0 / w0) ** 2, floor)
        var1 = np.maximum(s1 / w1 - (m1 / w1) ** 2, floor)
        cost = w0 * np.log(var0) + w1 * np.log(var1) - 2 * (w0 * np.log(w0) + w1 * np.log(w1))
    cost = np.where((w0 > 0) & (w1 > 0), cost, np.inf)[:-1]
    return float(edges[int(np.argmin(cost)) + 1])


def _coherent(mask: np.ndarray) -> bool:
    """Whether most of `mask` is in solid regions: it survives a 3 x 3 opening (wrapping), which
    noise split at a threshold inside its own spread (speckle) does not."""
    from scipy import ndimage

    if not mask.any():
        return False
    padded = np.pad(mask, 2, mode="wrap")
    opened = ndimage.binary_opening(padded, structure=np.ones((3, 3)))[2:-2, 2:-2]
    return float(opened.sum()) >= COHERENT_SHARE * float(mask.sum())


def change_threshold(change: np.ndarray) -> tuple[float, float]:
    """(threshold, otsu): the per-texel change (H, W) above which a texel changes distinctly,
    and Otsu's split of the change. The threshold is Otsu's split, but never below 4 x the
    change of the least-changed tenth of Otsu's lower class (the noise floor), so that noise
    alone changes nothing; where one lump of change covers nearly the whole plate, the
    minimum-error split below it, or -inf (every texel changed)."""
    otsu, separation = otsu_threshold(change)
    # the least-changed tenth of Otsu's lower class: of the whole sample, where more than nine
    # texels in ten changed, that tenth had changed and the floor rose above every change
    floor = NOISE_FACTOR * float(np.quantile(change[change <= otsu], UNCHANGED_SHARE))
    if separation < MIN_SEPARATION and _coherent(change > otsu):
        # no two clear groups, but Otsu's upper class is whole regions, not speckle: a change
        # over most of the sample (rust spreading everywhere while its first spots mature), where
        # the least-changed tenth is no noise floor. Otsu cuts one lump of change at its middle
        # (rust over 99 % of a plate looked like thin strips of change, taken for scratches in
        # the wrong order, around half of it: tuning seed 1, rust 0 -> 70 min, -3.3 dB against
        # linear). The minimum-error split finds a small group of texels apart from the lump,
        # below it: where that group is under a tenth of the sample (the share the noise floor
        # assumes unchanged), those are the unchanged ones. Where it splits above Otsu's, there
        # is no such group, only the lump: every texel changed, and nothing tells when (linear)
        split = minimum_error_threshold(change)
        if split >= otsu:
            return -np.inf, otsu
        return (split if np.mean(change <= split) <= UNCHANGED_SHARE else otsu), otsu
    # (an earlier rule fell back to the noise floor alone whenever Otsu's two groups were not
    # crisp; with capture noise that took in every texel next to a scratch: the demo's car paint
    # found 45 % of its texels changing instead of 21 %)
    return max(otsu, floor), otsu


def _typical_change(a, b, strips, changed: np.ndarray, half=None) -> np.ndarray:
    """(H, W) the typical change over the samples, to set against the RMS one: how broad a
    change is (seen from every direction, as a marred groove's scattering, or only in a few
    mirror configurations, as a clear coat's highlight gone), whatever share of the texel it
    covers. Less each sample's noise (its mean change over the unchanged texels): noise would
    make a faint change look broad. Two more passes over the steps: only scratches need it.
    half: 0 or 1 for the even or odd samples only (a split-half check), None for all."""
    pick = slice(None) if half is None else slice(half, None, 2)
    diff = lambda r0, r1: np.abs(np.asarray(b[r0:r1], np.float64)[..., pick]  # noqa: E731
                                 - np.asarray(a[r0:r1], np.float64)[..., pick])
    noise = 0.0
    for r0, r1 in strips:
        noise = noise + diff(r0, r1)[~changed[r0:r1]].sum(axis=0)
    noise = noise / max(1, int((~changed).sum()))
    return np.concatenate([np.median(np.maximum(diff(r0, r1) - noise, 0.0), axis=-1) for r0, r1 in strips])


def _scratch_broadness(a, b, strips, changed, change, m, half=None) -> np.ndarray:
    """How broad each scratch texel's change is (its typical over its RMS change), averaged over
    its 3 x 3 scratch neighbours (one texel's median is noisy): (count of m,)."""
    from scipy import ndimage

    if half is not None:
        pick = slice(half, None, 2)
        change = np.concatenate([change_magnitude(np.asarray(a[r0:r1])[..., pick], np.asarray(b[r0:r1])[..., pick])
                                 for r0, r1 in strips])
    broad = _typical_change(a, b, strips, changed, half) / np.maximum(change, 1e-12)
    num = ndimage.uniform_filter(np.where(m, broad, 0.0), 3, mode="wrap")
    den = ndimage.uniform_filter(m.astype(np.float64), 3, mode="wrap")
    return num[m] / np.maximum(den[m], 1e-12)


def estimate_interval(a: np.ndarray, b: np.ndarray) -> IntervalWarp:
    """The warp of the interval from step samples a to b, each (H, W, N) (N: values of the
    texel over views, lights and channels, the same for both)."""
    from scipy import ndimage

    h, w = a.shape[:2]
    onset = np.full((h, w), 0.5)
    width = np.ones((h, w))
    # a and b are read a strip of rows at a time (they may be lazy: LazyStep); everything
    # held for the whole sample is a few scalars per texel
    rows = max(1, STRIP_BYTES // max(1, w * a.shape[2] * 8))
    strips = [(r0, min(h, r0 + rows)) for r0 in range(0, h, rows)]
    change = np.concatenate([change_magnitude(a[r0:r1], b[r0:r1]) for r0, r1 in strips])
    threshold, otsu = change_threshold(change)
    changed = change > threshold
    kinds = {"front": 0, "nucleus": 0, "scratch": 0}
    if not changed.any() or changed.all():
        return IntervalWarp(onset, width, np.zeros((h, w), bool), kinds, np.ones((h, w)))
    # unchanged texels that already look like the changed ones' end state are where it spreads from
    new_sum, old_sum = 0.0, 0.0
    for r0, r1 in strips:
        m = changed[r0:r1]
        new_sum = new_sum + np.asarray(b[r0:r1], np.float64)[m].sum(axis=0)
        old_sum = old_sum + np.asarray(a[r0:r1], np.float64)[m].sum(axis=0)
    new_centre, old_centre = new_sum / changed.sum(), old_sum / changed.sum()
    still = ~changed
    # (within the change threshold of the end state: nearer to it than to the start is not enough)
    to_new = np.concatenate([np.sqrt(np.mean((np.asarray(a[r0:r1], np.float64) - new_centre) ** 2, axis=-1))
                             for r0, r1 in strips])
    to_old = np.concatenate([np.sqrt(np.mean((np.asarray(a[r0:r1], np.float64) - old_centre) ** 2, axis=-1))
                             for r0, r1 in strips])
    # (the tolerance is never below Otsu's split: where the minimum-error split took in more
    # texels as changed, what counts as already in the end state stays as it was)
    tolerance = max(threshold, otsu)
    source = still & (to_new < to_old) & (to_new < tolerance)
    old = still & ~source
    far = float(h + w)
    d_new = ndimage.distance_transform_edt(~source) if source.any() else np.full((h, w), np.inf)
    d_old = ndimage.distance_transform_edt(~old) if old.any() else np.full((h, w), far)
    labels, count = ndimage.label(changed, structure=np.ones((3, 3)))
    # per-region reductions in one pass each (a mask per region would cost regions x texels)
    index = np.arange(1, count + 1)
    radius = np.asarray(ndimage.maximum(d_old, labels, index))
    # thin: (nearly) every texel within THIN_TEXELS of the region's border; where scratches
    # cross, a few texels lie deeper, and they do not make a scratch network a blob
    thin_shape = np.asarray(ndimage.mean(d_old > THIN_TEXELS, labels, index)) <= DEEP_SHARE
    # a thin region is scratches even where it runs along old ones: a ring of rust thin enough
    # to pass for one moves at most two texels, where the timing of a front matters little
    is_front = (np.asarray(ndimage.minimum(d_new, labels, index)) <= 1.5) & ~thin_shape
    is_thin = ~is_front & thin_shape
    is_nucleus = ~is_front & ~is_thin
    rho_max = float(radius[is_nucleus].max()) if is_nucleus.any() else 1.0
    region = lambda per_region: np.concatenate([[0], per_region])[labels]  # noqa: E731  (a value per texel)
    m = region(is_front).astype(bool)
    if m.any():
        dn, do = d_new[m], d_old[m]
        total = dn + do
        dn_max = region(np.asarray(ndimage.maximum(d_new, labels, index)))[m]
        onset[m] = np.clip(np.where(np.isfinite(do) & (do < far), dn / total, dn / dn_max), 0.0, 1.0)
        width[m] = np.clip(EDGE_TEXELS / total, FRONT_WIDTH, 1.0)
    m = region(is_nucleus).astype(bool)
    # a nucleus reaches the share f of its final radius at interval fraction f^(1 / alpha)
    onset[m] = np.clip(1.0 - d_old[m] / rho_max, 0.0, 1.0) ** (1.0 / NUCLEUS_GROWTH)
    width[m] = np.clip(EDGE_TEXELS / rho_max, FRONT_WIDTH, 1.0)
    # scratches one by one, the most weathered first, at onsets spread evenly over the interval
    thin = np.flatnonzero(is_thin)
    if len(thin):
        m = region(is_thin).astype(bool)
        smooth = _scratch_broadness(a, b, strips, changed, change, m)
        rank = np.empty(len(smooth))
        rank[np.argsort(-smooth, kind="stable")] = np.arange(len(smooth))
        # half-way between an even pace (the rank) and the pace the weathering itself suggests
        # (broadness scaled between its 5th and 95th percentiles): scratches of random lengths
        # do not appear at an even pace. On the tuning set's 24 car-paint hold-outs the rank
        # alone / the value alone / their mean gained a median +3.52 / +2.32 / +3.63 dB
        lo, hi = np.percentile(smooth, [5, 95])
        by_value = np.clip((hi - smooth) / max(hi - lo, 1e-12), 0.0, 1.0)
        onset[m] = 0.5 * ((rank + 0.5) / len(smooth) + by_value)
        width[m] = scratch_width(change, labels, thin + 1)
        # the order's split-half reliability: the same order from the even and from the odd
        # samples (Spearman-Brown of their rank correlation); an order that noise sets is no order
        halves = [_ranks(-_scratch_broadness(a, b, strips, changed, change, m, half)) for half in (0, 1)]
        r = float(np.corrcoef(*halves)[0, 1]) if len(smooth) > 3 and min(map(np.std, halves)) > 0 else 0.0
        scratch_support = max(0.0, 2 * r / (1 + r)) if r > -1 else 0.0
    kinds.update(front=int(is_front.sum()), nucleus=int(is_nucleus.sum()), scratch=len(thin))
    support = np.ones((h, w))
    if len(thin):
        support[m] = scratch_support
    timed = np.flatnonzero(is_front | is_nucleus) + 1
    if len(timed):
        onset, timed_support = order_by_maturity(b, strips, labels, timed, onset, d_old)
        support = np.minimum(support, timed_support)
    # a region's ramps move toward linear (onset 1/2, width 1) as its cues disagree, so that
    # where neither can be trusted a wrong guess costs no more than the cross-fade
    trust = np.clip(support / FULL_SUPPORT, 0.0, 1.0)
    onset = trust * onset + (1 - trust) * 0.5
    width = trust * width + (1 - trust) * 1.0
    return IntervalWarp(onset, width, changed, kinds, support)


def scratch_width(change: np.ndarray, labels: np.ndarray, scratch_labels: np.ndarray) -> float:
    """The ramp width of an interval's scratches: the order's hedge (SCRATCH_WIDTH) and the
    pace's, added as the spreads of two independent timing errors.

    Two steps show which scratches appeared between them, not when: if the interval's scratch
    regions are independent events at uniform random times, the share of their squared change
    in place by interval fraction tau has variance tau (1 - tau) / n, where n is the number of
    regions, weighted by their squared change ((sum E)^2 / sum E^2, E a region's summed squared
    change). A texel at rank r in the order has turned by tau with probability
    Phi((tau - r) / sigma), sigma = sqrt(tau (1 - tau) / n), at most at tau = 1/2; the ramp with
    that slope at its middle is sigma sqrt(2 pi) wide. Few scratches (or one long one among short
    ones) give wide ramps, many give SCRATCH_WIDTH. Regions where scratches cross count as one,
    which hedges more. Derived, not tuned: no width or count in it was chosen on a hold-out."""
    from scipy import ndimage

    energy = np.asarray(ndimage.sum(change**2, labels, scratch_labels), np.float64)
    if energy.sum() <= 0:
        return 1.0
    regions = float(energy.sum() ** 2 / np.sum(energy**2))
    pace = np.sqrt(2 * np.pi * 0.25 / regions)
    return float(min(1.0, np.hypot(SCRATCH_WIDTH, pace)))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks of x scaled to [0, 1], ties sharing their mean rank."""
    from scipy.stats import rankdata

    return (rankdata(x) - 1) / max(1, len(x) - 1)


def order_by_maturity(b, strips, labels, timed, onset, d_old):
    """(onset, support): the onsets of the timed regions (labels `timed`: fronts and nuclei)
    reordered by both cues, and per texel its region's support, the rank correlation of the
    geometric order with the maturity order (1 outside timed regions).

    Aging goes on after a texel turns (rust darkens and pits, a groove weathers), so the
    texels that turned first have matured most by the later step. Which texels turned last is
    known: the changed texels at the border with texels still in the old state (within 1.5
    texels). A texel's maturity is how far its end state lies from theirs along the offset of
    the timed texels' mean end state, averaged over its 3 x 3 timed neighbours (a texel's own
    end state carries its texture too). Each region keeps the distribution of its geometric
    onsets (their timing: fronts at a uniform pace, nuclei under the square-root prior) and
    takes its order from the mean of the two ranks. A strip of rows of b at a time."""
    from scipy import ndimage

    support = np.ones(onset.shape)
    region = np.isin(labels, timed)
    last = region & (d_old <= 1.5)
    if last.sum() < 3 or last.sum() == region.sum():
        return onset, support  # no border with the old state to tell the fresh end state by
    region_sum, last_sum = 0.0, 0.0
    for r0, r1 in strips:
        x = np.asarray(b[r0:r1], np.float64)
        region_sum = region_sum + x[region[r0:r1]].sum(axis=0)
        last_sum = last_sum + x[last[r0:r1]].sum(axis=0)
    fresh = last_sum / last.sum()
    axis = region_sum / region.sum() - fresh
    if not np.any(axis):
        return onset, support
    maturity = np.concatenate([(np.asarray(b[r0:r1], np.float64) - fresh) @ axis for r0, r1 in strips])
    num = ndimage.uniform_filter(np.where(region, maturity, 0.0), MATURITY_WINDOW, mode="wrap")
    den = ndimage.uniform_filter(region.astype(np.float64), MATURITY_WINDOW, mode="wrap")
    maturity = (num / np.maximum(den, 1e-12)).ravel()
    onset, support = onset.copy(), support.ravel()
    flat_onset, flat_labels = onset.ravel(), labels.ravel()
    order = np.argsort(flat_labels, kind="stable")
    starts = np.searchsorted(flat_labels[order], timed, side="left")
    ends = np.searchsorted(flat_labels[order], timed, side="right")
    for r0, r1 in zip(starts, ends):
        idx = order[r0:r1]
        if len(idx) < 4:
            continue  # too few texels to rank
        geometric, mature = flat_onset[idx], maturity[idx]
        if np.ptp(mature) <= 1e-9 * max(1.0, float(np.abs(mature).max())):
            continue  # the end state is the same everywhere: no maturity to check the geometry by
        g, m = _ranks(geometric), _ranks(-mature)
        rho = float(np.corrcoef(g, m)[0, 1]) if np.std(g) > 0 and np.std(m) > 0 else 0.0
        support[idx] = max(0.0, rho)
        flat_onset[idx[np.argsort(g + m, kind="stable")]] = np.sort(geometric)
    return onset, support.reshape(onset.shape)


def blend(a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(H, W, ...) values between steps a and b with per-texel weights (H, W) of b."""
    w = weight.reshape(weight.shape + (1,) * (a.ndim - 2))
    return (1 - w) * a + w * b


SAMPLE_COLUMNS = 256  # (view, light) pairs per channel that describe a texel's appearance


def sample_columns(views: int, lights: int, seed: int = 0) -> np.ndarray:
    """A fixed random subset of flat (view * L + light) columns, the same for every step."""
    total = views * lights
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(total, size=min(SAMPLE_COLUMNS, total), replace=False))


def _reconstruct(f, rows: slice, columns: np.ndarray) -> np.ndarray:
    """(rows, W, columns) float64 values of one channel's factors at flat columns."""
    spatial = f.spatial[rows]
    r, w, c = spatial.shape
    scaled = spatial.reshape(r * w, c).astype(np.float64) * f.singular_values
    ang = f.angular.reshape(-1, c)[columns].astype(np.float64)
    return (scaled @ ang.T + f.mean.reshape(-1)[columns]).reshape(r, w, -1)


def step_values(channel_factors, columns: np.ndarray) -> np.ndarray:
    """(H, W, columns, channels) float64: one step's reconstructed values at flat columns,
    from its ChannelFactors (one per channel)."""
    return np.stack([_reconstruct(f, slice(None), columns) for f in channel_factors], axis=-1)


class LazyStep:
    """A step's samples (H, W, columns x channels), reconstructed from its factors a strip of
    rows at a time when sliced (`step[r0:r1]`): at 768 x 768 texels the whole would be GBs."""

    def __init__(self, channel_factors, columns: np.ndarray):
        self.factors = channel_factors
        self.columns = columns
        h, w, _ = channel_factors[0].spatial.shape
        self.shape = (h, w, len(columns) * len(channel_factors))

    def __getitem__(self, rows: slice) -> np.ndarray:
        return np.concatenate([_reconstruct(f, rows, self.columns) for f in self.factors], axis=-1)


def estimate_warps(factors, seed: int = 0, unmeasured=()) -> list[np.ndarray]:
    """(H, W, 3) maps (onset, width, changed) for every interval of a package's factors
    ([step][channel] ChannelFactors), estimated from the compressed steps themselves, so the
    warp follows exactly what a renderer shows; `unmeasured` flat (view * L + light) columns
    are left out. Memory: a few scalars per texel, plus two strips of rows (LazyStep)."""
    v, l = factors[0][0].angular.shape[:2]
    columns = measured_columns(sample_columns(v, l, seed), unmeasured)
    steps = [LazyStep(per_channel, columns) for per_channel in factors]
    return [estimate_interval(a, b).maps() for a, b in zip(steps, steps[1:])]


def measured_columns(columns: np.ndarray, unmeasured) -> np.ndarray:
    """`columns` less the unmeasured ones (all of them if none would be left)."""
    kept = np.setdiff1d(columns, np.asarray(unmeasured, dtype=np.int64))
    return kept if len(kept) else columns
