"""The Principled BSDF of tvbtf.shading.principled in torch: the same arithmetic, batched and
differentiable, for fitting on a --device. tests/test_principled.py holds the two equal.

Inputs are tensors broadcasting against the directions' leading shape (colours with a last
axis of 3); directions (..., 3) in the shading frame. Returns f * cos(theta_light), (..., 3).
"""

from __future__ import annotations

import itertools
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
    first, each in [0, 1] and broadcasting to one shape; differentiable in the coords.

    Multilinear interpolation is separable, so the table is interpolated one axis at a time, in
    the order that reads the fewest values (_lookup_work): per-texel coordinates (roughness,
    IOR) then reduce the table per texel before the per-column one (the view's cosine) is read,
    instead of reading 2^axes corners at every (texel, column)."""
    coords = [torch.as_tensor(c, dtype=table.dtype, device=table.device) for c in coords]
    nd = max(c.ndim for c in coords)
    coords = [c.reshape((1,) * (nd - c.ndim) + tuple(c.shape)) for c in coords]
    order = min(itertools.permutations(range(len(coords))), key=lambda o: _lookup_work(table.shape, coords, o))
    t = table.permute(order).reshape((1,) * nd + tuple(table.shape[a] for a in order))
    lead = (1,) * nd
    for axis in order:
        c, n = coords[axis], table.shape[axis]
        lead = torch.broadcast_shapes(lead, c.shape)
        rest = tuple(t.shape[nd + 1:])
        u = c.clamp(0.0, 1.0) * (n - 1)
        i = torch.clamp(u.detach().floor().long(), 0, n - 1)
        frac = (u - i.to(u.dtype)).expand(lead).reshape(lead + (1,) * len(rest))
        source = t.expand(lead + tuple(t.shape[nd:]))

        def read(index):
            index = index.expand(lead).reshape(lead + (1,) * (len(rest) + 1)).expand(lead + (1,) + rest)
            return torch.gather(source, nd, index)[(slice(None),) * nd + (0,)]

        # lead + rest: the next axis is the first after the lead
        t = torch.lerp(read(i), read(torch.clamp(i + 1, max=n - 1)), frac)
    return t


def _lookup_work(shape, coords, order) -> int:
    """Values `lookup` reads interpolating the table's axes in that order."""
    lead, work = (1,) * coords[0].ndim, 0
    for k, axis in enumerate(order):
        lead = torch.broadcast_shapes(lead, coords[axis].shape)
        work += math.prod(lead) * math.prod(shape[a] for a in order[k + 1:])
    return work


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


def _lambda(x, y, z, ax, ay):
    """Smith's Lambda of GGX for a direction of components x, y, z (..., 1) in the lobe's frame."""
    t2 = (ax * ax * x * x + ay * ay * y * y) / (z * z).clamp_min(1e-30)
    return 0.5 * (torch.sqrt(1.0 + t2) - 1.0)


def ggx_terms(view, light, ax, ay, rotation=None):
    """(h.v, D G / (4 cos_v)) of a GGX reflection lobe, (..., 1) each, the second 0 where the
    lobe is not defined (below the horizon, or too sharp); rotation (cos, sin) of the angle the
    lobe's x axis turns from the frame's. One lobe's terms serve every Fresnel it is seen with."""
    h = view + light
    h = h / torch.linalg.vector_norm(h, dim=-1, keepdim=True).clamp_min(1e-30)
    cos_v, cos_l = view[..., 2:3], light[..., 2:3]
    hx, hy, vx, vy, lx, ly = h[..., 0:1], h[..., 1:2], view[..., 0:1], view[..., 1:2], light[..., 0:1], light[..., 1:2]
    if rotation is not None:
        c, s = rotation
        hx, hy = c * hx + s * hy, c * hy - s * hx
        vx, vy = c * vx + s * vy, c * vy - s * vx
        lx, ly = c * lx + s * ly, c * ly - s * lx
    hs2 = (hx / ax) ** 2 + (hy / ay) ** 2 + h[..., 2:3] ** 2
    d = 1.0 / (math.pi * ax * ay * hs2 ** 2)
    g2 = 1.0 / (1.0 + _lambda(vx, vy, cos_v, ax, ay) + _lambda(lx, ly, cos_l, ax, ay))
    dg = d * g2 / (4.0 * cos_v.clamp_min(1e-30))
    ok = (cos_v > 0.0) & (cos_l >= 0.0) & (ax * ay > ref.ROUGHNESS_SQ_THRESHOLD)
    return (h * view).sum(-1, keepdim=True), torch.where(ok, dg, torch.zeros_like(dg))


def ggx_reflection(view, light, ax, ay, fresnel):
    cos_hv, dg = ggx_terms(view, light, ax, ay)
    return fresnel(cos_hv) * dg


def _layering(albedo, weight):
    ratio = torch.where(weight > 0.0, albedo / torch.where(weight > 0.0, weight, torch.ones_like(weight)),
                        torch.zeros_like(weight))
    return weight * (1.0 - ratio.amax(-1, keepdim=True)).clamp(0.0, 1.0)


def _as(x, like):
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def _scalar(x, like):
    """A scalar input as a tensor like `like`, given a last axis of 1 against the colours'."""
    x = _as(x, like)
    return x[..., None] if x.ndim else x


def _unit(v):
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)


def valid_specular_normal(view: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
    """tvbtf.shading.principled.valid_specular_normal: the normal Cycles' glossy lobes use."""
    iz = view[..., 2:3]
    mirror_z = 2.0 * (normal * view).sum(-1, keepdim=True) * normal[..., 2:3] - iz
    threshold = torch.clamp(0.9 * iz, max=0.01)
    side = torch.cat([normal[..., 0:2], torch.zeros_like(normal[..., 2:3])], -1)
    side_len = torch.linalg.vector_norm(side, dim=-1, keepdim=True)
    x_axis = torch.where(side_len > 1e-12, side / side_len.clamp_min(1e-300), normal)
    ix = (view * x_axis).sum(-1, keepdim=True)
    a = ix * ix + iz * iz
    b = 2.0 * (a + iz * threshold)
    c = (threshold + iz) ** 2
    root = torch.sqrt((b * b - 4.0 * a * c).clamp_min(0.0))
    nz2 = 0.25 * torch.where(ix < 0, b + root, b - root) / a.clamp_min(1e-300)
    up = torch.zeros_like(x_axis)
    up[..., 2] = 1.0
    raised = torch.sqrt((1.0 - nz2).clamp_min(0.0)) * x_axis + torch.sqrt(nz2.clamp_min(0.0)) * up
    return torch.where(mirror_z >= threshold, normal, raised)


def bump_shadowing(normal: torch.Tensor, light: torch.Tensor) -> torch.Tensor:
    """tvbtf.shading.principled.bump_shadowing: the diffuse's shadowing for a Normal input."""
    cos_d = normal[..., 2:3].abs().clamp(0.0, 1.0)
    alpha2 = (0.125 * (1.0 - cos_d * cos_d) / (cos_d * cos_d).clamp_min(1e-300)).clamp(0.0, 1.0)
    cos_i = light[..., 2:3].abs()
    tan2_i = (1.0 - cos_i * cos_i) / (cos_i * cos_i).clamp_min(1e-12)
    g = 2.0 / (1.0 + torch.sqrt(1.0 + alpha2 * tan2_i))
    return torch.where((cos_d >= 1.0) | (cos_i >= 1.0), torch.ones_like(g),
                       torch.where(cos_i < 1e-6, torch.zeros_like(g), g))


def turned_tangent(normal: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """tvbtf.shading.principled.turned_tangent: +x turned by `angle` (..., 1) about `normal`."""
    c, s = torch.cos(angle), torch.sin(angle)
    x = torch.zeros_like(normal)
    x[..., 0] = 1.0
    return x * c + torch.linalg.cross(normal, x) * s + normal * normal[..., 0:1] * (1.0 - c)


def in_frame(d: torch.Tensor, normal: torch.Tensor, tangent: torch.Tensor) -> torch.Tensor:
    """tvbtf.shading.principled.in_frame: d in the frame about `normal` with `tangent` as x."""
    x_axis = _unit(tangent - normal * (normal * tangent).sum(-1, keepdim=True))
    y_axis = torch.linalg.cross(normal, x_axis)
    return torch.cat([(d * x_axis).sum(-1, keepdim=True), (d * y_axis).sum(-1, keepdim=True),
                      (d * normal).sum(-1, keepdim=True)], -1)


def evaluate(view: torch.Tensor, light: torch.Tensor, base_color, metallic=0.0, roughness=0.5, ior=1.5,
             specular_ior_level=0.5, specular_tint=1.0, anisotropic=0.0, anisotropic_rotation=0.0,
             coat_weight=0.0, coat_roughness=0.03, coat_ior=1.5, coat_tint=1.0, normal=None) -> torch.Tensor:
    """f * cos(theta_light), (..., 3); scalar inputs (...,) or floats, colours (..., 3) or
    floats. Lobes are always evaluated (no weight cutoff): a zero weight gives zero. A coat_weight
    of the number 0 (not a tensor) skips the coat, which then adds nothing and dims nothing: the
    Schlick-coat model's base, evaluated at every step of a fit. The result then does not
    depend on the coat's other inputs (torch.autograd.grad of them needs allow_unused=True).
    normal: the Normal input (..., 3), unit, in the surface's frame, or None for the surface's
    own (tvbtf.shading.principled: what Cycles does with it); Coat Normal stays the surface's."""
    t = lambda x: _as(x, view)  # noqa: E731
    e_table, eavg_table, s_table = tables(view.device, view.dtype)
    mu = view[..., 2:3].clamp(0.0, 1.0)
    base = t(base_color).clamp_min(0.0)
    # the layers' weight and the sum start as scalars and take the shapes of what scales them:
    # a per-texel weight stays per texel instead of being carried at every (texel, column, channel)
    weight = torch.ones((), dtype=view.dtype, device=view.device)
    total = torch.zeros((), dtype=view.dtype, device=view.device)

    if not (isinstance(coat_weight, (int, float)) and coat_weight == 0):
        total, weight = _principled_coat(view, light, mu, weight, total, coat_weight, coat_roughness, coat_ior,
                                         coat_tint, e_table, eavg_table, s_table)
    diffuse_cos, rotation = light[..., 2:3].clamp_min(0.0), anisotropic_rotation
    if normal is not None:  # the layers below the coat about the Normal input
        normal = _unit(_as(normal, view))
        glossy = valid_specular_normal(view, normal)
        cos_n = (normal * light).sum(-1, keepdim=True)
        same_side = (light[..., 2:3] * normal[..., 2:3] * cos_n) >= 0.0
        diffuse_cos = torch.where(same_side, cos_n.clamp_min(0.0) * bump_shadowing(normal, light),
                                  torch.zeros_like(cos_n))
        tangent = turned_tangent(normal, _scalar(anisotropic_rotation, view) * (2.0 * math.pi))
        view, light = in_frame(view, glossy, tangent), in_frame(light, glossy, tangent)
        mu = view[..., 2:3].clamp(0.0, 1.0)
        rotation = 0.0  # the tangent above is turned already
    return _base_layers(view, light, mu, base, weight, total, metallic, roughness, ior, specular_ior_level,
                        specular_tint, anisotropic, rotation, s_table, diffuse_cos)


def _principled_coat(view, light, mu, weight, total, coat_weight, coat_roughness, coat_ior, coat_tint,
                     e_table, eavg_table, s_table):
    """The Principled BSDF's own coat: its lobe added to total, the weight left for the layers under it."""
    t = lambda x: _as(x, view)  # noqa: E731
    scalar = lambda x: _scalar(x, view)  # noqa: E731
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
    return total, weight


def _base_layers(view, light, mu, base, weight, total, metallic, roughness, ior, specular_ior_level, specular_tint,
                 anisotropic, anisotropic_rotation, s_table, diffuse_cos):
    """Metal, dielectric specular and diffuse under the coat's weight, added to total."""
    t = lambda x: _as(x, view)  # noqa: E731
    scalar = lambda x: _scalar(x, view)  # noqa: E731
    alpha = scalar(roughness).clamp(0.0, 1.0) ** 2
    aniso = scalar(anisotropic).clamp(0.0, 1.0)
    aspect = torch.sqrt(1.0 - 0.9 * aniso)
    ax, ay = (alpha / aspect).clamp(0.0, 1.0), (alpha * aspect).clamp(0.0, 1.0)
    angle = scalar(anisotropic_rotation) * 2.0 * math.pi
    # the metal and the dielectric specular are one lobe seen through two Fresnels
    cos_hv, dg = ggx_terms(view, light, ax, ay, (torch.cos(angle), torch.sin(angle)))

    metallic = scalar(metallic).clamp(0.0, 1.0)
    f0m = base.clamp(max=1.0)
    f82 = t(specular_tint).clamp(0.0, 1.0)
    total = total + metallic * weight * (fresnel_f82_tint(cos_hv, f0m, f82) * dg)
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
    spec = blend_fresnel(cos_hv) * dg
    total = total + torch.where(has_spec, weight * spec, torch.zeros_like(spec))
    z = torch.sqrt(((eta - 1.0) / (eta + 1.0)).abs())
    s = lookup(s_table, z, mu, torch.sqrt(torch.sqrt(ax * ay)))
    weight = torch.where(has_spec, _layering(weight * (tinted + (1.0 - tinted) * s), weight), weight)

    out = total + base * weight * diffuse_cos / math.pi
    shape = torch.broadcast_shapes(view.shape, light.shape, out.shape)
    return out if out.shape == shape else out.expand(shape).clone()


def schlick_fresnel_of_view(view: torch.Tensor) -> torch.Tensor:
    """(..., 1) Schlick's Fresnel of the coat at the view's cosine (F0 SCHLICK_COAT_F0)."""
    return ref.SCHLICK_COAT_F0 + (1.0 - ref.SCHLICK_COAT_F0) * (1.0 - view[..., 2:3].abs()).clamp(0.0, 1.0) ** 5


def schlick_coat_lobe(view: torch.Tensor, light: torch.Tensor, coat_roughness) -> torch.Tensor:
    """(..., 3) the Schlick coat's GGX lobe (f cos) at full weight."""
    t = lambda x: _as(x, view)  # noqa: E731
    scalar = lambda x: _scalar(x, view)  # noqa: E731
    a = scalar(coat_roughness).clamp(0.0, 1.0) ** 2
    f0, white = t([ref.SCHLICK_COAT_F0] * 3), t([1.0] * 3)
    return ggx_reflection(view, light, a, a, lambda c: fresnel_f82_tint(c, f0, white))


def schlick_coat_mix(base: torch.Tensor, lobe: torch.Tensor, fresnel: torch.Tensor, coat_weight) -> torch.Tensor:
    """The Schlick-coat model of its parts: base (the BSDF with its own coat off) dimmed by
    1 - w F(view), plus w times the lobe."""
    w = _as(coat_weight, base)
    w = (w[..., None] if w.ndim else w).clamp(0.0, 1.0)
    return base * (1.0 - w * fresnel) + w * lobe


def evaluate_schlick_coat(view: torch.Tensor, light: torch.Tensor, base_color, coat_weight=0.0, coat_roughness=0.03,
                          **inputs) -> torch.Tensor:
    """The Schlick-coat model (tvbtf.shading.principled.evaluate_schlick_coat): `evaluate` with
    its coat off, dimmed by 1 - w F(view), plus w times a GGX lobe of Schlick's Fresnel."""
    base = evaluate(view, light, base_color, coat_weight=0.0, **inputs)
    return schlick_coat_mix(base, schlick_coat_lobe(view, light, coat_roughness), schlick_fresnel_of_view(view),
                            coat_weight)


MODELS = {ref.ANALYTIC_MODEL: evaluate, ref.SCHLICK_COAT_MODEL: evaluate_schlick_coat}
