"""Packages and BTF tensors straight from a material model (no footage): `tvbtf synth`.

Reference materials with exact ground truth for tests, render calibration and users who
want a known material: the BTF is evaluated at the dome's (nominal) directions and
compressed by exact PCA per step and channel.
"""

from __future__ import annotations

import numpy as np

from ..format.schema import DirectionSet, TimeStep
from .materials import Material, reflectance, shadow_map
from ..package.io import ChannelFactors, PackageContent


def material_btf(material: Material, age: float, views: DirectionSet, lights: DirectionSet) -> np.ndarray:
    """(3, H, W, V, L) float32 reflectance factor of `material` at `age` on the direction sets."""
    state = material.state(age)
    shadows = np.stack([shadow_map(state, l) for l in lights.vectors])
    r = material.resolution
    out = np.empty((3, r, r, len(views), len(lights)), dtype=np.float32)
    for v, view in enumerate(views.vectors):
        out[:, :, :, v, :] = reflectance(state, view, lights.vectors, shadows).transpose(3, 1, 2, 0)
    return out


def synth_content(material: Material, ages, views: DirectionSet, lights: DirectionSet, components: int,
                  progress=None, analytic: bool = False, fit_columns: int | None = None, device: str = "cpu",
                  report: list | None = None, coat: str | None = None, normal_map: bool = False) -> PackageContent:
    """PackageContent of `material` at `ages`, exact rank-`components` PCA per step and channel.

    analytic: fit a Principled BSDF per texel and step (tvbtf.shading.layer) and compress the
    residual instead (format version 4); the time warp is still estimated from the whole
    appearance's PCA; coat: the analytic model's coat (tvbtf.shading.layer.COATS, default
    DEFAULT_COAT); normal_map: fit the Normal input too. `report`, when given, gets one dict per
    step (the fit's figures and the residual's share of the step's energy)."""
    from ..compression.compress import factorize_dense
    from ..compression.warp import estimate_warps

    from ..shading.layer import coat_model

    model = coat_model(coat)
    factors, whole, layers = [], [], []
    for age in ages:
        btf = material_btf(material, age, views, lights)
        whole.append([factorize_dense(channel, components) for channel in btf])
        if analytic:
            from ..shading.layer import FIT_COLUMNS, fit_layer, tabulate

            _, h, w, nv, nl = btf.shape
            values = btf.reshape(3, h * w, nv * nl).transpose(1, 2, 0)
            maps, fitted = fit_layer(values, views.vectors, lights.vectors, columns=fit_columns or FIT_COLUMNS,
                                     device=device, model=model, normal_map=normal_map)
            layer = tabulate(maps, views.vectors, lights.vectors, model)
            residual = btf - layer.transpose(3, 0, 1, 2).reshape(btf.shape)
            fitted["residual_energy_share"] = float(np.sum(residual.astype(np.float64) ** 2)
                                                    / max(np.sum(btf.astype(np.float64) ** 2), 1e-300))
            factors.append([factorize_dense(channel, components) for channel in residual])
            layers.append(maps.reshape(h, w, -1))
            if report is not None:
                report.append({"age": float(age), **fitted})
            del residual, values, layer
        else:
            factors.append(whole[-1])
        del btf
        if progress:
            progress()
    return PackageContent(
        material_name=material.name, size_mm=(material.size_mm, material.size_mm), views=views, lights=lights,
        time_unit=material.unit, steps=[TimeStep(float(a), f"{a:g} {material.unit}") for a in ages],
        factors=factors, material_description=f"{material.description()} (tvbtf synth, seed {material.seed})",
        time_warp=estimate_warps(whole) if len(whole) > 1 else None,
        analytic=layers if analytic else None, analytic_model=model,
    )


def random_content(width=12, height=10, dome="tiny", steps=(0.0, 10.0, 40.0), components=5, seed=1,
                   time_warp=False):
    """Package content with random orthonormal factors: every entry matters, nothing is smooth.
    time_warp: random time-warp maps as well (onsets, widths from abrupt to linear, changed flags)."""
    from ..common.directions import dome_subset

    rng = np.random.default_rng(seed)
    d = dome_subset(dome)
    n = len(d)
    factors = []
    for _ in steps:
        row = []
        for _ in range(3):
            spatial = np.linalg.qr(rng.standard_normal((width * height, components)))[0]
            angular = np.linalg.qr(rng.standard_normal((n * n, components)))[0]
            sigma = np.sort(rng.uniform(1, 20, components))[::-1]
            row.append(ChannelFactors(
                mean=rng.uniform(0.05, 0.6, (n, n)).astype(np.float32),
                singular_values=sigma,
                spatial=spatial.reshape(height, width, components).astype(np.float32),
                angular=angular.reshape(n, n, components).astype(np.float32),
            ))
        factors.append(row)
    warps = None
    if time_warp:
        warps = [np.stack([rng.uniform(0, 1, (height, width)), rng.uniform(0.05, 1, (height, width)),
                           rng.integers(0, 2, (height, width))], -1).astype(np.float32) for _ in steps[1:]]
    return PackageContent(
        material_name="random-test", size_mm=(30.0, 25.0), views=d, lights=d, time_unit="min",
        steps=[TimeStep(a, f"{a:g} min") for a in steps], factors=factors, time_warp=warps,
    )
