"""Blender 5.0's Principled BSDF, reflection only, evaluated as Cycles evaluates it (numpy).

The configuration (docs/principled.md): distribution GGX (not Multiscatter GGX), no
transmission, subsurface, sheen, emission or thin film, Diffuse Roughness 0, Alpha 1, Coat
Normal the surface's own normal and Normal that or a normal map's (Principled.normal; what
Cycles does with it is below, "a normal map"). Inputs: Base Color, Metallic, Roughness, IOR,
Specular IOR Level, Specular Tint, Anisotropic, Anisotropic Rotation (about the normal, from
an explicit tangent), Coat Weight, Coat Roughness, Coat IOR, Coat Tint.

What Cycles does, and so what this does (from intern/cycles/kernel/svm/closure.h,
closure/bsdf_microfacet.h and bsdf_util.h of the 4.3-5.0 line; every lobe held to a Cycles
render in tests/test_principled.py):
- glossy lobes are GGX with height-correlated Smith shadowing, f cos = F D G2 / (4 cos_view),
  alpha = roughness^2, anisotropy stretching alpha by 1/sqrt(1 - 0.9 a) along the tangent;
- layers from the top: the coat (exact dielectric Fresnel of Coat IOR, energy-compensated
  even in GGX mode), then the metal (F82-tint Fresnel, base colour at 0 degrees, Specular Tint
  at 82), then the dielectric specular (exact Fresnel of the IOR that Specular IOR Level gives,
  its normal-incidence end tinted), then a Lambertian diffuse of the base colour;
- each layer dims the ones below by one minus its directional albedo toward the *viewer*
  (the strongest colour channel of it), so the BSDF is not reciprocal, and the coat's tint
  absorbs along the refracted view ray only.
The albedos come from tables Cycles precomputes by Monte Carlo (scene/shader.tables); here the
same integrals are computed by quadrature at the same grid nodes and read with the same
node-centred linear interpolation, which matches Cycles' values to about 1e-4.

Directions are in the shading frame (x the tangent, z the normal), (..., 3) unit vectors;
`evaluate` returns f * cos(theta_light), (..., 3), per unit irradiance (a Cycles sun of
strength 1 over the surface gives this radiance). The package's quantity, the reflectance
factor, is pi times it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from functools import lru_cache

import numpy as np

from ..format.schema import ANALYTIC_MODEL, SCHLICK_COAT_F0, SCHLICK_COAT_MODEL

WEIGHT_CUTOFF = 1e-5  # Cycles skips closures lighter than this (kernel/svm/types.h)
ROUGHNESS_SQ_THRESHOLD = 2e-10  # alpha_x * alpha_y at or below it: a mirror with no eval
F0_MAX = 0.99  # ior_from_F0 clamps F0 here


@dataclass
class Principled:
    """The node's inputs; each broadcasts against the directions' leading shape (colours
    carry a last axis of 3). Defaults are the node's."""

    base_color: np.ndarray | float = 0.8
    metallic: np.ndarray | float = 0.0
    roughness: np.ndarray | float = 0.5
    ior: np.ndarray | float = 1.5
    specular_ior_level: np.ndarray | float = 0.5
    specular_tint: np.ndarray | float = 1.0
    anisotropic: np.ndarray | float = 0.0
    anisotropic_rotation: np.ndarray | float = 0.0
    coat_weight: np.ndarray | float = 0.0
    coat_roughness: np.ndarray | float = 0.03
    coat_ior: np.ndarray | float = 1.5
    coat_tint: np.ndarray | float = 1.0
    # the Normal input, (..., 3) unit vectors in the surface's frame (a normal map's normal);
    # None: the surface's own. Coat Normal stays the surface's.
    normal: np.ndarray | None = None

    COLOURS = ("base_color", "specular_tint", "coat_tint")

    def arrays(self) -> dict[str, np.ndarray]:
        """Every input as float64, colours and the normal (..., 3), scalars (..., 1), so all
        broadcast; no "normal" when it is the surface's own."""
        out = {}
        for f in fields(self):
            if f.name == "normal":
                if self.normal is not None:
                    out["normal"] = np.asarray(self.normal, np.float64)
                continue
            v = np.asarray(getattr(self, f.name), np.float64)
            if f.name in self.COLOURS:
                out[f.name] = np.broadcast_to(v[..., None], v.shape + (3,)) if v.ndim == 0 else v
            else:
                out[f.name] = v[..., None]
        return out


# ----------------------------------------------------------------------------- Fresnel


def f0_from_ior(ior):
    return ((ior - 1.0) / (ior + 1.0)) ** 2


def ior_from_f0(f0):
    s = np.sqrt(np.clip(f0, 0.0, F0_MAX))
    return (1.0 + s) / (1.0 - s)


def fresnel_dielectric(cos_i, eta):
    """Unpolarised reflectance of a dielectric of relative index eta at incidence cosine cos_i
    (1 under total internal reflection)."""
    c = np.abs(cos_i)
    g2 = eta * eta - 1.0 + c * c
    g = np.sqrt(np.maximum(g2, 0.0))
    a = (g - c) / np.maximum(g + c, 1e-300)
    b = (c * (g + c) - 1.0) / np.maximum(c * (g - c) + 1.0, 1e-300)
    return np.where(g2 > 0.0, 0.5 * a * a * (1.0 + b * b), 1.0)


def dielectric_blend(cos_i, eta):
    """(F(cos_i) - F0) / (1 - F0) clipped to [0, 1]: where a dielectric's Fresnel stands
    between its normal-incidence value and 1 (Cycles' generalized-Schlick "real Fresnel" mode)."""
    f0 = f0_from_ior(eta)
    return np.clip((fresnel_dielectric(cos_i, eta) - f0) / np.maximum(1.0 - f0, 1e-300), 0.0, 1.0)


def fresnel_f82_tint(cos_i, f0, f82):
    """The F82-tint metal Fresnel (Hoffman; Adobe Standard Material): Schlick from f0, bent so
    that at cos = 1/7 (about 82 degrees) it is Schlick times f82."""
    f = 6.0 / 7.0
    schlick_f = f0 + (1.0 - f0) * f ** 5
    b = schlick_f * (7.0 / f ** 6) * (1.0 - f82)
    s = np.clip(1.0 - cos_i, 0.0, 1.0)
    return np.clip(f0 + (1.0 - f0) * s ** 5 - b * cos_i * s ** 6, 0.0, 1.0)


# ----------------------------------------------------------------------------- GGX


def _lambda(v, ax, ay):
    """Smith's Lambda for GGX along direction v (..., 3) in the lobe's frame."""
    z2 = np.maximum(v[..., 2:3] ** 2, 1e-300)
    t2 = (ax * ax * v[..., 0:1] ** 2 + ay * ay * v[..., 1:2] ** 2) / z2
    return 0.5 * (np.sqrt(1.0 + t2) - 1.0)


def ggx_reflection(view, light, ax, ay, fresnel):
    """F D G2 / (4 cos_view): one glossy lobe's f * cos(theta_light), (..., C), with fresnel a
    function of the half-vector cosine returning (..., C). Zero below either horizon and for
    mirror-like lobes, as in Cycles' eval."""
    h = view + light
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-300)
    cos_v, cos_l = view[..., 2:3], light[..., 2:3]
    hs = np.concatenate([h[..., 0:1] / ax, h[..., 1:2] / ay, h[..., 2:3]], axis=-1)
    d = 1.0 / (np.pi * ax * ay * np.sum(hs * hs, axis=-1, keepdims=True) ** 2)
    g2 = 1.0 / (1.0 + _lambda(view, ax, ay) + _lambda(light, ax, ay))
    value = fresnel(np.sum(h * view, axis=-1, keepdims=True)) * d * g2 / (4.0 * np.maximum(cos_v, 1e-300))
    ok = (cos_v > 0.0) & (cos_l >= 0.0) & (ax * ay > ROUGHNESS_SQ_THRESHOLD)
    return np.where(ok, value, 0.0)


# ----------------------------------------------------------------------------- albedo tables

# Cycles' grids (scene/shader.tables): x = roughness, y = cos(view), z = F0^(1/4); nodes at k / (n - 1)
E_NODES = 32
S_NODES = 16
QUADRATURE = 96  # points per axis over the visible normals (two-axis Gauss-Legendre x midpoint)


@lru_cache(maxsize=4)
def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return (x + 1.0) / 2.0, w / 2.0


def _visible_normal_quadrature(mu: float, alpha: float, n: int = QUADRATURE):
    """Points and weights for E over h ~ D_view (Heitz's distribution of visible normals) of an
    isotropic GGX lobe seen at cos(view) = mu: weights sum to 1 over the visible half-vectors.
    Returns (view-half cosine, reflected direction's z, weight), each (n, n), and the lobe's
    Smith Lambda as a function of a direction's cosine."""
    u, wu = _gauss_legendre(n)
    phi = (np.arange(n) + 0.5) / n * 2.0 * np.pi
    uu, pp = np.meshgrid(u, phi, indexing="ij")
    weight = np.outer(wu, np.full(n, 1.0 / n))
    # h ~ D(h) cos(theta_h) by inverting GGX's CDF: tan^2 = alpha^2 u / (1 - u)
    cos_h = 1.0 / np.sqrt(1.0 + alpha * alpha * uu / (1.0 - uu))
    sin_h = np.sqrt(1.0 - cos_h * cos_h)
    h = np.stack([sin_h * np.cos(pp), sin_h * np.sin(pp), cos_h], -1)
    view = np.array([np.sqrt(1.0 - mu * mu), 0.0, mu])
    vh = h @ view
    out_z = 2.0 * vh * cos_h - mu
    lam = lambda c: 0.5 * (np.sqrt(1.0 + alpha * alpha * np.maximum(1.0 / (c * c) - 1.0, 0.0)) - 1.0)
    g1 = 1.0 / (1.0 + lam(mu))
    # D_view(h) / (D(h) cos_h) = G1(view) max(0, v.h) / (mu cos_h)
    weight = weight * g1 * np.maximum(vh, 0.0) / (mu * cos_h)
    return vh, out_z, weight, lam


def _node(k: int, n: int, lo: float = 1e-4, hi: float = 1.0) -> float:
    return float(np.clip(k / (n - 1), lo, hi))


@lru_cache(maxsize=1)
def ggx_e_tables() -> tuple[np.ndarray, np.ndarray]:
    """E (32 x 32, [mu, roughness]): the single-scatter directional albedo of a white GGX lobe
    (Fresnel 1); Eavg (32, [roughness]) = integral of 2 mu E(mu). Cycles' ggx_E, ggx_Eavg."""
    e = np.zeros((E_NODES, E_NODES))
    for i in range(E_NODES):
        alpha = _node(i, E_NODES) ** 2
        for j in range(E_NODES):
            mu = _node(j, E_NODES)
            vh, out_z, weight, lam = _visible_normal_quadrature(mu, alpha)
            valid = (out_z > 0.0) & (vh > 0.0)
            g2_over_g1 = (1.0 + lam(mu)) / (1.0 + lam(mu) + lam(np.where(valid, out_z, 1.0)))
            e[j, i] = np.sum(np.where(valid, weight * g2_over_g1, 0.0))
    # Eavg over mu: Gauss-Legendre on the interpolated E is within the table's own accuracy
    mu, wm = _gauss_legendre(64)
    eavg = np.array([np.sum(wm * 2.0 * mu * _lookup(e[:, i], mu)) for i in range(E_NODES)])
    return np.clip(e, 0.0, 1.0), np.clip(eavg, 0.0, 1.0)


@lru_cache(maxsize=1)
def ggx_ior_s_table() -> np.ndarray:
    """s (16 x 16 x 16, [F0^(1/4), mu, roughness]): the mean over the visible normals of the
    Fresnel blend factor (F(v.h) - F0) / (1 - F0) of a dielectric, 0 where the reflection goes
    below the horizon; a dielectric layer's albedo toward the viewer is mix(F0, 1, s).
    Cycles' ggx_gen_schlick_ior_s."""
    s = np.zeros((S_NODES, S_NODES, S_NODES))
    etas = [ior_from_f0(_node(k, S_NODES, hi=0.99) ** 4) for k in range(S_NODES)]
    for i in range(S_NODES):
        rough = _node(i, S_NODES)
        for j in range(S_NODES):
            mu = _node(j, S_NODES)
            if rough <= 1e-4:  # a mirror: its one half-vector is the normal
                s[:, j, i] = [dielectric_blend(mu, eta) for eta in etas]
                continue
            vh, out_z, weight, _ = _visible_normal_quadrature(mu, rough * rough)
            valid = (out_z > 0.0) & (vh > 0.0)
            s[:, j, i] = [np.sum(np.where(valid, weight * dielectric_blend(vh, eta), 0.0)) for eta in etas]
    return np.clip(s, 0.0, 1.0)


def _lookup(table: np.ndarray, *coords: np.ndarray) -> np.ndarray:
    """Cycles' lookup_table_read_{2,3}D: coords outermost first ([z,] y, x), each broadcast
    to one shape; returns that shape."""
    coords = np.broadcast_arrays(*[np.asarray(c, np.float64) for c in coords])
    flat = [c.ravel() for c in coords]
    n = len(flat)
    # interpolate the outermost axis first, one query per element: gather the 2^n corners
    shape = table.shape
    idx0, frac = [], []
    for axis, c in enumerate(flat):
        u = np.clip(c, 0.0, 1.0) * (shape[axis] - 1)
        i = np.minimum(u.astype(np.int64), shape[axis] - 1)
        idx0.append(i)
        frac.append(u - i)
    out = np.zeros_like(flat[0])
    for corner in range(1 << n):
        w = np.ones_like(flat[0])
        index = []
        for axis in range(n):
            up = (corner >> axis) & 1
            index.append(np.minimum(idx0[axis] + up, shape[axis] - 1))
            w = w * (frac[axis] if up else 1.0 - frac[axis])
        out += w * table[tuple(index)]
    return out.reshape(coords[0].shape)


def dielectric_s(roughness, mu, eta):
    """The dielectric layer's Fresnel blend s toward the viewer (table lookup)."""
    z = np.sqrt(np.abs((eta - 1.0) / (eta + 1.0)))
    return _lookup(ggx_ior_s_table(), z, mu, roughness)


# ----------------------------------------------------------------------------- the BSDF


def _max_channel_layering(albedo, weight):
    """Cycles' closure_layering_weight: what passes below a layer of this albedo."""
    ratio = np.where(weight > 0.0, albedo / np.where(weight > 0.0, weight, 1.0), 0.0)
    return weight * np.clip(1.0 - ratio.max(axis=-1, keepdims=True), 0.0, 1.0)


def _alphas(p):
    alpha = np.clip(p["roughness"], 0.0, 1.0) ** 2
    aniso = np.clip(p["anisotropic"], 0.0, 1.0)
    aspect = np.sqrt(1.0 - 0.9 * aniso)
    ax = np.where(aniso > 0.0, alpha / aspect, alpha)
    ay = np.where(aniso > 0.0, alpha * aspect, alpha)
    return np.clip(ax, 0.0, 1.0), np.clip(ay, 0.0, 1.0)


def _rotate_about_normal(v, angle):
    """v (..., 3) rotated by angle (..., 1) about +z: the tangent frame turned by the node's
    Anisotropic Rotation (right-handed about the normal) seen from the turned frame."""
    c, s = np.cos(angle), np.sin(angle)
    return np.concatenate([c * v[..., 0:1] + s * v[..., 1:2], -s * v[..., 0:1] + c * v[..., 1:2], v[..., 2:3]],
                          axis=-1)


# ----------------------------------------------------------------------------- a normal map
# With a Normal input N other than the surface's normal Ng (+z), Cycles (closure/bsdf_util.h,
# closure/bsdf.h, svm/closure.h):
# - evaluates the glossy lobes about N raised toward Ng just enough that the view's mirror
#   direction stays min(0.9 cos view, 0.01) above the surface (ensure_valid_specular_reflection),
#   with the tangent made orthogonal to that normal;
# - evaluates the diffuse about N itself, times Conty Estevez et al.'s bump shadowing: GGX's
#   Smith G1 toward the light over the surface's normal, of alpha^2 = tan^2(angle(N, Ng)) / 8;
# - gives nothing where the light is on the other side of N than of Ng.


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def valid_specular_normal(view: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(..., 3) the normal Cycles' glossy lobes use for a Normal input `normal` seen from
    `view` (unit vectors in the surface's frame, the view above it)."""
    view, normal = np.broadcast_arrays(np.asarray(view, np.float64), np.asarray(normal, np.float64))
    iz = view[..., 2:3]
    mirror_z = 2.0 * np.sum(normal * view, -1, keepdims=True) * normal[..., 2:3] - iz
    threshold = np.minimum(0.9 * iz, 0.01)
    side = normal * np.array([1.0, 1.0, 0.0])
    side_len = np.linalg.norm(side, axis=-1, keepdims=True)
    x_axis = np.where(side_len > 1e-12, side / np.maximum(side_len, 1e-300), normal)
    ix = np.sum(view * x_axis, -1, keepdims=True)
    a = ix * ix + iz * iz
    b = 2.0 * (a + iz * threshold)
    c = (threshold + iz) ** 2
    root = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
    nz2 = 0.25 * np.where(ix < 0, b + root, b - root) / np.maximum(a, 1e-300)
    raised = np.sqrt(np.maximum(1.0 - nz2, 0.0)) * x_axis + np.sqrt(np.maximum(nz2, 0.0)) * np.array([0.0, 0.0, 1.0])
    return np.where(mirror_z >= threshold, normal, raised)


def bump_shadowing(normal: np.ndarray, light: np.ndarray) -> np.ndarray:
    """(..., 1) the diffuse's bump shadowing toward `light` for a Normal input `normal`."""
    cos_d = np.clip(np.abs(normal[..., 2:3]), 0.0, 1.0)
    alpha2 = np.clip(0.125 * (1.0 - cos_d * cos_d) / np.maximum(cos_d * cos_d, 1e-300), 0.0, 1.0)
    cos_i = np.abs(light[..., 2:3])
    tan2_i = (1.0 - cos_i * cos_i) / np.maximum(cos_i * cos_i, 1e-12)
    g = 2.0 / (1.0 + np.sqrt(1.0 + alpha2 * tan2_i))
    return np.where((cos_d >= 1.0) | (cos_i >= 1.0), 1.0, np.where(cos_i < 1e-6, 0.0, g))


def in_frame(d: np.ndarray, normal: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """Directions d (..., 3) of the surface's frame in the frame about `normal` whose x axis is
    `tangent` made orthogonal to it, as Cycles makes a closure's."""
    x_axis = _unit(tangent - normal * np.sum(normal * tangent, -1, keepdims=True))
    y_axis = np.cross(normal, x_axis)
    return np.stack([np.sum(d * x_axis, -1), np.sum(d * y_axis, -1), np.sum(d * normal, -1)], -1)


def turned_tangent(normal: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """The surface's tangent (+x) turned by `angle` (..., 1) about `normal` (Rodrigues, as
    Cycles turns the Principled BSDF's tangent about its Normal input before the lobes make it
    orthogonal to theirs)."""
    x = np.array([1.0, 0.0, 0.0])
    c, s = np.cos(angle), np.sin(angle)
    return x * c + np.cross(normal, np.broadcast_to(x, normal.shape)) * s + normal * normal[..., 0:1] * (1.0 - c)


def evaluate(params: Principled, view: np.ndarray, light: np.ndarray) -> np.ndarray:
    """f(view, light) * cos(theta_light), (..., 3), for unit directions (..., 3) in the shading
    frame (x the tangent, z the normal)."""
    p = params.arrays()
    view = np.asarray(view, np.float64)
    light = np.asarray(light, np.float64)
    shape = np.broadcast_shapes(view.shape[:-1], light.shape[:-1], *(a.shape[:-1] for a in p.values()))
    view, light = np.broadcast_to(view, shape + (3,)), np.broadcast_to(light, shape + (3,))
    normal = p.pop("normal", None)
    mu = np.clip(view[..., 2:3], 0.0, 1.0)
    base = np.maximum(p["base_color"], 0.0)
    weight = np.ones(shape + (3,))
    total = np.zeros(shape + (3,))

    # coat: isotropic, exact Fresnel of its IOR, energy-compensated (Kulla-Conty)
    coat_w = np.maximum(p["coat_weight"], 0.0)
    coat_ior = np.maximum(p["coat_ior"], 1.0)
    coat_rough = np.clip(p["coat_roughness"], 0.0, 1.0)
    if np.any(coat_w > WEIGHT_CUTOFF):
        e_table, eavg_table = ggx_e_tables()
        e = _lookup(e_table, mu, coat_rough)
        eavg = _lookup(eavg_table, coat_rough)
        fss = (coat_ior - 1.0) / (4.08567 + 1.00071 * coat_ior)
        fms = fss * eavg / (1.0 - fss * (1.0 - eavg))
        darkening = e + fms * (1.0 - e)
        lobe_w = np.where(coat_w > WEIGHT_CUTOFF, coat_w * weight * darkening, 0.0)
        ca = coat_rough ** 2
        total += lobe_w / np.maximum(e, 1e-300) * ggx_reflection(
            view, light, ca, ca, lambda c: fresnel_dielectric(c, coat_ior) * np.ones(3))
        s = np.where(coat_ior > 1.0, dielectric_s(coat_rough, mu, coat_ior), 0.0)
        albedo = lobe_w * np.where(coat_ior > 1.0, f0_from_ior(coat_ior) + (1.0 - f0_from_ior(coat_ior)) * s, 0.0)
        weight = _max_channel_layering(albedo, weight)
        tint = np.maximum(p["coat_tint"], 0.0)
        cos_t = np.sqrt(np.maximum(1.0 - (1.0 - mu * mu) / (coat_ior * coat_ior), 1e-300))
        absorbed = 1.0 + (tint ** (1.0 / cos_t) - 1.0) * coat_w
        weight = np.where((coat_w > WEIGHT_CUTOFF) & np.any(tint != 1.0, axis=-1, keepdims=True),
                          weight * absorbed, weight)

    diffuse_cos = np.maximum(light[..., 2:3], 0.0)
    if normal is not None:  # the layers below the coat about the Normal input (see above)
        normal = np.broadcast_to(_unit(normal), shape + (3,))
        glossy = valid_specular_normal(view, normal)
        same_side = (light[..., 2:3] * normal[..., 2:3] * np.sum(normal * light, -1, keepdims=True)) >= 0.0
        diffuse_cos = np.where(same_side, np.maximum(np.sum(normal * light, -1, keepdims=True), 0.0)
                               * bump_shadowing(normal, light), 0.0)
        tangent = turned_tangent(normal, p["anisotropic_rotation"] * 2.0 * np.pi)
        view, light = in_frame(view, glossy, tangent), in_frame(light, glossy, tangent)  # GGX: 0 below `glossy`
        mu = np.clip(view[..., 2:3], 0.0, 1.0)
    ax, ay = _alphas(p)
    rotation = p["anisotropic_rotation"] * 2.0 * np.pi
    turned = normal is None and np.any(p["anisotropic"] > 0.0) and np.any(rotation != 0.0)
    lobe_view = _rotate_about_normal(view, rotation) if turned else view
    lobe_light = _rotate_about_normal(light, rotation) if turned else light

    # metal: F82-tint Fresnel; what lies below keeps 1 - metallic
    metallic = np.clip(p["metallic"], 0.0, 1.0)
    if np.any(metallic > WEIGHT_CUTOFF):
        f0 = np.minimum(base, 1.0)
        f82 = np.minimum(np.maximum(p["specular_tint"], 0.0), 1.0)
        lobe_w = np.where(metallic > WEIGHT_CUTOFF, metallic * weight, 0.0)
        total += lobe_w * ggx_reflection(lobe_view, lobe_light, ax, ay, lambda c: fresnel_f82_tint(c, f0, f82))
        weight = np.where(metallic > WEIGHT_CUTOFF, weight * (1.0 - metallic), weight)

    # dielectric specular: Specular IOR Level rescales F0 and so the IOR; tint at 0 degrees
    ior = np.maximum(p["ior"], 1e-5)
    level = np.maximum(p["specular_ior_level"], 0.0)
    f0 = f0_from_ior(ior)
    rescaled = level != 0.5
    f0 = np.where(rescaled, f0 * 2.0 * level, f0)
    eta = np.where(rescaled, ior_from_f0(f0), ior)
    eta = np.where(rescaled & (ior < 1.0), 1.0 / eta, eta)
    has_spec = eta != 1.0
    if np.any(has_spec):
        tinted_f0 = np.clip(f0 * np.maximum(p["specular_tint"], 0.0), 0.0, 1.0)

        def blend_fresnel(c):
            return tinted_f0 + (1.0 - tinted_f0) * dielectric_blend(c, eta)

        lobe_w = np.where(has_spec, weight, 0.0)
        total += lobe_w * ggx_reflection(lobe_view, lobe_light, ax, ay, blend_fresnel)
        s = dielectric_s(np.sqrt(np.sqrt(ax * ay)), mu, eta)
        weight = np.where(has_spec, _max_channel_layering(lobe_w * (tinted_f0 + (1.0 - tinted_f0) * s), weight),
                          weight)

    total += base * weight * diffuse_cos / np.pi
    return total


# ----------------------------------------------------------------------------- the Schlick coat

# The second analytic model (format version 4's "principled-ggx-reflection-schlick-coat-1",
# docs/principled.md, "A coat with Schlick's Fresnel"): Principled's own coat cannot take
# Schlick's Fresnel, which car paint's coat has, so the coat is a lobe of its own beside the
# BSDF above (whose coat is then off):
#   base(view, light) * (1 - w F(cos view)) + w * GGX lobe with F82-tint Fresnel (F0 0.04, white tint)
# w = Coat Weight, the lobe's roughness Coat Roughness, F Schlick's at F0 0.04 of the shading
# normal's cosine. The lobe is a second Principled BSDF (Metallic 1, Base Color 0.04, Specular
# Tint white: its F82-tint Fresnel is then Schlick's), the dimming a Mix Shader by w F with one
# input empty: both render in Cycles and EEVEE. The dimming takes the view's Fresnel only; the
# light's, which a BSDF node graph cannot express, is left to the residual.


def schlick_fresnel(cos_i, f0=SCHLICK_COAT_F0):
    return f0 + (1.0 - f0) * np.clip(1.0 - np.asarray(cos_i, np.float64), 0.0, 1.0) ** 5


def evaluate_schlick_coat(params: Principled, view: np.ndarray, light: np.ndarray) -> np.ndarray:
    """f * cos(theta_light), (..., 3), of the Schlick-coat model: `params` read as for
    `evaluate`, Coat Weight and Coat Roughness being the Schlick coat's (Coat IOR and Coat Tint
    unused)."""
    p = params.arrays()
    view = np.asarray(view, np.float64)
    light = np.asarray(light, np.float64)
    shape = np.broadcast_shapes(view.shape[:-1], light.shape[:-1], *(a.shape[:-1] for a in p.values()))
    view, light = np.broadcast_to(view, shape + (3,)), np.broadcast_to(light, shape + (3,))
    w = np.clip(p["coat_weight"], 0.0, 1.0)
    rough = np.clip(p["coat_roughness"], 0.0, 1.0) ** 2
    base = evaluate(replace(params, coat_weight=0.0), view, light)
    f0, white = np.full(3, SCHLICK_COAT_F0), np.ones(3)
    lobe = ggx_reflection(view, light, rough, rough, lambda c: fresnel_f82_tint(c, f0, white))
    # Cycles skips a closure lighter than WEIGHT_CUTOFF
    lobe = np.where(w > WEIGHT_CUTOFF, w * lobe, 0.0)
    return base * (1.0 - w * schlick_fresnel(np.abs(view[..., 2:3]))) + lobe


# the analytic models by the name the package's manifest gives them
MODELS = {ANALYTIC_MODEL: evaluate, SCHLICK_COAT_MODEL: evaluate_schlick_coat}
