"""A flat sample's radiance under an environment map, integrated by Monte Carlo from the material
model: the reference `tvbtf fidelity`'s environment case holds a Cycles render to (issue 19).

L_o(v) = ∫ f(v, l) cos θ_l L_env(l) dl over the upper hemisphere. A flat sample alone in the
scene sees nothing but the map, so this is the whole of what a path tracer computes for it.

- **The map** is Blender's equirectangular one, read as it reads it: direction (x, y, z) ->
  u = 1/2 - atan2(y, x) / 2π, v = 1/2 + asin(z) / π, the file's row 0 at the top (v = 1)
  (held to a Cycles render of a mirror under the map: six directions agree to 3 decimals),
  each pixel a constant radiance over its solid angle (2π / W)(π / H) sin θ: what Cycles'
  Environment Texture gives with Closest interpolation, which the fidelity scene sets.
- **Importance sampling** draws pixels in proportion to their luminance times their solid angle
  (upper hemisphere only), then a uniform point inside the pixel; the estimator is
  f cos L / pdf with pdf = P(pixel) / Δω(pixel). Its standard error is returned with it.
- The model's reflectance factors are π f cos with its self-shadowing (tvbtf.simulation.materials),
  per texel: L_o = mean over draws of (ρ / π) L / pdf.
"""

from __future__ import annotations

import numpy as np

from ..format.errors import TvbtfError

ENV_SEED = 0


def read_environment(path) -> np.ndarray:
    """(H, W, 3) float32 linear radiance of an equirectangular EXR (row 0 at the top)."""
    import OpenEXR

    try:
        channels = OpenEXR.File(str(path)).channels()
    except Exception as e:  # OpenEXR raises several types for a bad file
        raise TvbtfError(path, f"is not a readable EXR environment map ({type(e).__name__}: {e})") from None
    if "RGB" in channels:
        image = channels["RGB"].pixels
    elif all(c in channels for c in "RGB"):
        image = np.stack([channels[c].pixels for c in "RGB"], -1)
    elif "RGBA" in channels:
        image = channels["RGBA"].pixels[..., :3]
    else:
        raise TvbtfError(path, f"has channels {sorted(channels)}, not R, G, B")
    image = np.asarray(image, np.float32)
    if image.ndim != 3 or image.shape[1] != 2 * image.shape[0] or not np.isfinite(image).all():
        raise TvbtfError(path, f"is not a finite equirectangular map (W = 2 H): shape {image.shape}")
    return image


def pixel_directions(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit directions (..., 3) of equirectangular coordinates u, v in [0, 1] (v = 1 at the top)."""
    phi = np.pi - 2.0 * np.pi * u
    theta = np.pi * (1.0 - v)  # polar angle from +z
    s = np.sin(theta)
    return np.stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)], -1)


def sample_environment(env: np.ndarray, count: int, seed: int = 0):
    """count directions drawn by luminance x solid angle over the upper hemisphere: (directions
    (count, 3), radiance (count, 3), pdf per steradian (count,))."""
    h, w, _ = env.shape
    rows = np.arange(h)
    theta = np.pi * (rows + 0.5) / h  # polar angle of each row's centre
    solid = (2.0 * np.pi / w) * (np.pi / h) * np.sin(theta)  # per pixel of the row
    luminance = env @ np.array([0.2126, 0.7152, 0.0722])
    weight = luminance * solid[:, None]
    weight[theta >= np.pi / 2] = 0.0  # below the sample's horizon
    total = weight.sum()
    if not total > 0:
        raise ValueError("the environment map is black over the upper hemisphere")
    rng = np.random.default_rng(seed)
    flat = rng.choice(h * w, size=count, p=(weight / total).ravel())
    r, c = np.divmod(flat, w)
    u = (c + rng.random(count)) / w
    v = 1.0 - (r + rng.random(count)) / h
    dirs = pixel_directions(u, v)
    pdf = weight.ravel()[flat] / total / solid[r]
    return dirs, env[r, c].astype(np.float64), pdf


def model_radiance(material, age: float, view: np.ndarray, env: np.ndarray, count: int = 20000,
                   seed: int = 0, batch: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) radiance of the material model's texels seen from `view` (unit, sample frame =
    world, normal +z) under the environment map, and its standard error (H, W, 3)."""
    from ..simulation.materials import reflectance, shadow_map

    state = material.state(age)
    dirs, radiance, pdf = sample_environment(env, count, seed)
    total = None
    squares = None
    for b0 in range(0, count, batch):
        d = dirs[b0:b0 + batch]
        shadows = np.stack([shadow_map(state, l) for l in d])
        rho = reflectance(state, view, d, shadows).astype(np.float64)  # (B, H, W, 3)
        term = rho / np.pi * (radiance[b0:b0 + batch] / pdf[b0:b0 + batch, None])[:, None, None, :]
        part, part2 = term.sum(0), (term ** 2).sum(0)
        total = part if total is None else total + part
        squares = part2 if squares is None else squares + part2
    mean = total / count
    spread = np.sqrt(np.maximum(squares / count - mean ** 2, 0.0) / count)
    return mean, spread

