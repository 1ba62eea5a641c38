"""An analytic aging material with exact ground truth: a tileable steel plate that rusts.

Per texel: a diffuse albedo, a GGX microfacet specular lobe (Schlick Fresnel, Smith
shadowing) and a rust fraction that grows with age from a tileable onset map. Values are
reflectance factors (pi * f_r * cos(theta_light)), the quantity packages store, so a
package built from this material can be checked against the formula anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STEEL_ALBEDO = np.array([0.33, 0.34, 0.36])
RUST_ALBEDO = np.array([0.42, 0.17, 0.06])
STEEL_F0 = np.array([0.56, 0.57, 0.58])
RUST_F0 = np.array([0.04, 0.04, 0.04])
STEEL_ROUGHNESS = 0.18
RUST_ROUGHNESS = 0.65


def tileable_noise(width: int, height: int, rng: np.random.Generator, octaves: int = 5) -> np.ndarray:
    """(H, W) smooth noise in [0, 1] that wraps at the borders (integer frequencies only)."""
    y, x = np.mgrid[0:height, 0:width]
    u, v = x / width, y / height
    out = np.zeros((height, width))
    for o in range(octaves):
        for _ in range(3):
            fx, fy = rng.integers(-(2 ** o) - 1, 2 ** o + 2, size=2)
            phase = rng.uniform(0, 2 * np.pi)
            out += 0.6 ** o * np.cos(2 * np.pi * (fx * u + fy * v) + phase)
    out -= out.min()
    return out / max(out.max(), 1e-12)


@dataclass
class AnalyticRust:
    """A rusting steel plate. `ages` in `unit`; rust covers everything by the last age."""

    width: int = 32
    height: int = 32
    ages: tuple[float, ...] = (0.0, 10.0, 40.0, 70.0)
    unit: str = "min"
    seed: int = 0
    size_mm: float = 50.0
    name: str = "analytic-rust"

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        self.onset = tileable_noise(self.width, self.height, rng)
        self.grain = tileable_noise(self.width, self.height, rng, octaves=6)

    def rust_fraction(self, age: float) -> np.ndarray:
        """(H, W) in [0, 1]: rust spreads from the lowest onset values as the plate ages."""
        span = max(self.ages[-1] - self.ages[0], 1e-12)
        progress = (age - self.ages[0]) / span
        return np.clip((progress * 1.15 - self.onset) / 0.15, 0.0, 1.0)

    def parameters(self, age: float):
        r = self.rust_fraction(age)[:, :, None]
        albedo = (1 - r) * STEEL_ALBEDO + r * RUST_ALBEDO * (0.8 + 0.4 * self.grain[:, :, None])
        f0 = (1 - r) * STEEL_F0 + r * RUST_F0
        rough = ((1 - r[:, :, 0]) * STEEL_ROUGHNESS + r[:, :, 0] * RUST_ROUGHNESS) * (0.9 + 0.2 * self.grain)
        return albedo, f0, rough

    def reflectance(self, age: float, views: np.ndarray, lights: np.ndarray) -> np.ndarray:
        """(3, H, W, V, L) float32 reflectance factor, RGB, for unit directions views (V, 3), lights (L, 3)."""
        albedo, f0, rough = self.parameters(age)
        views = np.asarray(views, dtype=np.float64)
        lights = np.asarray(lights, dtype=np.float64)
        vz = views[:, 2][:, None]
        lz = lights[:, 2][None, :]
        half = views[:, None, :] + lights[None, :, :]
        half /= np.linalg.norm(half, axis=2, keepdims=True)
        nh2 = (half[:, :, 2] ** 2).astype(np.float32)
        schlick = ((1 - np.einsum("vlk,vk->vl", half, views)) ** 5).astype(np.float32)
        a2 = (rough ** 2).astype(np.float32)[:, :, None, None]
        k = np.sqrt(a2) / 2
        vz32, lz32 = vz.astype(np.float32), lz.astype(np.float32)
        # GGX distribution times Smith-Schlick shadowing, over 4 cos_v cos_l; shared by the channels.
        lobe = a2 / (np.pi * (nh2 * (a2 - 1) + 1) ** 2)
        lobe *= 1.0 / ((vz32 * (1 - k) + k) * (lz32 * (1 - k) + k) * 4)
        out = np.empty((3, *lobe.shape), dtype=np.float32)
        for c in range(3):
            f0c = f0[:, :, c, None, None].astype(np.float32)
            out[c] = (albedo[:, :, c, None, None].astype(np.float32) + np.pi * lobe * (f0c + (1 - f0c) * schlick)) * lz32
        return out


def analytic_package_content(material: AnalyticRust, views, lights, components: int, progress=None):
    """PackageContent of `material` on the direction sets, compressed by exact PCA per step and channel."""
    from .compress import factorize_dense
    from .format.schema import TimeStep
    from .package import PackageContent

    factors = []
    for age in material.ages:
        rgb = material.reflectance(age, views.vectors, lights.vectors)
        factors.append([factorize_dense(channel, components) for channel in rgb])
        if progress:
            progress()
    return PackageContent(
        material_name=material.name, size_mm=(material.size_mm, material.size_mm), views=views, lights=lights,
        time_unit=material.unit, steps=[TimeStep(float(a), f"{a:g} {material.unit}") for a in material.ages],
        factors=factors, material_description="analytic rusting steel (tvbtf.analytic): exact ground truth",
    )


def random_content(width=12, height=10, dome="tiny", steps=(0.0, 10.0, 40.0), components=5, seed=1):
    """Package content with random orthonormal factors: every entry matters, nothing is smooth."""
    from .directions import dome_subset
    from .format.schema import TimeStep
    from .package import ChannelFactors, PackageContent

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
    return PackageContent(
        material_name="random-test", size_mm=(30.0, 25.0), views=d, lights=d, time_unit="min",
        steps=[TimeStep(a, f"{a:g} min") for a in steps], factors=factors,
    )
