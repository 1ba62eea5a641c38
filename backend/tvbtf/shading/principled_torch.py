"""The Principled BSDF of tvbtf.shading.principled in torch: the same arithmetic, batched and
differentiable, for fitting on a --device. tests/test_principled.py holds the two equal.

Inputs are tensors broadcasting against the directions' leading shape (colours with a last
axis of 3); directions (..., 3) in the shading frame. Returns f * cos(theta_light), (..., 3).
"""

from __future__ import annotations

import math

import torch

from . import principled as ref

_TABLES: dict[tuple, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}


def tables(device, dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(E [mu, rough], Eavg [rough], s [F0^(1/4), mu, rough]) on device, built once."""
    key = (str(device), dtype)
    if key not in _TABLES:
        e, eavg = ref.ggx_e_tables()
        _TABLES[key] = tuple(torch.as_tensor(t, dtype=dtype, device=device) for t in (e, eavg, ref.ggx_ior_s_table()))
    return _TABLES[key]


def lookup(table: torch.Tensor, *coords: torch.Tensor) -> torch.Tensor:
    """Node-centred multilinear interpolation (Cycles' lookup_table_read), coords outermost
    first, each in [0, 1] and broadcast to one shape; differentiable in the coords."""
    coords = torch.broadcast_tensors(*coords)
    base, frac = [], []
    for axis, c in enumerate(coords):
        n = table.shape[axis]
        u = c.clamp(0.0, 1.0) * (n - 1)
        i = torch.clamp(u.detach().floor().long(), 0, n - 1)
        base.append(i)
        frac.append(u - i.to(u.dtype))
    out = torch.zeros_like(coords[0])
    for corner in range(1 << len(coords)):
        w = torch.ones_like(coords[0])
        index = []
        for axis in range(len(coords)):
            up = (corner >> axis) & 1
            index.append(torch.clamp(base[axis] + up, max=table.shape[axis] - 1))
            w = w * (frac[axis] if up else 1.0 - frac[axis])
        out = out + w * table[tuple(index)]
    return out


def f0_from_ior(ior):
    return ((ior - 1.0) / (ior + 1.0)) ** 2


def ior_from_f0(f0):
    s = torch.sqrt(f0.clamp(0.0, ref.F0_MAX))
    return (1.0 + s) / (1.0 - s)


def fresnel_dielectric(cos_i, eta):
    c = cos_i.abs()
    g2 = eta * eta - 1.0 + c * c
    g = torch.sqrt(g2.clamp_min(1e-30))
    a = (g - c) / (g + c).clamp_min(1e-30)
    b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0).clamp_min(1e-30)
    return torch.where(g2 > 0.0, 0.5 * a * a * (1.0 + b * b), torch.ones_like(g2))


def fresnel_f82_tint(cos_i, f0, f82):
    f = 6.0 / 7.0
    b = (f0 + (1.0 - f0) * f ** 5) * (7.0 / f ** 6) * (1.0 - f82)
    s = (1.0 - cos_i).clamp(0.0, 1.0)
    return (f0 + (1.0 - f0) * s ** 5 - b * cos_i * s ** 6).clamp(0.0, 1.0)


def _lambda(v, ax, ay):
    z2 = (v[..., 2:3] ** 2).clamp_min(1e-30)
    t2 = (ax * ax * v[..., 0:1] ** 2 + ay * ay * v[..., 1:2] ** 2) / z2
    return 0.5 * (torch.sqrt(1.0 + t2) - 1.0)


def ggx_reflection(view, light, ax, ay, fresnel):
    h = view + light
    h = h / torch.linalg.vector_norm(h, dim=-1, keepdim=True).clamp_min(1e-30)
    cos_v, cos_l = view[..., 2:3], light[..., 2:3]
    hs2 = (h[..., 0:1] / ax) ** 2 + (h[..., 1:2] / ay) ** 2 + h[..., 2:3] ** 2
    d = 1.0 / (math.pi * ax * ay * hs2 ** 2)
    g2 = 1.0 / (1.0 + _lambda(view, ax, ay) + _lambda(light, ax, ay))
    value = fresnel((h * view).sum(-1, keepdim=True)) * d * g2 / (4.0 * cos_v.clamp_min(1e-30))
    ok = (cos_v > 0.0) & (cos_l >= 0.0) & (ax * ay > ref.ROUGHNESS_SQ_THRESHOLD)
    return torch.where(ok, value, torch.zeros_like(value))


def _layering(albedo, weight):
    ratio = torch.where(weight > 0.0, albedo / torch.where(weight > 0.0, weight, torch.ones_like(weight)),
                        torch.zeros_like(weight))
    return weight * (1.0 - ratio.amax(-1, keepdim=True)).clamp(0.0, 1.0)


def _as(x, like):
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def evaluate(view: torch.Tensor, light: torch.Tensor, base_color, metallic=0.0, roughness=0.5, ior=1.5,
             specular_ior_level=0.5, specular_tint=1.0, anisotropic=0.0, anisotropic_rotation=0.0,
             coat_weight=0.0, coat_roughness=0.03, coat_ior=1.5, coat_tint=1.0) -> torch.Tensor:
    """f * cos(theta_light), (..., 3); scalar inputs (...,) or floats, colours (..., 3) or
    floats. Lobes are always evaluated (no weight cutoff): a zero weight gives zero."""
    t = lambda x: _as(x, view)  # noqa: E731
    scalar = lambda x: t(x)[..., None] if t(x).ndim else t(x)  # noqa: E731
    e_table, eavg_table, s_table = tables(view.device, view.dtype)
    mu = view[..., 2:3].clamp(0.0, 1.0)
    base = t(base_color).clamp_min(0.0)
    weight = torch.ones(torch.broadcast_shapes(view.shape, light.shape), dtype=view.dtype, device=view.device)
    total = torch.zeros_like(weight)

    coat_w = scalar(coat_weight).clamp_min(0.0)
    coat_ior = scalar(coat_ior).clamp_min(1.0)
    coat_rough = scalar(coat_roughness).clamp(0.0, 1.0)
    e = lookup(e_table, mu, coat_rough)
    eavg = lookup(eavg_table, coat_rough)
    fss = (coat_ior - 1.0) / (4.08567 + 1.00071 * coat_ior)
    fms = fss * eavg / (1.0 - fss * (1.0 - eavg))
    lobe_w = coat_w * weight * (e + fms * (1.0 - e))
    ca = coat_rough ** 2
    total = total + lobe_w / e.clamp_min(1e-30) * ggx_reflection(view, light, ca, ca,
                                                                 lambda c: fresnel_dielectric(c, coat_ior))
    z = torch.sqrt(((coat_ior - 1.0) / (coat_ior + 1.0)).abs())
    s = lookup(s_table, z, mu, coat_rough)
    f0c = f0_from_ior(coat_ior)
    albedo = torch.where(coat_ior > 1.0, lobe_w * (f0c + (1.0 - f0c) * s), torch.zeros_like(lobe_w))
    weight = _layering(albedo, weight)
    tint = t(coat_tint).clamp_min(0.0)
    cos_t = torch.sqrt((1.0 - (1.0 - mu * mu) / (coat_ior * coat_ior)).clamp_min(1e-30))
    weight = weight * (1.0 + (tint ** (1.0 / cos_t) - 1.0) * coat_w)

    alpha = scalar(roughness).clamp(0.0, 1.0) ** 2
    aniso = scalar(anisotropic).clamp(0.0, 1.0)
    aspect = torch.sqrt(1.0 - 0.9 * aniso)
    ax, ay = (alpha / aspect).clamp(0.0, 1.0), (alpha * aspect).clamp(0.0, 1.0)
    angle = scalar(anisotropic_rotation) * 2.0 * math.pi
    c, s_ = torch.cos(angle), torch.sin(angle)

    def turn(v):
        x, y = c * v[..., 0:1] + s_ * v[..., 1:2], -s_ * v[..., 0:1] + c * v[..., 1:2]
        return torch.cat(torch.broadcast_tensors(x, y, v[..., 2:3]), -1)

    lobe_view, lobe_light = turn(view), turn(light)

    metallic = scalar(metallic).clamp(0.0, 1.0)
    f0m = base.clamp(max=1.0)
    f82 = t(specular_tint).clamp(0.0, 1.0)
    total = total + metallic * weight * ggx_reflection(lobe_view, lobe_light, ax, ay,
                                                       lambda cos: fresnel_f82_tint(cos, f0m, f82))
    weight = weight * (1.0 - metallic)

    ior = scalar(ior).clamp_min(1e-5)
    level = scalar(specular_ior_level).clamp_min(0.0)
    f0 = f0_from_ior(ior) * 2.0 * level  # = F0 itself at the default level 0.5
    eta = ior_from_f0(f0)
    eta = torch.where(ior < 1.0, 1.0 / eta, eta)
    tinted = (f0 * t(specular_tint).clamp_min(0.0)).clamp(0.0, 1.0)
    f0_eta = f0_from_ior(eta)

    def blend_fresnel(cos):
        s = ((fresnel_dielectric(cos, eta) - f0_eta) / (1.0 - f0_eta).clamp_min(1e-30)).clamp(0.0, 1.0)
        return tinted + (1.0 - tinted) * s

    has_spec = eta != 1.0
    spec = ggx_reflection(lobe_view, lobe_light, ax, ay, blend_fresnel)
    total = total + torch.where(has_spec, weight * spec, torch.zeros_like(spec))
    z = torch.sqrt(((eta - 1.0) / (eta + 1.0)).abs())
    s = lookup(s_table, z, mu, torch.sqrt(torch.sqrt(ax * ay)))
    weight = torch.where(has_spec, _layering(weight * (tinted + (1.0 - tinted) * s), weight), weight)

    return total + base * weight * light[..., 2:3].clamp_min(0.0) / math.pi


def evaluate_schlick_coat(view: torch.Tensor, light: torch.Tensor, base_color, coat_weight=0.0, coat_roughness=0.03,
                          **inputs) -> torch.Tensor:
    """The Schlick-coat model (tvbtf.shading.principled.evaluate_schlick_coat): `evaluate` with
    its coat off, dimmed by 1 - w F(view), plus w times a GGX lobe of Schlick's Fresnel."""
    t = lambda x: _as(x, view)  # noqa: E731
    scalar = lambda x: t(x)[..., None] if t(x).ndim else t(x)  # noqa: E731
    w = scalar(coat_weight).clamp(0.0, 1.0)
    a = scalar(coat_roughness).clamp(0.0, 1.0) ** 2
    f0, white = t([ref.SCHLICK_COAT_F0] * 3), t([1.0] * 3)
    lobe = ggx_reflection(view, light, a, a, lambda c: fresnel_f82_tint(c, f0, white))
    base = evaluate(view, light, base_color, coat_weight=0.0, **inputs)
    fresnel = ref.SCHLICK_COAT_F0 + (1.0 - ref.SCHLICK_COAT_F0) * (1.0 - view[..., 2:3].abs()).clamp(0.0, 1.0) ** 5
    return base * (1.0 - w * fresnel) + w * lobe


MODELS = {ref.ANALYTIC_MODEL: evaluate, ref.SCHLICK_COAT_MODEL: evaluate_schlick_coat}
