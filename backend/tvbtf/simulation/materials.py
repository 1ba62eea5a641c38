"""Material models with exact appearance: parameter maps over the texel grid, their aging, their BTF.

A material is a tileable patch of R x R texels over `size_mm` (row 0 at the top, +y up).
At each age it has a `SurfaceState`: a height map (mesostructure: shading normals and
self-shadowing at grazing light), a diffuse albedo, microfacet lobes (anisotropic GGX, or
Beckmann where a material is made with lobes="beckmann", each with Schlick Fresnel and
height-correlated Smith shadowing) and an optional clear coat (GGX).
`reflectance` gives the reflectance factor (pi * f_r * cos, the package's quantity), so the
simulator's ground truth and `tvbtf synth` packages come from one definition.

Simplifications, stated: a texel is shaded with its own mesostructure normal; the shadow
of neighbouring texels is a height-field ray march toward the light; masking from the view
side and interreflections are not modelled; the far-field (one direction per shot for the
whole sample) is the BTF assumption.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MATERIALS = ("lambert", "ggx", "rust", "carpaint")
# Microfacet distributions of the rust's steel and the car paint's flakes. "beckmann" puts them
# outside what the Principled BSDF (GGX) can express, so the fitted layer leaves a residual.
LOBE_SHAPES = ("ggx", "beckmann")
# Rust's steel and car paint's flakes are Beckmann unless asked otherwise: GGX with Schlick Fresnel is
# what the Principled BSDF's metal layer is, so a fit to GGX lobes would be near exact only because the
# simulator and the fit share that model (issue 19); Beckmann's shape is outside it
DEFAULT_LOBES = "beckmann"
WITH_LOBE_CHOICE = ("rust", "carpaint")  # the materials whose lobes LOBE_SHAPES chooses


@dataclass
class Lobe:
    """One anisotropic microfacet lobe: weight (H, W), f0 (H, W, 3), roughness along / across
    the tangent (H, W), tangent angle in the sample plane (H, W) radians, optional own normals,
    and its distribution (one of LOBE_SHAPES)."""

    weight: np.ndarray
    f0: np.ndarray
    alpha_t: np.ndarray
    alpha_b: np.ndarray
    angle: np.ndarray
    normal: np.ndarray | None = None
    shape: str = "ggx"


@dataclass
class SurfaceState:
    """The material at one age. height (H, W) in mm; diffuse (H, W, 3) albedo."""

    height: np.ndarray
    diffuse: np.ndarray
    lobes: list[Lobe]
    texel_mm: float
    coat_weight: np.ndarray | None = None  # (H, W) clear coat cover
    coat_alpha: float = 0.05
    coat_f0: float = 0.04
    _normal: np.ndarray | None = field(default=None, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.height.shape

    def normal(self) -> np.ndarray:
        """(H, W, 3) mesostructure normals from the height map (central differences, wrapping)."""
        if self._normal is None:
            h = self.height
            dx = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) / (2 * self.texel_mm)
            dy = (np.roll(h, 1, axis=0) - np.roll(h, -1, axis=0)) / (2 * self.texel_mm)  # row 0 is +y
            n = np.stack([-dx, -dy, np.ones_like(h)], axis=-1)
            self._normal = n / np.linalg.norm(n, axis=-1, keepdims=True)
        return self._normal


# ----------------------------------------------------------------------------- evaluation


def _sample_periodic(field2d: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear sample of a wrapping (H, W) field at fractional texel coordinates (column x, row y)."""
    h, w = field2d.shape
    x0 = np.floor(x).astype(np.int64)
    y0 = np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    x0 %= w
    y0 %= h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    return ((1 - fx) * (1 - fy) * field2d[y0, x0] + fx * (1 - fy) * field2d[y0, x1]
            + (1 - fx) * fy * field2d[y1, x0] + fx * fy * field2d[y1, x1])


def shadow_map(state: SurfaceState, light: np.ndarray, softness_mm: float = 0.01) -> np.ndarray:
    """(H, W) in [0, 1]: 1 where the texel sees the light over the height field (ray march)."""
    h = state.height
    light = np.asarray(light, dtype=np.float64)
    horizontal = np.hypot(light[0], light[1])
    relief = float(h.max() - h.min())
    if relief < 1e-9 or horizontal < 1e-9 or light[2] <= 0:
        return np.ones(h.shape) if light[2] > 0 else np.zeros(h.shape)
    step = 0.5  # texels
    rise = light[2] / horizontal * step * state.texel_mm  # mm gained per step
    n_steps = int(min(256, np.ceil(relief / rise) + 1))
    # Direction in texel coordinates: +x is a column to the right, +y is a row up (row index down).
    dx, dy = light[0] / horizontal * step, -light[1] / horizontal * step
    rows, cols = np.mgrid[0:h.shape[0], 0:h.shape[1]].astype(np.float64)
    worst = np.full(h.shape, -np.inf)
    for k in range(1, n_steps + 1):
        above = _sample_periodic(h, cols + k * dx, rows + k * dy) - (h + k * rise)
        np.maximum(worst, above, out=worst)
    return np.clip(1.0 - worst / softness_mm, 0.0, 1.0)


def _frame(normal: np.ndarray, angle: np.ndarray):
    """Tangent and bitangent (H, W, 3) around `normal` from a tangent angle in the sample plane."""
    t0 = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=-1)
    t = t0 - np.sum(t0 * normal, axis=-1, keepdims=True) * normal
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return t, np.cross(normal, t)


def _microfacet(lobe: Lobe, normal: np.ndarray, v: np.ndarray, l: np.ndarray):
    """Specular BRDF (L, H, W, 3) of one lobe for view v (3,) and lights l (L, 3) (sample frame)."""
    n = lobe.normal if lobe.normal is not None else normal
    t, b = _frame(n, lobe.angle)
    hv = v[None, None, None, :] + l[:, None, None, :]
    hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
    at, ab = lobe.alpha_t[None], lobe.alpha_b[None]

    def local(w):
        return np.sum(w * t, -1), np.sum(w * b, -1), np.sum(w * n, -1)

    ht, hb, hn = local(hv)
    slope2 = (ht / at) ** 2 + (hb / ab) ** 2
    if lobe.shape == "beckmann":
        hn2 = np.maximum(hn, 1e-6) ** 2
        d = np.where(hn > 0, np.exp(-slope2 / hn2) / (np.pi * at * ab * hn2 ** 2), 0.0)
    else:
        d = 1.0 / (np.pi * at * ab * (slope2 + hn ** 2) ** 2)

    def lam(w):
        wt, wb, wn = local(w)
        wn = np.maximum(wn, 1e-6)
        tan_alpha2 = ((at * wt) ** 2 + (ab * wb) ** 2) / wn ** 2
        if lobe.shape != "beckmann":
            return 0.5 * (np.sqrt(1 + tan_alpha2) - 1), wn
        # Beckmann's Smith Lambda in Walter et al.'s (2007) rational form, as Cycles evaluates it
        a = 1.0 / np.sqrt(np.maximum(tan_alpha2, 1e-12))
        return np.where(a < 1.6, (1 - 1.259 * a + 0.396 * a * a) / (3.535 * a + 2.181 * a * a), 0.0), wn

    lam_v, nv = lam(np.broadcast_to(v, hv.shape))
    lam_l, nl = lam(np.broadcast_to(l[:, None, None, :], hv.shape))
    g = 1.0 / (1 + lam_v + lam_l)
    vh = np.clip(np.sum(v * hv, -1), 0, 1)
    fres = lobe.f0[None] + (1 - lobe.f0[None]) * ((1 - vh) ** 5)[..., None]
    if lobe.normal is None:
        return (lobe.weight[None] * d * g / (4 * nv * nl))[..., None] * fres
    # A facet with its own normal (a tilted flake): its BRDF is in its own frame, and per unit of
    # the surface it receives (n_f.l) / (n.l) and shows (n_f.v) / (n.v) of its area, so its own
    # cosines cancel; nothing toward a view or from a light below its plane. (Dividing by its own
    # cosines instead made glints of thousands of times a white target near a flake's horizon.)
    faces = (nv > 1e-6) & (nl > 1e-6)
    sv = np.maximum(np.sum(normal * v, -1), 1e-6)[None]
    sl = np.maximum(np.einsum("hwk,lk->lhw", normal, l), 1e-6)
    return (lobe.weight[None] * np.where(faces, d * g / (4 * sv * sl), 0.0))[..., None] * fres


def _schlick(f0: float, cosine: np.ndarray) -> np.ndarray:
    return f0 + (1 - f0) * (1 - np.clip(cosine, 0, 1)) ** 5


def reflectance(state: SurfaceState, view: np.ndarray, lights: np.ndarray,
                shadows: np.ndarray | None = None) -> np.ndarray:
    """(L, H, W, 3) float32 reflectance factor for one view (3,) and lights (L, 3), unit vectors
    in the sample frame. `shadows` (L, H, W) from shadow_map (computed here when omitted)."""
    v = np.asarray(view, dtype=np.float64)
    lights = np.atleast_2d(np.asarray(lights, dtype=np.float64))
    n = state.normal()
    if shadows is None:
        shadows = np.stack([shadow_map(state, l) for l in lights])
    nv = np.sum(n * v, -1)[None]
    nl = np.einsum("hwk,lk->lhw", n, lights)
    f = np.broadcast_to((state.diffuse / np.pi)[None], (len(lights), *state.diffuse.shape)).copy()
    for lobe in state.lobes:
        f += _microfacet(lobe, n, v, lights)
    if state.coat_weight is not None:
        coat = Lobe(state.coat_weight, np.full((*state.shape, 3), state.coat_f0),
                    np.full(state.shape, state.coat_alpha), np.full(state.shape, state.coat_alpha),
                    np.zeros(state.shape))
        through = ((1 - _schlick(state.coat_f0, nv)) * (1 - _schlick(state.coat_f0, nl)))[..., None]
        w = state.coat_weight[None, ..., None]
        f = _microfacet(coat, n, v, lights) + (w * through + (1 - w)) * f
    visible = (nv > 0) & (nl > 0)
    value = np.pi * f * (np.clip(nl, 0, None) * shadows * visible)[..., None]
    return value.astype(np.float32)


# ----------------------------------------------------------------------------- materials


def tileable_noise(width: int, height: int, rng: np.random.Generator, octaves: int = 5,
                   base: int = 1) -> np.ndarray:
    """(H, W) smooth noise in [0, 1] that wraps at the borders (integer frequencies only)."""
    y, x = np.mgrid[0:height, 0:width]
    u, v = x / width, y / height
    out = np.zeros((height, width))
    for o in range(octaves):
        f = base * 2 ** o
        for _ in range(3):
            fx, fy = rng.integers(-f - 1, f + 2, size=2)
            out += 0.6 ** o * np.cos(2 * np.pi * (fx * u + fy * v) + rng.uniform(0, 2 * np.pi))
    out -= out.min()
    return out / max(out.max(), 1e-12)


class Material:
    """Base: a tileable patch; subclasses define `state(age)`."""

    name = "material"
    unit = "step"
    default_ages: tuple[float, ...] = (0.0,)

    def __init__(self, resolution: int = 64, size_mm: float = 50.0, seed: int = 0, lobes: str = "ggx"):
        if lobes not in LOBE_SHAPES:
            raise ValueError(f"unknown lobe shape {lobes!r}; choose one of {', '.join(LOBE_SHAPES)}")
        self.lobes = lobes
        self.resolution = int(resolution)
        self.size_mm = float(size_mm)
        self.texel_mm = self.size_mm / self.resolution
        self.seed = int(seed)

    def _uniform(self, value) -> np.ndarray:
        return np.full((self.resolution, self.resolution), float(value))

    def _rgb(self, value) -> np.ndarray:
        return np.broadcast_to(np.asarray(value, dtype=np.float64), (self.resolution, self.resolution, 3)).copy()

    def state(self, age: float) -> SurfaceState:
        raise NotImplementedError

    def description(self) -> str:
        text = self.__doc__.strip().splitlines()[0] if self.__doc__ else self.name
        return text if self.lobes == "ggx" else f"{text} [{self.lobes} lobes]"


class Lambert(Material):
    """Flat Lambertian of uniform albedo A: reads A * cos(theta_light) exactly."""

    name = "lambert"

    def __init__(self, resolution=64, size_mm=50.0, seed=0, albedo=0.5, **_):
        super().__init__(resolution, size_mm, seed)
        self.albedo = float(albedo)

    def state(self, age):
        return SurfaceState(self._uniform(0.0), self._rgb(self.albedo), [], self.texel_mm)


class GGX(Material):
    """Flat dielectric: Lambertian albedo A plus an isotropic GGX lobe (roughness R, f0 0.04)."""

    name = "ggx"

    def __init__(self, resolution=64, size_mm=50.0, seed=0, albedo=0.5, roughness=0.3, **_):
        super().__init__(resolution, size_mm, seed)
        self.albedo, self.roughness = float(albedo), float(roughness)

    def state(self, age):
        r = self.resolution
        lobe = Lobe(self._uniform(1.0), self._rgb(0.04), self._uniform(self.roughness),
                    self._uniform(self.roughness), self._uniform(0.0))
        return SurfaceState(self._uniform(0.0), self._rgb(self.albedo), [lobe], self.texel_mm)


def _periodic_distance(px, py, cx, cy, period):
    dx = (px - cx + period / 2) % period - period / 2
    dy = (py - cy + period / 2) % period - period / 2
    return np.hypot(dx, dy)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


class Rust(Material):
    """Brushed steel that rusts from random nuclei which grow and merge (orange-brown, rougher, pitted)."""

    name = "rust"
    unit = "min"
    default_ages = (0.0, 10.0, 40.0, 70.0)
    STEEL_F0 = (0.56, 0.57, 0.58)
    RUST_ALBEDO = (0.40, 0.16, 0.055)

    def __init__(self, resolution=64, size_mm=50.0, seed=0, nuclei=28, ages=None, lobes=DEFAULT_LOBES, **_):
        super().__init__(resolution, size_mm, seed, lobes)
        rng = np.random.default_rng([seed, 1])
        r = self.resolution
        self.end_age = float(ages[-1]) if ages and ages[-1] > 0 else self.default_ages[-1]
        self.centres = rng.uniform(0, size_mm, (nuclei, 2))
        # a quarter of the nuclei exist at the start, the rest appear over the first 70 % of the life
        self.births = np.where(rng.random(nuclei) < 0.25, 0.0, rng.uniform(0, 0.7 * self.end_age, nuclei))
        self.rates = rng.uniform(0.6, 1.4, nuclei)
        self.warp = tileable_noise(r, r, rng, octaves=5, base=2)
        self.grain = tileable_noise(r, r, rng, octaves=6, base=4)
        self.pits = tileable_noise(r, r, rng, octaves=4, base=6)
        self.brush = tileable_noise(r, r, rng, octaves=4, base=3)
        y, x = np.mgrid[0:r, 0:r]
        self._px = (x + 0.5) * self.texel_mm
        self._py = size_mm - (y + 0.5) * self.texel_mm
        # growth so that by the end age the nuclei cover nearly all of the plate
        self.growth = 0.2 * size_mm / max(self.end_age, 1e-9) ** 0.7

    def coverage(self, age: float) -> tuple[np.ndarray, np.ndarray]:
        """Rust cover in [0, 1] (H, W) and its maturity in [0, 1] (how long rusted)."""
        cover = np.zeros(self._px.shape)
        depth = np.zeros(self._px.shape)
        warp = 1.0 + 0.45 * (self.warp - 0.5)
        for (cx, cy), t0, rate in zip(self.centres, self.births, self.rates):
            if age <= t0:
                continue
            radius = self.growth * rate * (age - t0) ** 0.7
            d = _periodic_distance(self._px, self._py, cx, cy, self.size_mm) * warp
            inside = (radius - d) / max(self.texel_mm, 1e-9)
            cover = np.maximum(cover, _smoothstep(inside / 1.5 + 0.5))
            depth = np.maximum(depth, np.clip((radius - d) / 6.0, 0.0, 1.0))
        return cover, depth

    def state(self, age):
        c, m = self.coverage(age)
        c3 = c[..., None]
        rust_albedo = np.asarray(self.RUST_ALBEDO) * (0.75 + 0.5 * self.grain[..., None]) * (1 - 0.35 * m[..., None])
        diffuse = c3 * rust_albedo
        # The bare steel has its own lasting texture (grinding marks: patchy roughness and
        # reflectance), which is what lets steps be registered before rust covers it.
        wear = 0.75 + 0.5 * self.brush
        f0 = (1 - c3) * np.asarray(self.STEEL_F0) * (0.85 + 0.3 * self.brush[..., None]) + c3 * 0.04
        alpha_t = (1 - c) * 0.10 * wear + c * (0.55 + 0.2 * self.grain)
        alpha_b = (1 - c) * 0.32 * wear + c * (0.55 + 0.2 * self.grain)
        lobe = Lobe(np.ones_like(c), f0, alpha_t, alpha_b, np.zeros_like(c), shape=self.lobes)  # brushed along x
        height = 0.01 * (self.brush - 0.5) - 0.12 * c * m * (0.4 + 0.6 * self.pits) + 0.03 * c * self.grain
        return SurfaceState(height, diffuse, [lobe], self.texel_mm)


class CarPaint(Material):
    """Green metallic paint (flakes under a clear coat) that collects circular-arc scratches.

    Each scratch appears at once, at its own wash between two measured steps (washes are
    discrete events), cutting through the clear coat to the primer. A fresh groove has clean
    walls: a narrow glint along it. The washes after it mar the groove with micro-scratches
    that scatter light, so over the next WEATHER_WASHES or so it turns whiter and hazier: an
    old swirl mark is more visible than a new one, as on a real car."""

    name = "carpaint"
    unit = "washes"
    default_ages = (0.0, 25.0, 50.0, 75.0, 100.0)
    SCRATCHES_PER_STEP = 7
    WEATHER_WASHES = 25.0  # time constant of a groove's marring (1 - exp(-washes since / it))

    def __init__(self, resolution=64, size_mm=50.0, seed=0, ages=None, lobes=DEFAULT_LOBES, **_):
        super().__init__(resolution, size_mm, seed, lobes)
        rng = np.random.default_rng([seed, 2])
        r = self.resolution
        self.ages = tuple(ages) if ages else self.default_ages
        self.peel = tileable_noise(r, r, rng, octaves=3, base=2)
        self.tint = tileable_noise(r, r, rng, octaves=4, base=3)
        tilt = np.radians(rng.normal(0, 12, (r, r)))
        turn = rng.uniform(0, 2 * np.pi, (r, r))
        self.flake_normal = np.stack([np.sin(tilt) * np.cos(turn), np.sin(tilt) * np.sin(turn), np.cos(tilt)], -1)
        self.flake_strength = rng.uniform(0.4, 1.6, (r, r))
        y, x = np.mgrid[0:r, 0:r]
        self._px = (x + 0.5) * self.texel_mm
        self._py = size_mm - (y + 0.5) * self.texel_mm
        # Each interval between steps adds a batch of scratches, each appearing abruptly at its own
        # wash inside the interval. Widths of 0.6-1.6 mm (key scratches, deep swirl marks): finer
        # ones vanish in texels of about 1 mm, the sampling of a 50 mm sample at 32-64 texels.
        self.scratches = []
        for k in range(1, len(self.ages)):
            for _ in range(self.SCRATCHES_PER_STEP):
                self.scratches.append(dict(
                    centre=rng.uniform(-size_mm, 2 * size_mm, 2), radius=rng.uniform(15, 70),
                    start=rng.uniform(0, 2 * np.pi), span=rng.uniform(0.25, 0.9), width=rng.uniform(0.6, 1.6)))
            # in (ages[k - 1], ages[k]]: a scratch made at the later step's own wash is in it
            before = rng.uniform(0, self.ages[k] - self.ages[k - 1], self.SCRATCHES_PER_STEP)
            for sc, b in zip(self.scratches[-self.SCRATCHES_PER_STEP:], before):
                sc["age"] = float(self.ages[k] - b)

    def scratch_maps(self, age: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scratch cover (H, W) in [0, 1], the groove direction angle (H, W) in radians and the
        groove's marring (H, W) in [0, 1) (of the scratch that covers the texel most)."""
        cover = np.zeros(self._px.shape)
        angle = np.zeros(self._px.shape)
        marring = np.zeros(self._px.shape)
        s = self.texel_mm
        for sc in self.scratches:
            if sc["age"] > age:
                continue
            for ox in (-self.size_mm, 0.0, self.size_mm):
                for oy in (-self.size_mm, 0.0, self.size_mm):
                    dx = self._px + ox - sc["centre"][0]
                    dy = self._py + oy - sc["centre"][1]
                    theta = np.arctan2(dy, dx)
                    rel = (theta - sc["start"]) % (2 * np.pi)
                    on_arc = rel <= sc["span"]
                    d = np.abs(np.hypot(dx, dy) - sc["radius"])
                    # tent filter over one texel: integrates to the groove's width
                    c = np.where(on_arc, min(1.0, sc["width"] / s) * np.clip(1 - d / s, 0, 1), 0.0)
                    take = c > cover
                    angle = np.where(take, theta + np.pi / 2, angle)
                    marring = np.where(take, 1 - np.exp(-(age - sc["age"]) / self.WEATHER_WASHES), marring)
                    cover = np.maximum(cover, c)
        return cover, angle, marring

    def state(self, age):
        c, groove, marring = self.scratch_maps(age)
        r = self.resolution
        base = np.asarray((0.015, 0.17, 0.045)) * (0.9 + 0.2 * self.tint[..., None])
        primer = (0.18 + 0.27 * marring)[..., None]  # micro-marring whitens the groove
        diffuse = (1 - c[..., None]) * base + c[..., None] * primer
        flake_f0 = np.asarray((0.25, 0.62, 0.30)) * 0.6
        flakes = Lobe((1 - c) * self.flake_strength * 0.5, np.broadcast_to(flake_f0, (r, r, 3)).copy(),
                      self._uniform(0.22), self._uniform(0.22), self._uniform(0.0), normal=self.flake_normal,
                      shape=self.lobes)
        scratch = Lobe(c, self._rgb(0.06), 0.04 + 0.26 * marring, self._uniform(0.6), groove)  # and hazes its glint
        height = 0.003 * (self.peel - 0.5) - 0.01 * c
        return SurfaceState(height, diffuse, [flakes, scratch], self.texel_mm, coat_weight=1 - c, coat_alpha=0.06)


def material_ages(name: str, steps: int | None = None) -> tuple[float, ...]:
    """The material's default ages, or `steps` ages evenly over the same span."""
    defaults = {"rust": Rust.default_ages, "carpaint": CarPaint.default_ages}.get(name, (0.0,))
    if steps is None or steps == len(defaults):
        return tuple(defaults)
    end = defaults[-1] if len(defaults) > 1 else float(steps - 1)
    return tuple(float(a) for a in np.round(np.linspace(0.0, end, steps), 6))


def default_lobes(name: str) -> str:
    """The lobe shape a material gets when none is asked for (DEFAULT_LOBES where it has a choice)."""
    return DEFAULT_LOBES if name in WITH_LOBE_CHOICE else "ggx"


def make_material(name: str, resolution: int = 64, seed: int = 0, size_mm: float = 50.0, **params) -> Material:
    """params as the material's class takes them; lobes None (or left out) is default_lobes(name)."""
    classes = {"lambert": Lambert, "ggx": GGX, "rust": Rust, "carpaint": CarPaint}
    if name not in classes:
        raise ValueError(f"unknown material {name!r}; choose one of {', '.join(classes)}")
    if params.get("lobes") is None:
        params["lobes"] = default_lobes(name)
    if params["lobes"] != "ggx" and name not in WITH_LOBE_CHOICE:
        raise ValueError(f"lobe shapes are a choice of rust and carpaint, not of {name!r}")
    return classes[name](resolution=resolution, size_mm=size_mm, seed=seed, **params)
