"""The reference decoder: the definition of a package's appearance.

decode(package, uv, view_dir, light_dir, age) -> linear RGB reflectance factor, with
bilinear (wrapping) spatial, barycentric angular (3 view x 3 light taps) and temporal
interpolation, all weights from tvbtf.format.interp: `linear` (every texel at the same pace)
or `warped` (per-texel onsets and widths stored in the package, format version 2; the maps
are sampled bilinearly at uv like the spatial factors, then tvbtf.format.interp.ramp_weight). The
Blender shaders must agree with this function; tests hold them to it.

A package with an analytic layer (format version 4, tvbtf.shading.layer) decodes to that
layer's Principled BSDF at the query's directions plus the factors' value, which is then the
residual; both interpolated between steps with the same weights. Between texel centres the
layer is the bilinear blend of the four texels' BSDFs (`layer_blend="bsdfs"`, what the
simulator's material is and what the node group renders on average with Dither 1, each sample
shading one texel chosen by those weights), or the BSDF of their blended inputs
(`layer_blend="inputs"`, the node group with Dither 0). `analytic="tabulated"` evaluates the layer at the nine angular taps instead and
interpolates it as the residual is: the package's BTF-only decode, i.e. what the same data
give without the analytic layer's help between the measured directions.
"""

from __future__ import annotations

import numpy as np

from ..format.interp import SphericalInterpolator, bilinear_taps, temporal_weights
from .io import ChannelFactors, Package

_CHUNK = 65536
MODES = ("linear", "warped")
ANALYTIC_MODES = ("exact", "tabulated")
LAYER_BLENDS = ("bsdfs", "inputs")


class Decoder:
    """Evaluates a package at arbitrary queries; keeps the interpolators and loaded factors."""

    def __init__(self, package: Package, components: int | None = None, mode: str = "linear",
                 sharpness: float = 1.0, analytic: str = "exact", residual: bool = True,
                 layer_blend: str = "bsdfs"):
        from ..format.errors import TvbtfError

        self.package = package
        m = package.manifest
        self.manifest = m
        self.components = components
        if mode not in MODES:
            raise TvbtfError("--interpolation", f"{mode!r} is not one of {', '.join(MODES)}")
        if mode == "warped" and not package.has_time_warp:
            raise TvbtfError(package.path, "has no time-warp maps: warped interpolation needs a package written "
                                           "with them (format version 2, tvbtf compress/process/synth)")
        if not (np.isfinite(sharpness) and sharpness > 0):
            raise TvbtfError("--sharpness", f"{sharpness} is not a positive number")
        if analytic not in ANALYTIC_MODES:
            raise TvbtfError("analytic", f"{analytic!r} is not one of {', '.join(ANALYTIC_MODES)}")
        if layer_blend not in LAYER_BLENDS:
            raise TvbtfError("layer_blend", f"{layer_blend!r} is not one of {', '.join(LAYER_BLENDS)}")
        if not residual and not package.has_analytic:
            raise TvbtfError(package.path, "has no analytic layer: without its factors nothing is left to decode")
        self.mode = mode
        self.analytic = analytic
        self.residual = residual  # False: the analytic layer alone (the node group's Detail 0)
        self.layer_blend = layer_blend
        self.sharpness = float(sharpness)
        self.views = SphericalInterpolator(m.views.vectors, m.views.triangles)
        self.lights = (self.views if m.lights.vectors.shape == m.views.vectors.shape
                       and np.array_equal(m.lights.vectors, m.views.vectors)
                       and np.array_equal(m.lights.triangles, m.views.triangles)
                       else SphericalInterpolator(m.lights.vectors, m.lights.triangles))

    def _factors(self, step: int, channel: int) -> ChannelFactors:
        f = self.package.factors(step, channel)
        c = f.components if self.components is None else min(self.components, f.components)
        if c == f.components:
            return f
        return ChannelFactors(f.mean, f.singular_values[:c], f.spatial[:, :, :c], f.angular[:, :, :c])

    def angular_taps(self, view_dir, light_dir) -> tuple[np.ndarray, np.ndarray]:
        """Flat (view * L + light) indices (N, 9) and weights (N, 9) of the angular interpolation."""
        vi, vw = self.views.weights(view_dir)
        li, lw = self.lights.weights(light_dir)
        n_lights = len(self.manifest.lights)
        idx = (vi[:, :, None] * n_lights + li[:, None, :]).reshape(-1, 9)
        w = (vw[:, :, None] * lw[:, None, :]).reshape(-1, 9)
        return idx, w

    def decode(self, uv, view_dir, light_dir, age) -> np.ndarray:
        """(N, channels) float32 for N queries; uv (N, 2), view_dir/light_dir (N, 3) in the tangent
        frame (normalised here), age (N,) or a scalar in the package's time unit."""
        uv, view_dir, light_dir, age = self._queries(uv, view_dir, light_dir, age)
        n = len(uv)
        out = np.empty((n, len(self.manifest.channels)), dtype=np.float32)
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            out[s:e] = self._decode_chunk(uv[s:e], view_dir[s:e], light_dir[s:e], age[s:e])
        return out

    def decode_taps(self, uv, view_dir, light_dir, age, steps: str = "picked") -> tuple[np.ndarray, np.ndarray]:
        """What one sample of the node group with Dither on can show: per query, the appearance
        with the analytic layer of one of the four bilinear texels alone, and the weights by
        which a sample picks each candidate; decode (layer_blend "bsdfs") is their weighted sum.
        steps "picked" (the node path): a sample also picks one of the two steps around the
        age, layer and residual, and the residual at one of the 3 x 3 (view, light) vertices
        of its angular interpolation (as angular_taps), so (N, 2, 4, 9, channels) float32
        [earlier / later step, texel, vertex pair] and weights (N, 2, 4, 9) (the step's times
        the texel's times the vertices'). "blended" (the OSL path, whose Layer output mixes the
        steps and whose Script node interpolates the residual): the steps blended as decode's,
        the residual interpolated, (N, 1, 4, 1, channels) and (N, 1, 4, 1)."""
        from ..format.errors import TvbtfError

        if not self.package.has_analytic:
            raise TvbtfError(self.package.path, "has no analytic layer: every texel tap gives the same value")
        if steps not in ("picked", "blended"):
            raise TvbtfError("steps", f"{steps!r} is not picked or blended")
        uv, view_dir, light_dir, age = self._queries(uv, view_dir, light_dir, age)
        m = self.manifest
        slots, pairs = (2, 9) if steps == "picked" else (1, 1)
        out = np.empty((len(uv), slots, 4, pairs, len(m.channels)), dtype=np.float32)
        weights = np.empty((len(uv), slots, 4, pairs))
        for s in range(0, len(uv), _CHUNK):
            e = min(len(uv), s + _CHUNK)
            out[s:e], weights[s:e] = self._decode_chunk(uv[s:e], view_dir[s:e], light_dir[s:e], age[s:e],
                                                        per_tap=steps)
        return out, weights

    def _queries(self, uv, view_dir, light_dir, age):
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        n = len(uv)
        view_dir = np.broadcast_to(np.asarray(view_dir, dtype=np.float64).reshape(-1, 3), (n, 3))
        light_dir = np.broadcast_to(np.asarray(light_dir, dtype=np.float64).reshape(-1, 3), (n, 3))
        age = np.broadcast_to(np.asarray(age, dtype=np.float64).reshape(-1), (n,))
        return uv, view_dir, light_dir, age

    def _decode_chunk(self, uv, view_dir, light_dir, age, per_tap: str | None = None):
        """(n, channels), or with per_tap ("picked" or "blended" steps) decode_taps' values and
        weights."""
        m = self.manifest
        sp_idx, sp_w = bilinear_taps(uv, m.width, m.height)
        ang_idx, ang_w = self.angular_taps(view_dir, light_dir)
        i0, i1, t = temporal_weights(m.ages, age)
        if self.mode == "warped":
            t = self._warped(i0, i1, t, sp_idx, sp_w)
        picked = per_tap == "picked"
        shape = ((len(uv), len(m.channels)) if per_tap is None
                 else (len(uv), 2, 4, 9, len(m.channels)) if picked else (len(uv), 1, 4, 1, len(m.channels)))
        out = np.zeros(shape, dtype=np.float64)
        for step in np.union1d(i0[t < 1], i1[t > 0]):
            weight = np.where(i0 == step, 1.0 - t, 0.0) + np.where(i1 == step, t, 0.0)
            rows = np.flatnonzero(weight > 0)
            # the slots whose step this is: a sample that picks it shows its layer and residual alone
            slots = [(slot, ends[rows] == step) for slot, ends in enumerate((i0, i1))] if picked else []
            for ch in range(len(m.channels) if self.residual else 0):
                f = self._factors(int(step), ch)
                if picked:  # the value at each of the 9 vertex pairs alone: (rows, 9)
                    value = _vertex_values(f, sp_idx[rows], sp_w[rows], ang_idx[rows])
                else:
                    value = _evaluate(f, sp_idx[rows], sp_w[rows], ang_idx[rows], ang_w[rows])
                if per_tap is None:
                    out[rows, ch] += weight[rows] * value
                elif not picked:
                    out[rows, 0, :, 0, ch] += (weight[rows] * value)[:, None]
                for slot, mine in slots:
                    out[rows[mine], slot, :, :, ch] += value[mine, None, :]
            if self.package.has_analytic:
                taps = self._layer_taps(int(step), sp_idx[rows], sp_w[rows], view_dir[rows], light_dir[rows],
                                        ang_idx[rows], ang_w[rows])
                if per_tap is None:
                    layer = taps[:, 0] if self.layer_blend == "inputs" else np.einsum("nt,ntc->nc", sp_w[rows], taps)
                    out[rows] += weight[rows, None] * layer
                elif not picked:
                    out[rows, 0, :, 0] += weight[rows, None, None] * taps
                for slot, mine in slots:
                    out[rows[mine], slot] += taps[mine][:, :, None]
        if per_tap is None:
            return out.astype(np.float32)
        step_w = np.stack([1.0 - t, t], 1) if picked else np.ones((len(uv), 1))
        pair_w = ang_w if picked else np.ones((len(uv), 1))
        return out.astype(np.float32), step_w[:, :, None, None] * sp_w[:, None, :, None] * pair_w[:, None, None, :]

    def _layer_taps(self, step, sp_idx, sp_w, view_dir, light_dir, ang_idx, ang_w) -> np.ndarray:
        """The analytic layer of `step`, its BSDF at the query's directions (exact) or at the
        angular taps, interpolated (tabulated): per bilinear texel tap (n, 4, 3) under
        layer_blend "bsdfs", or (n, 1, 3) of the taps' blended inputs under "inputs"."""
        from ..shading.layer import evaluate_maps

        maps = self.package.analytic(step)
        inputs = maps.reshape(-1, maps.shape[-1])[sp_idx]  # (n, 4, channels)
        if self.layer_blend == "inputs":
            inputs = np.einsum("nt,ntk->nk", sp_w, inputs)[:, None]
        model = self.package.analytic_model
        if self.analytic == "exact":
            return evaluate_maps(inputs, _unit(view_dir)[:, None], _unit(light_dir)[:, None], model)
        m = self.manifest
        n_l = len(m.lights)
        view_at, light_at = m.views.vectors[ang_idx // n_l], m.lights.vectors[ang_idx % n_l]  # (n, 9, 3)
        return np.einsum("nj,ntjc->ntc", ang_w, evaluate_maps(inputs[:, :, None], view_at[:, None],
                                                               light_at[:, None], model))

    def _warped(self, i0, i1, t, sp_idx, sp_w) -> np.ndarray:
        """Per-query weight of step i1 under the time warp of interval i0 (bilinear maps)."""
        from ..format.interp import ramp_weight

        out = np.array(t, dtype=np.float64)
        for interval in np.unique(i0[i1 > i0]):
            rows = np.flatnonzero((i0 == interval) & (i1 > i0))
            maps = self.package.time_warp(int(interval)).reshape(-1, 3)
            o, w, c = (np.einsum("nt,nt->n", sp_w[rows], maps[sp_idx[rows], k]) for k in range(3))
            out[rows] = ramp_weight(t[rows], o, w, c, self.sharpness)
        return out

    def decode_image(self, view_dir, light_dir, age) -> np.ndarray:
        """(H, W, channels) float32: the package's image for one view, light and age, at texel centres."""
        m = self.manifest
        ang_idx, ang_w = self.angular_taps(np.reshape(view_dir, (1, 3)), np.reshape(light_dir, (1, 3)))
        i0, i1, t = temporal_weights(m.ages, age)
        image = np.zeros((m.height, m.width, len(m.channels)), dtype=np.float64)
        later = np.full((m.height, m.width), t[0])
        if self.mode == "warped" and i1[0] > i0[0]:
            from ..format.interp import ramp_weight

            maps = self.package.time_warp(int(i0[0]))
            later = ramp_weight(t[0], maps[..., 0], maps[..., 1], maps[..., 2], self.sharpness)
        for step, weight in ((int(i0[0]), 1.0 - later), (int(i1[0]), later)):
            if not weight.any():
                continue
            for ch in range(len(m.channels) if self.residual else 0):
                f = self._factors(step, ch)
                mean, angular = _angular_interp(f, ang_idx[0], ang_w[0])
                coeff = f.singular_values * angular
                image[:, :, ch] += weight * (mean + f.spatial.astype(np.float64) @ coeff)
            if self.package.has_analytic:
                texels = m.height * m.width
                layer = self._layer_taps(step, np.arange(texels)[:, None], np.ones((texels, 1)),
                                         np.broadcast_to(np.reshape(view_dir, (1, 3)), (texels, 3)),
                                         np.broadcast_to(np.reshape(light_dir, (1, 3)), (texels, 3)),
                                         np.broadcast_to(ang_idx, (texels, 9)), np.broadcast_to(ang_w, (texels, 9)))[:, 0]
                image += np.asarray(weight)[..., None] * layer.reshape(m.height, m.width, 3)
        return image.astype(np.float32)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _angular_interp(f: ChannelFactors, idx: np.ndarray, w: np.ndarray):
    """Interpolated mean (...,) and angular coefficients (..., c) at flat angular indices."""
    mean = f.mean.reshape(-1).astype(np.float64)[idx]
    angular = f.angular.reshape(-1, f.components).astype(np.float64)[idx]
    return (mean * w).sum(axis=-1), np.einsum("...t,...tc->...c", w, angular)


def _vertex_values(f: ChannelFactors, sp_idx, sp_w, ang_idx) -> np.ndarray:
    """(n, 9): the value at each angular tap alone, the spatial factors bilinear at uv."""
    spatial = f.spatial.reshape(-1, f.components).astype(np.float64)[sp_idx]  # (n, 4, c)
    spatial = np.einsum("nt,ntc->nc", sp_w, spatial) * f.singular_values
    mean = f.mean.reshape(-1).astype(np.float64)[ang_idx]
    angular = f.angular.reshape(-1, f.components).astype(np.float64)[ang_idx]  # (n, 9, c)
    return mean + np.einsum("nc,nac->na", spatial, angular)


def _evaluate(f: ChannelFactors, sp_idx, sp_w, ang_idx, ang_w) -> np.ndarray:
    # value is bilinear in (spatial, angular) factors, so it is the taps' values weighted: the
    # weighted sum of the 4 x 9 reconstructed samples
    return np.einsum("na,na->n", ang_w, _vertex_values(f, sp_idx, sp_w, ang_idx))


def decode(package: Package, uv, view_dir, light_dir, age, components: int | None = None, mode: str = "linear",
           sharpness: float = 1.0, analytic: str = "exact") -> np.ndarray:
    """Linear RGB (N, channels) float32 reflectance factor of `package` at N queries (see Decoder.decode)."""
    return Decoder(package, components, mode, sharpness, analytic).decode(uv, view_dir, light_dir, age)
