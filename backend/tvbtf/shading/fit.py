"""Per-texel fit of a Principled BSDF (tvbtf.shading.principled) to measured reflectance.

Each texel's row of reflectance factors (pi f cos) over the measured (view, light) pairs is
fitted by the node's inputs that a texel's appearance needs: Base Color, Metallic, Roughness,
Specular IOR Level, Anisotropic, Anisotropic Rotation, Coat Weight and Coat Roughness. IOR and
Coat IOR stay 1.5 and the tints white, since Specular IOR Level and the weights already
scale the Fresnel and a 25- or 151-direction dome cannot tell the rest apart. With
`normal_map` the Normal is fitted too, from the basin found without it. The same inputs
fit either analytic model (`model`: the BSDF's own coat, or the Schlick coat beside it, where
Coat Weight and Coat Roughness are that coat's; tvbtf.shading.layer).

- The error is logarithmic, log(model + eps) - log(data + eps), eps a small share of the
  texel's mean: a highlight 100 x the diffuse level and a dark texel's shading both count,
  where a squared error would fit the highlight alone. From the basin found that way the fit
  goes on with eps the texel's mean, so a lobe's tail far below the texel's level no longer
  outweighs its peak where the model cannot match the lobe's shape (see EPS_SHARE).
- Columns a texel was not measured at (clipped at every exposure: `measured` False) are
  left out.
- The problem is not convex (a coat's highlight or a metal's, broad or sharp): every texel
  starts from STARTS and keeps its best fit.
- Levenberg-Marquardt per texel on unconstrained parameters (logistic maps onto each input's
  range), the Jacobian by finite differences, batched over texels on `device` (torch).
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from ..format.schema import ANALYTIC_MODEL, SCHLICK_COAT_MODEL
from . import principled_torch

FITTED = ("base_color", "metallic", "roughness", "specular_ior_level", "anisotropic", "anisotropic_rotation",
          "coat_weight", "coat_roughness")
# with a normal map (fit_principled's normal_map) two more raw parameters, the Normal input's x
# and y in the surface's frame, NORMAL_MAX tanh of each (raw 0: the surface's normal)
FLAT_PARAMETERS, NORMAL_PARAMETERS = 10, 12
NORMAL_MAX = 0.7  # per axis: a tilt of up to 44 degrees along one, 81 along both
# after the fit with the surface's normal, with the normal map's two: on car paint seed 6 (0 washes)
# 5 / 10 / 20 / 40 gave the layer alone 14.5 / 12.0 / 11.5 / 11.5 % at unmeasured directions
NORMAL_ITERATIONS = 20
ROUGHNESS_MIN = 0.03  # below it Cycles' float32 eval is itself noisy (docs/principled.md)
EPS_SHARE = 0.02  # of the texel's mean reflectance: the log error's floor while starts are chosen and descended
# The fit then goes on with the floor at the texel's mean (REFINE_EPS_SHARE) for REFINE_ITERATIONS: a floor of 2 %
# let a lobe's tail, far below the texel's level, outweigh its peak where GGX cannot match the shape (Beckmann steel),
# and the fit gave up the highlight's energy. Chosen on seed 5 (full dome) and the simulator's GGX (tiny dome):
# a floor of 0.02 / 0.2 / 1 / 3 throughout gave Beckmann rust 23.5 / 11.0 / 7.7 / 7.0 % far error at unmeasured
# directions, but at 0.2 two of four bare-steel texels (seed 11) and from 0.5 up one GGX texel fell into other basins
REFINE_EPS_SHARE = 1.0
REFINE_ITERATIONS = 10
EPS_FLOOR = 1e-4
# starting points (roughness, metallic, coat weight, coat roughness, anisotropic, rotation): an
# anisotropic lobe along x is a saddle point for data stretched along y (the rotation's gradient
# is zero by symmetry), so the anisotropic starts come in two orientations
STARTS = ((0.25, 0.05, 0.05, 0.3, 0.05, 0.0), (0.6, 0.05, 0.05, 0.3, 0.05, 0.0), (0.4, 0.05, 0.8, 0.15, 0.05, 0.0),
          (0.4, 0.9, 0.05, 0.3, 0.6, 0.0), (0.4, 0.9, 0.05, 0.3, 0.6, 0.25))


@dataclass
class PrincipledFit:
    """Fitted inputs per texel: base_color (N, 3), the others (N,); loss (N,) the mean
    squared log error over its measured columns, of the second stage (floor at the texel's
    mean); rel_rmse (N,) of the fitted values."""

    params: dict[str, np.ndarray]
    loss: np.ndarray
    rel_rmse: np.ndarray


def _logit(p):
    p = min(max(p, 1e-4), 1 - 1e-4)
    return math.log(p / (1 - p))


def _inputs(raw: torch.Tensor) -> dict[str, torch.Tensor]:
    """raw (..., 10 or 12) unconstrained -> the node's inputs, (...,) or (..., 3); with 12 a
    "normal" too."""
    sig = torch.sigmoid
    out = {"base_color": sig(raw[..., 0:3]), "metallic": sig(raw[..., 3]),
           "roughness": ROUGHNESS_MIN + (1 - ROUGHNESS_MIN) * sig(raw[..., 4]),
           "specular_ior_level": sig(raw[..., 5]), "anisotropic": sig(raw[..., 6]),
           "anisotropic_rotation": raw[..., 7] / (2 * math.pi),
           "coat_weight": sig(raw[..., 8]),
           "coat_roughness": ROUGHNESS_MIN + (1 - ROUGHNESS_MIN) * sig(raw[..., 9])}
    if raw.shape[-1] == NORMAL_PARAMETERS:
        xy = NORMAL_MAX * torch.tanh(raw[..., 10:12])
        out["normal"] = torch.cat([xy, torch.sqrt((1.0 - (xy * xy).sum(-1, keepdim=True)).clamp_min(0.0))], -1)
    return out


def _texel_inputs(raw: torch.Tensor) -> dict[str, torch.Tensor]:
    """_inputs of raw (B, 10 or 12) shaped to broadcast against columns' directions (1, C, 3):
    colours and the normal (B, 1, 3), the others (B, 1)."""
    return {k: x[:, None, :] if k in ("base_color", "normal") else x[:, None] for k, x in _inputs(raw).items()}


def model(raw: torch.Tensor, views: torch.Tensor, lights: torch.Tensor,
          analytic_model: str = ANALYTIC_MODEL) -> torch.Tensor:
    """Reflectance factors (B, C, 3) of raw parameters (B, 10 or 12) at the columns' views and
    lights (C, 3), of one of schema.ANALYTIC_MODELS."""
    return math.pi * principled_torch.MODELS[analytic_model](views[None], lights[None], **_texel_inputs(raw))


def _start(values: torch.Tensor, lights: torch.Tensor, start) -> torch.Tensor:
    """(B, 10) raw parameters: the start's shape, the base colour from the data's diffuse level
    (the median over columns of value / cos(light))."""
    rough, metal, coat_w, coat_r, aniso, rotation = start
    cos_l = lights[:, 2].clamp_min(0.1)
    level = torch.nanmedian(values / cos_l[None, :, None], dim=1).values  # (B, 3)
    raw = torch.zeros(values.shape[0], FLAT_PARAMETERS, dtype=values.dtype, device=values.device)
    raw[:, 0:3] = torch.logit(level.clamp(0.02, 0.95))
    raw[:, 3] = _logit(metal)
    raw[:, 4] = _logit((rough - ROUGHNESS_MIN) / (1 - ROUGHNESS_MIN))
    raw[:, 5] = _logit(0.5)
    raw[:, 6] = _logit(aniso)
    raw[:, 7] = 2 * math.pi * rotation
    raw[:, 8] = _logit(coat_w)
    raw[:, 9] = _logit((coat_r - ROUGHNESS_MIN) / (1 - ROUGHNESS_MIN))
    return raw


def _log_data(data, eps):
    """log(data + eps) of the non-negative part: footage has noise below 0."""
    return torch.log(data.clamp_min(0.0) + eps)


def _log_errors(values, log_data, weight, eps):
    """(B, C, 3): the weighted log errors of model values, whose squares' mean is the loss;
    log_data is _log_data(data, eps), 0-weighted where not measured."""
    return weight.sqrt() * (torch.log(values + eps) - log_data)


def _residuals(raw, log_data, weight, eps, views, lights, analytic_model):
    """_log_errors of raw parameters' model values."""
    return _log_errors(model(raw, views, lights, analytic_model), log_data, weight, eps)


def _cost(raw, log_data, weight, eps, views, lights, analytic_model):
    """(B,) each texel's sum of squared weighted log errors."""
    return _residuals(raw, log_data, weight, eps, views, lights, analytic_model).pow(2).flatten(1).sum(1)


PRUNE_AFTER = 10  # iterations from every start before each texel keeps its best
START_COLUMNS = 200  # about as many columns (every k-th of the sorted ones) tell the starts apart (rust and car paint
# seed 5, processed rust seed 0 and the simulator's GGX: 100 chose a worse basin on the GGX, 400 cost 2-3x)
FD_STEP = 1e-6  # of the unconstrained parameters (float64): derivative error ~1e-6 relative


def _moved(raw, group, step):
    """A copy of raw with the parameters of group moved by step in every texel."""
    moved = raw.clone()
    moved[:, list(group)] += step
    return moved


class _Model:
    """One analytic model's values in parts, so that a Jacobian column re-evaluates only the
    parts its parameter moves: here the whole model is one part, moved by every parameter."""

    def __init__(self, analytic_model, views, lights):
        self.analytic_model, self.views, self.lights = analytic_model, views, lights

    def parts(self, raw):
        return (model(raw, self.views, self.lights, self.analytic_model),)

    def values(self, raw, parts):
        return parts[0]

    def derivative(self, raw, parts, k):
        """d values / d raw[k], for a column `columns` gives as None (none here)."""
        raise NotImplementedError(f"no exact column {k} in {type(self).__name__}")

    def columns(self, raw, parts, step):
        """[(parameters, values)]: the model's values with each group of parameters moved by
        step (a group's parameters move together when each moves a channel of its own), or
        (parameters, None) where a column is given exactly by `derivative`."""
        groups = ((0, 1, 2),) + tuple((k,) for k in range(3, raw.shape[1]))
        return [(g, self.values(moved, self.parts(moved))) for g in groups for moved in [_moved(raw, g, step)]]


class _SchlickModel(_Model):
    """The Schlick-coat model as base (the BSDF with its coat off) and lobe: the coat's weight
    mixes them linearly, so its column is exact, the coat's roughness moves the lobe alone and
    every other parameter the base alone. A Jacobian then costs six evaluations of the base
    (eight with a normal map) and one of the lobe, against nine (eleven) of the whole model."""

    COAT_WEIGHT, COAT_ROUGHNESS = 8, 9

    def __init__(self, analytic_model, views, lights):
        super().__init__(analytic_model, views, lights)
        self.fresnel = principled_torch.schlick_fresnel_of_view(views)[None]  # (1, C, 1)

    def _base(self, raw):
        p = _texel_inputs(raw)
        del p["coat_roughness"]
        p["coat_weight"] = 0.0  # the number: evaluate skips its own coat
        return math.pi * principled_torch.evaluate(self.views[None], self.lights[None], **p)

    def _lobe(self, raw):
        rough = _texel_inputs(raw)["coat_roughness"]
        return math.pi * principled_torch.schlick_coat_lobe(self.views[None], self.lights[None], rough)

    def parts(self, raw):
        return self._base(raw), self._lobe(raw)

    def values(self, raw, parts):
        return principled_torch.schlick_coat_mix(*parts, self.fresnel, _texel_inputs(raw)["coat_weight"])

    def columns(self, raw, parts, step):
        base, lobe = parts
        coat = (self.COAT_WEIGHT, self.COAT_ROUGHNESS)
        base_groups = ((0, 1, 2),) + tuple((k,) for k in range(3, raw.shape[1]) if k not in coat)
        out = [(g, self.values(raw, (self._base(_moved(raw, g, step)), lobe))) for g in base_groups]
        rough = (self.COAT_ROUGHNESS,)
        out.append((rough, self.values(raw, (base, self._lobe(_moved(raw, rough, step))))))
        out.append(((self.COAT_WEIGHT,), None))
        return out

    def derivative(self, raw, parts, k):
        """d values / d raw[k] where `columns` gives None: the coat weight's, exact."""
        base, lobe = parts
        w = _texel_inputs(raw)["coat_weight"][..., None]  # sigmoid of raw: its derivative w (1 - w)
        return (lobe - base * self.fresnel) * w * (1.0 - w)


def _model_of(analytic_model, views, lights) -> _Model:
    return (_SchlickModel if analytic_model == SCHLICK_COAT_MODEL else _Model)(analytic_model, views, lights)


def _jacobian(m: _Model, raw, parts, log_data, weight, eps):
    """Residuals (B, C, 3) of raw with its model parts and their Jacobian (B, C, 3, parameters):
    texels are independent, so moving one parameter in every texel at once gives a column of
    every texel's Jacobian, by one-sided finite differences (torch's forward-mode AD did the
    same 7 x slower here) or exactly where the model is linear in it. A colour channel of the
    model depends on its own base colour alone (the diffuse term and the metal's F82 Fresnel
    are per channel), so the three base colours move together in one evaluation."""
    sw = weight.sqrt()
    values = m.values(raw, parts)
    log_model = torch.log(values + eps)
    r = sw * (log_model - log_data)  # _log_errors, its log kept for the differences
    jac = torch.zeros(*r.shape, raw.shape[1], dtype=r.dtype, device=r.device)
    for group, moved in m.columns(raw, parts, FD_STEP):
        if moved is None:
            jac[..., group[0]] = sw * m.derivative(raw, parts, group[0]) / (values + eps)
            continue
        diff = sw * (torch.log(moved + eps) - log_model) / FD_STEP
        if len(group) == 3:
            for k in range(3):
                jac[..., k, group[k]] = diff[..., k]
        else:
            jac[..., group[0]] = diff
    return r, jac


CONVERGED = 1e-7  # relative decrease of a texel's error below which its fit is done
DAMPING_MAX = 1e7


def _subset(parts, index):
    return tuple(p[index] for p in parts)


def _levenberg_marquardt(raw, log_data, weight, eps, views, lights, iterations, analytic_model):
    """Per-texel damped Gauss-Newton on the log residuals: each texel keeps its own damping,
    takes a step only where it lowers that texel's error, and leaves the batch once a step
    gains less than CONVERGED of its error or its damping saturates (the rest iterate on:
    evaluations are of the active texels alone, the Jacobian of the texels that moved, from
    the parts their accepted trial already evaluated)."""
    m = _model_of(analytic_model, views, lights)
    count = weight.flatten(1).sum(1).clamp_min(1.0)
    n, k = raw.shape
    damping = torch.full((n,), 1e-2, dtype=raw.dtype, device=raw.device)
    r, jac = _jacobian(m, raw, m.parts(raw), log_data, weight, eps)
    r, jac = r.flatten(1), jac.flatten(1, 2)
    cost = (r * r).sum(1)
    eye = torch.eye(k, dtype=raw.dtype, device=raw.device)
    active = torch.arange(n, device=raw.device)
    raw = raw.clone()
    for _ in range(iterations):
        if len(active) == 0:
            break
        j, res = jac[active], r[active]
        jtj = j.transpose(1, 2) @ j
        jtr = (j.transpose(1, 2) @ res[..., None])[..., 0]
        diag = torch.diagonal(jtj, dim1=1, dim2=2).clamp_min(1e-9)
        a = jtj + damping[active, None, None] * (diag[:, :, None] * eye + 1e-6 * eye)
        trial = raw[active] + torch.linalg.solve(a, -jtr[..., None])[..., 0]
        trial_parts = m.parts(trial)
        cost_new = _log_errors(m.values(trial, trial_parts), log_data[active], weight[active],
                               eps[active]).pow(2).flatten(1).sum(1)
        better = torch.isfinite(cost_new) & (cost_new < cost[active])
        gain = torch.where(better, (cost[active] - cost_new) / cost[active].clamp_min(1e-300), torch.zeros_like(cost_new))
        damping[active] = torch.where(better, damping[active] / 3.0, damping[active] * 4.0).clamp(1e-7, DAMPING_MAX)
        moved = active[better]
        if len(moved):
            raw[moved] = trial[better]
            cost[moved] = cost_new[better]
            r_m, j_m = _jacobian(m, raw[moved], _subset(trial_parts, better), log_data[moved], weight[moved],
                                 eps[moved])
            r[moved], jac[moved] = r_m.flatten(1), j_m.flatten(1, 2)
        done = (better & (gain < CONVERGED)) | (damping[active] >= DAMPING_MAX)
        active = active[~done]
    return raw, cost / count


@contextmanager
def _one_torch_thread(device: torch.device):
    """The fit's tensors are small and its ops elementwise: on a CPU one thread is as fast, and
    threads spinning beside other processes (a pool's workers, a second job) made it 10 x
    slower (16 texels: 187 s against 17 s on one thread)."""
    if device.type != "cpu":
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(before)


def fit_principled(values: np.ndarray, views: np.ndarray, lights: np.ndarray, measured: np.ndarray | None = None,
                   *, iterations: int = 40, batch: int = 128, device: str = "cpu",
                   model: str = ANALYTIC_MODEL, normal_map: bool = False) -> PrincipledFit:
    """values (N, C, 3) reflectance factors at C columns, each a view and a light (C, 3), unit
    vectors in the sample frame (x the tangent the anisotropy turns from); measured (C,) or
    (N, C) bool, False where a value is not a measurement; model: one of schema.ANALYTIC_MODELS
    (the Principled BSDF, or it with a Schlick coat); normal_map: fit the Normal input too
    (params then hold "normal", (N, 3)). Deterministic."""
    if model not in principled_torch.MODELS:
        raise ValueError(f"unknown analytic model {model!r} (one of {', '.join(principled_torch.MODELS)})")
    with _one_torch_thread(torch.device(device)):
        return _fit(values, views, lights, measured, iterations, batch, device, model,
                    NORMAL_PARAMETERS if normal_map else FLAT_PARAMETERS)


def _fit(values, views, lights, measured, iterations, batch, device, analytic_model, parameters) -> PrincipledFit:
    dtype = torch.float64
    dev = torch.device(device)
    v_t = torch.as_tensor(views, dtype=dtype, device=dev)
    l_t = torch.as_tensor(lights, dtype=dtype, device=dev)
    n = values.shape[0]
    out = {k: [] for k in FITTED + (("normal",) if parameters == NORMAL_PARAMETERS else ())}
    losses, rel = [], []
    for b0 in range(0, n, batch):
        vals = torch.as_tensor(values[b0:b0 + batch], dtype=dtype, device=dev)
        if measured is None:
            mask = torch.ones(vals.shape[:2], dtype=torch.bool, device=dev)
        else:
            m = torch.as_tensor(measured, device=dev)
            mask = m.expand(vals.shape[:2]) if m.ndim == 1 else m[b0:b0 + batch]
        mask = mask & torch.isfinite(vals).all(-1) & (l_t[None, :, 2] > 0) & (v_t[None, :, 2] > 0)
        weight = mask[..., None].to(dtype).expand_as(vals)
        data = torch.where(mask[..., None], vals, torch.zeros_like(vals))  # unmeasured: weight 0
        mean = (data * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp_min(1.0)
        eps = (EPS_SHARE * mean + EPS_FLOOR)[:, None, None]
        log_data = _log_data(data, eps)
        s = len(STARTS)
        unmeasured_nan = torch.where(mask[..., None], vals, torch.full_like(vals, float("nan")))
        raw = torch.cat([_start(unmeasured_nan, l_t, st) for st in STARTS])  # (S B, 10)
        rep = lambda x: x.repeat(s, *([1] * (x.ndim - 1)))  # noqa: E731
        with torch.no_grad():
            # every start for a few iterations on every few columns, then only each texel's
            # best one on them all
            early = min(PRUNE_AFTER, iterations)
            few = torch.arange(0, vals.shape[1], max(1, vals.shape[1] // START_COLUMNS), device=dev)
            raw, _ = _levenberg_marquardt(raw, rep(log_data[:, few]), rep(weight[:, few]), rep(eps), v_t[few],
                                          l_t[few], early, analytic_model)
            # each texel's best start on every column (one evaluation) goes on over them all: ten
            # iterations on a few columns can leave the basin that wins ahead of the rest (going on
            # with the two best cost twice the time and chose no better on seed 5)
            loss = _cost(raw, rep(log_data), rep(weight), rep(eps), v_t, l_t, analytic_model)
            loss = torch.where(torch.isfinite(loss), loss, torch.full_like(loss, float("inf"))).view(s, -1)
            best = loss.argsort(0)[0]  # (B,)
            chosen = raw.view(s, -1, FLAT_PARAMETERS)[best, torch.arange(vals.shape[0], device=dev)]
            chosen, _ = _levenberg_marquardt(chosen, log_data, weight, eps, v_t, l_t, iterations - early,
                                            analytic_model)
            # from that basin, the error relative to the texel's level (see REFINE_EPS_SHARE); where the
            # model is exact it stays where it is
            eps_level = (REFINE_EPS_SHARE * mean + EPS_FLOOR)[:, None, None]
            log_level = _log_data(data, eps_level)
            chosen, loss = _levenberg_marquardt(chosen, log_level, weight, eps_level, v_t, l_t, REFINE_ITERATIONS,
                                                analytic_model)
            if parameters == NORMAL_PARAMETERS:
                # the normal map from the basin the surface's normal found: with the normal free from
                # the start, a texel could trade the coat's highlight for a tilted base lobe that
                # matches the measured pairs and misses between them (car paint seed 6: one texel
                # held 87 % of the error at unmeasured directions)
                chosen = torch.cat([chosen, torch.zeros_like(chosen[:, :2])], 1)
                chosen, loss = _levenberg_marquardt(chosen, log_level, weight, eps_level, v_t, l_t, NORMAL_ITERATIONS,
                                                    analytic_model)
            fitted = model(chosen, v_t, l_t, analytic_model)
            err = ((fitted - data) * weight).pow(2).sum(dim=(1, 2))
            ref = (data * weight).pow(2).sum(dim=(1, 2)).clamp_min(1e-30)
            rel.append(torch.sqrt(err / ref).cpu().numpy())
            losses.append(loss.cpu().numpy())
            for k, x in _inputs(chosen).items():
                out[k].append(x.cpu().numpy().astype(np.float64))
    params = {k: np.concatenate(x) for k, x in out.items()}
    params["anisotropic_rotation"] = np.mod(params["anisotropic_rotation"], 0.5)  # a lobe turned by half is itself
    return PrincipledFit(params, np.concatenate(losses), np.concatenate(rel))
