"""The analytic layer of a package (format version 4): per aging step, a Principled BSDF per texel.

A package with an analytic layer stores, per step, the fitted Principled inputs as a map of
MAP_CHANNELS at the texel grid, and its PCA factors hold the *residual*: the measured
reflectance factors minus the layer's, at every measured (view, light). The appearance is the
layer evaluated at the query's directions plus the residual interpolated as before
(tvbtf.package.decode), which is exact at the measured directions and follows the BSDF
between them.

The maps are what Blender's Principled BSDF node takes (docs/principled.md gives the
configuration: GGX, reflection only, IOR and Coat IOR 1.5, white tints, tangent from the UV
map). Read bilinearly at a uv, as an image texture with Linear interpolation is, the inputs
are interpolated, not the BSDFs. Two models read the same maps (schema.ANALYTIC_MODELS, the
manifest's `analytic.model`): the Principled BSDF with its own coat, and the Principled BSDF
with a coat of Schlick's Fresnel beside it (tvbtf.shading.principled.evaluate_schlick_coat),
which is what a new fit makes unless asked otherwise (DEFAULT_COAT). Every function that
evaluates maps takes the model they are inputs of.
"""

from __future__ import annotations

import numpy as np

from ..format.schema import ANALYTIC_CHANNELS as MAP_CHANNELS
from ..format.schema import (FLAT_NORMAL_CHANNEL, channels_from_normal, has_normal_map, normal_from_channels,
                             padded_analytic)
from ..format.schema import ANALYTIC_MODEL, ANALYTIC_MODELS, SCHLICK_COAT_MODEL
from .principled import MODELS, Principled

# what `tvbtf synth/fit/process --coat` names: Principled's own coat, or a coat with Schlick's
# Fresnel beside the BSDF (tvbtf.shading.principled.evaluate_schlick_coat)
COATS = {"principled": ANALYTIC_MODEL, "schlick": SCHLICK_COAT_MODEL}
DEFAULT_COAT = "schlick"
DEFAULT_MODEL = COATS[DEFAULT_COAT]


def coat_model(coat: str | None) -> str:
    """The analytic model a `--coat` name stands for (None: DEFAULT_COAT); TvbtfError naming
    --coat for any other name."""
    from ..format.errors import TvbtfError

    coat = coat or DEFAULT_COAT
    if coat not in COATS:
        raise TvbtfError("--coat", f"{coat!r} is not one of {', '.join(COATS)}")
    return COATS[coat]

SCALARS = MAP_CHANNELS[3:10]  # the node's scalar inputs (then the normal map's two, schema.normal_from_channels)
# a fit sees at most this many (view, light) columns: its cost grows with them, and a full
# dome's 22,801 add little over a couple of thousand (half of them nearest the mirror
# direction, where the narrow lobes are, the rest spread over the dome)
FIT_COLUMNS = 2000


def params_to_maps(params: dict[str, np.ndarray], height: int, width: int) -> np.ndarray:
    """(H, W, 12) float32 map of fitted inputs (tvbtf.shading.fit.PrincipledFit.params, texels
    row-major); without a "normal" (N, 3) the surface's normal."""
    columns = [params["base_color"][:, k] for k in range(3)] + [params[name] for name in SCALARS]
    normal = params.get("normal")
    xy = np.full((len(columns[0]), 2), FLAT_NORMAL_CHANNEL) if normal is None else channels_from_normal(normal)
    columns += [xy[:, 0], xy[:, 1]]
    return np.stack(columns, -1).reshape(height, width, len(MAP_CHANNELS)).astype(np.float32)


def maps_to_principled(maps: np.ndarray) -> Principled:
    """Principled inputs of map values (..., 12, or 10 before the normal map); the held inputs
    keep their defaults (IOR 1.5, Coat IOR 1.5, white tints). A map whose normals are all the
    surface's gives no Normal input, which evaluates the same (and faster)."""
    maps = padded_analytic(np.asarray(maps, np.float64))
    scalars = {name: maps[..., 3 + k] for k, name in enumerate(SCALARS)}
    normal = normal_from_channels(maps[..., 10], maps[..., 11]) if has_normal_map(maps) else None
    return Principled(base_color=maps[..., 0:3], **scalars, normal=normal)


def model_of(model: str):
    """The numpy evaluation (Principled, view, light) -> f cos of a manifest's analytic model."""
    if model not in ANALYTIC_MODELS:
        raise ValueError(f"unknown analytic model {model!r} (one of {', '.join(ANALYTIC_MODELS)})")
    return MODELS[model]


def evaluate_maps(maps: np.ndarray, view: np.ndarray, light: np.ndarray, model: str) -> np.ndarray:
    """Reflectance factors pi f cos (..., 3) of map values (..., 12) at unit directions (..., 3)."""
    return np.pi * model_of(model)(maps_to_principled(maps), view, light)


def tabulate(maps: np.ndarray, views: np.ndarray, lights: np.ndarray, model: str) -> np.ndarray:
    """(N, V, L, 3) float32: the layer of N texels' map values (N, 12) at every (view, light) pair."""
    evaluate = model_of(model)
    maps = np.asarray(maps).reshape(-1, len(MAP_CHANNELS))
    out = np.empty((len(maps), len(views), len(lights), 3), np.float32)
    p = maps_to_principled(maps[:, None])
    for v, view in enumerate(views):  # one view at a time: N x L x 3 float64 temporaries
        out[:, v] = np.pi * evaluate(p, view, lights[None])
    return out


def fit_columns(views: np.ndarray, lights: np.ndarray, count: int = FIT_COLUMNS, seed: int = 0) -> np.ndarray:
    """Sorted flat (view * L + light) columns a fit sees: all of them when there are at most
    `count`, else the half nearest the mirror configuration (half vector closest to the normal)
    and a seeded random draw of the rest."""
    n = len(views) * len(lights)
    if n <= count:
        return np.arange(n)
    half = views[:, None, :] + lights[None, :, :]
    cos_h = (half[..., 2] / np.maximum(np.linalg.norm(half, axis=-1), 1e-12)).reshape(-1)
    nearest = np.argsort(-cos_h, kind="stable")[:count // 2]
    rest = np.setdiff1d(np.arange(n), nearest)
    drawn = np.random.default_rng(seed).choice(rest, count - len(nearest), replace=False)
    return np.sort(np.concatenate([nearest, drawn]))


def fit_layer(values: np.ndarray, views: np.ndarray, lights: np.ndarray, measured: np.ndarray | None = None,
              columns: int = FIT_COLUMNS, device: str = "cpu", batch: int = 128,
              model: str = DEFAULT_MODEL, normal_map: bool = False) -> tuple[np.ndarray, dict]:
    """Fit the layer to N texels' reflectance factors values (N, V * L, 3) at the dome's
    views (V, 3) and lights (L, 3); measured (V * L,) False at columns that are not
    measurements; model: the analytic model fitted (schema.ANALYTIC_MODELS); normal_map: fit the
    Normal input too (else the surface's normal). Returns the (N, 12) map values and a report
    (columns seen, median and worst relative RMSE of the fit over those columns)."""
    from .fit import fit_principled

    model_of(model)  # a clear error before any work
    cols = fit_columns(views, lights, columns)
    vi, li = cols // len(lights), cols % len(lights)
    fit = fit_principled(values[:, cols], views[vi], lights[li], None if measured is None else measured[cols],
                         batch=batch, device=device, model=model, normal_map=normal_map)
    maps = params_to_maps(fit.params, len(values), 1).reshape(len(values), -1)
    return maps, {"fit_columns": int(len(cols)), "fit_rel_rmse_median": float(np.median(fit.rel_rmse)),
                  "fit_rel_rmse_worst": float(np.max(fit.rel_rmse))}


def layer_at_columns(maps: np.ndarray, views: np.ndarray, lights: np.ndarray, columns: np.ndarray,
                     model: str) -> np.ndarray:
    """(H, W, len(columns), 3) float64: the layer of an (H, W, 12) map at flat (view * L + light)
    columns of the dome's views (V, 3) and lights (L, 3)."""
    h, w, k = maps.shape
    columns = np.asarray(columns)
    p = maps_to_principled(maps.reshape(-1, 1, k))
    out = np.pi * model_of(model)(p, views[columns // len(lights)][None], lights[columns % len(lights)][None])
    return out.reshape(h, w, len(columns), 3)


# the inputs' ranges where Cycles' float32 GGX is exact to 1e-3 (roughness and coat roughness
# >= 0.2, docs/principled.md), the rotation's own period, and normals tilted by up to 23 degrees
RENDERABLE_RANGES = (("roughness", 0.2, 0.8), ("coat_roughness", 0.2, 0.6), ("anisotropic_rotation", 0.0, 0.5),
                     ("normal_x", 0.36, 0.64), ("normal_y", 0.36, 0.64))
# the same with the surface's normal (what a fit without a normal map writes)
FLAT_RANGES = RENDERABLE_RANGES + (("normal_x", 0.5, 0.5), ("normal_y", 0.5, 0.5))


def random_maps(height: int, width: int, rng: np.random.Generator, ranges=RENDERABLE_RANGES) -> np.ndarray:
    """(H, W, len(MAP_CHANNELS)) float32 layer inputs drawn uniformly over [0, 1], each channel
    named in `ranges` ((name, lo, hi), ...) mapped onto [lo, hi]: layers of random inputs for
    render checks and benchmarks."""
    maps = rng.uniform(0.0, 1.0, (height, width, len(MAP_CHANNELS))).astype(np.float32)
    for name, lo, hi in ranges:
        k = MAP_CHANNELS.index(name)
        maps[..., k] = lo + (hi - lo) * maps[..., k]
    return maps
