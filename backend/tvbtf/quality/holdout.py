"""`tvbtf eval SOURCE --holdout K`: how well each interpolation mode predicts a measured step.

Step K (not the first or last) is left out; its neighbours K-1 and K+1 predict it at its own
age, once fading every texel at the same pace (linear) and once with the per-texel time warp
that `tvbtf.compression.warp` estimates from those two neighbours alone. Each prediction is compared
with the measured step K:
- psnr_db and ssim on frontal views: the view nearest the normal under up to eight lights
  spread over the dome (PSNR over all of them, peak = the brightest measured value; SSIM on
  their luminance, Gaussian window sigma 1.5, averaged);
- state_accuracy: over the texels that change distinctly between K-1 and K+1, the fraction
  whose state at K (past half-way to their K+1 appearance, or not) is predicted right.

The report also gives the regions the warp found (front, nucleus, scratch) and their support
(`support`: mean and least over the changing texels; below compression.warp.FULL_SUPPORT the
ramps were moved toward linear). SOURCE is a package (its decoded steps are the data) or
simulated footage (its ground truth).
The warp leaves out the package's unmeasured columns, as compress does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..format.errors import TvbtfError
from ..compression.warp import blend, estimate_interval, measured_columns, sample_columns, step_values

FRONTAL_LIGHTS = 8


def _frontal_columns(views: np.ndarray, lights: np.ndarray) -> tuple[int, list[int]]:
    """The view nearest the normal, and up to FRONTAL_LIGHTS lights spread over the dome
    (farthest-point order from the light nearest the normal)."""
    view = int(np.argmax(views[:, 2]))
    chosen = [int(np.argmax(lights[:, 2]))]
    while len(chosen) < min(FRONTAL_LIGHTS, len(lights)):
        d = np.min(np.arccos(np.clip(lights @ lights[chosen].T, -1, 1)), axis=1)
        chosen.append(int(np.argmax(d)))
    return view, chosen


class _Steps:
    """Values of a source per step at fixed (view, light) columns: (H, W, columns, 3)."""

    def __init__(self, source: Path, seed: int = 0):
        self.source = Path(source)
        if (self.source / "ground_truth" / "truth.json").is_file():
            from ..common.directions import spherical_to_vectors
            from ..acquisition.footage import load_footage
            from ..simulation.simulate import load_ground_truth

            self.truth = load_ground_truth(self.source)
            self.package = None
            footage = load_footage(self.source)
            self.ages = [s.age for s in footage.steps]
            self.unit = footage.time_unit
            cams = np.array([c.direction_deg for c in footage.cameras])
            self.views = spherical_to_vectors(cams[:, 0], cams[:, 1])
            self.lights = np.array(self.truth.truth.flash_position_m, dtype=np.float64)
            self.lights /= np.linalg.norm(self.lights, axis=1, keepdims=True)
            self.unmeasured = ()  # the ground truth is known everywhere
        else:
            from ..package.io import open_package

            self.package = open_package(self.source)
            m = self.package.manifest
            self.ages = [s.age for s in m.steps]
            self.unit = m.time_unit
            self.views, self.lights = np.asarray(m.views.vectors), np.asarray(m.lights.vectors)
            self.unmeasured = m.unmeasured_columns
        n_v, n_l = len(self.views), len(self.lights)
        sample = sample_columns(n_v, n_l, seed)
        self.frontal_view, self.frontal_lights = _frontal_columns(self.views, self.lights)
        frontal = [self.frontal_view * n_l + l for l in self.frontal_lights]
        self.columns = np.concatenate([frontal, np.setdiff1d(sample, frontal)]).astype(int)
        self.n_frontal = len(frontal)
        # which of the columns the warp is estimated from: as compress does, not unmeasured ones
        self.warp_columns = np.isin(self.columns, measured_columns(self.columns, self.unmeasured))

    def values(self, step: int) -> np.ndarray:
        n_l = len(self.lights)
        if self.package is None:
            from .evaluate import texel_area_average

            btf = self.truth.btf[step]
            cols = [texel_area_average(np.asarray(btf[c // n_l, c % n_l])) for c in self.columns]
            return np.stack(cols, axis=2).astype(np.float64)
        values = step_values([self.package.factors(step, ch) for ch in range(3)], self.columns)
        if self.package.has_analytic:  # the factors are the residual: the step is the layer plus them
            from ..shading.layer import layer_at_columns

            values = values + layer_at_columns(self.package.analytic(step), self.views, self.lights, self.columns,
                                               self.package.analytic_model)
        return values


def ssim(x: np.ndarray, y: np.ndarray, data_range: float) -> float:
    """Mean structural similarity of two (H, W) images (Wang et al. 2004; Gaussian window)."""
    import cv2

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    blur = lambda im: cv2.GaussianBlur(im, (7, 7), 1.5, borderType=cv2.BORDER_REFLECT)  # noqa: E731
    x, y = x.astype(np.float64), y.astype(np.float64)
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return float(s.mean())


def _scores(pred: np.ndarray, truth: np.ndarray, n_frontal: int, state_pred, state_true, changed) -> dict:
    p, t = pred[:, :, :n_frontal], truth[:, :, :n_frontal]
    peak = float(t.max()) if t.max() > 0 else 1.0
    mse = float(np.mean((p - t) ** 2))
    luminance = np.array([0.2126, 0.7152, 0.0722])
    ssims = [ssim(p[:, :, i] @ luminance, t[:, :, i] @ luminance, peak) for i in range(n_frontal)]
    n = int(changed.sum())
    return {"psnr_db": float(10 * np.log10(peak ** 2 / mse)) if mse > 0 else float("inf"),
            "ssim": float(np.mean(ssims)),
            "state_accuracy": float(np.mean(state_pred[changed] == state_true[changed])) if n else 1.0}


def _support_summary(warp) -> dict:
    """The regions' support (compression.warp: the agreement of a front's or nucleus's two
    cues, a scratch order's split-half reliability): the texel-weighted mean and the least
    over the changing texels."""
    s = warp.support[warp.changed] if warp.changed.any() else np.ones(1)
    return {"mean": float(s.mean()), "min": float(s.min())}


class HeldOut:
    """Step K of a source and its two neighbours at the hold-out's columns, the warp estimated
    from the neighbours alone, and each distinctly changing texel's true state at K."""

    def __init__(self, source, k: int, seed: int = 0):
        steps = _Steps(Path(source), seed)
        n = len(steps.ages)
        if n < 3:
            raise TvbtfError(source, f"has {n} aging steps; holding one out needs at least 3")
        if not 1 <= k <= n - 2:
            raise TvbtfError("--holdout", f"{k} is not a middle step of {source} (1 to {n - 2}: the first and last "
                                          "cannot be predicted from two neighbours)")
        self.steps, self.k = steps, k
        self.a, self.truth, self.b = (steps.values(s) for s in (k - 1, k, k + 1))
        self.tau = (steps.ages[k] - steps.ages[k - 1]) / (steps.ages[k + 1] - steps.ages[k - 1])
        h, w = self.a.shape[:2]
        flat = lambda x: x.reshape(h, w, -1)  # noqa: E731
        measured = steps.warp_columns
        self.warp = estimate_interval(flat(self.a[:, :, measured]), flat(self.b[:, :, measured]))
        # a texel's state at K: past half-way from its K-1 toward its K+1 appearance
        direction = flat(self.b - self.a)
        norm2 = np.sum(direction ** 2, axis=-1)
        progress = np.sum(flat(self.truth - self.a) * direction, axis=-1) / np.where(norm2 > 0, norm2, 1.0)
        self.state_true = progress > 0.5

    def scores(self, pred: np.ndarray, weight: np.ndarray) -> dict:
        """A prediction of step K made with per-texel weights of K + 1 (its state: weight > 1/2)."""
        return _scores(pred, self.truth, self.steps.n_frontal, weight > 0.5, self.state_true, self.warp.changed)


def holdout(source, k: int, sharpness: float = 1.0, seed: int = 0) -> dict:
    held = HeldOut(source, k, seed)
    steps, warp, tau = held.steps, held.warp, held.tau
    h, w = held.a.shape[:2]
    report = {"source": str(source), "holdout_step": k, "age": steps.ages[k], "unit": steps.unit,
              "neighbours": [steps.ages[k - 1], steps.ages[k + 1]], "tau": tau, "sharpness": sharpness,
              "changed_fraction": float(warp.changed.mean()), "regions": warp.kinds,
              "support": _support_summary(warp),
              "frontal": {"view": steps.frontal_view, "lights": steps.frontal_lights},
              "columns": len(steps.columns)}
    for mode, weight in (("linear", np.full((h, w), tau)), ("warped", warp.weight(tau, sharpness))):
        report[mode] = held.scores(blend(held.a, held.b, weight), weight)
    return report
