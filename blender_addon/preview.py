"""The material's asset preview: a sphere shaded by the reference arithmetic of the shaders
(render_tables.atlas_decode on the atlas, in numpy), so the asset browser shows the
material at its first measured age without a render (EEVEE would first compile the group)."""

from __future__ import annotations

import numpy as np

from .tvbtf_format.render_tables import atlas_decode

PREVIEW_SIZE = 128


def sphere_preview(pixels: np.ndarray, layout: dict, size: int = PREVIEW_SIZE) -> np.ndarray:
    """(size, size, 4) float RGBA, row 0 at the bottom (Blender's order), display-referred."""
    y, x = (np.mgrid[0:size, 0:size] + 0.5) / size * 2.0 - 1.0
    r2 = x * x + y * y
    inside = r2 < 1.0
    nx, ny = x[inside], y[inside]
    nz = np.sqrt(1.0 - r2[inside])
    normal = np.stack([nx, ny, nz], axis=1)
    # tangent frame: u around the sphere (longitude), v up; two tiles around
    tangent = np.stack([nz, np.zeros_like(nz), -nx], axis=1)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    bitangent = np.cross(normal, tangent)
    u = (np.arctan2(nx, nz) / (2 * np.pi) + 0.5) * 2.0
    v = np.arccos(np.clip(-ny, -1, 1)) / np.pi
    light = np.array([-0.5, 0.6, 0.62])
    light /= np.linalg.norm(light)
    view = np.array([0.0, 0.0, 1.0])

    def local(d):
        return np.stack([tangent @ d, bitangent @ d, normal @ d], axis=1)

    age = np.full(len(nz), layout["ages"][0])
    rgb = atlas_decode(pixels, layout, np.stack([u, v], axis=1), local(view), local(light), age)
    rgb = np.where((normal @ light)[:, None] > 0, rgb, 0.0) + 0.08 * np.asarray(layout["mean_albedo"])
    rgb = rgb / max(float(np.percentile(rgb, 99)), 1e-6) * 0.9
    srgb = np.where(rgb <= 0.0031308, 12.92 * rgb, 1.055 * np.power(np.clip(rgb, 0, None), 1 / 2.4) - 0.055)
    out = np.zeros((size, size, 4), np.float32)
    out[inside, :3] = np.clip(srgb, 0.0, 1.0)
    out[inside, 3] = 1.0
    return out


def set_preview(mat, rgba: np.ndarray):
    """Use `rgba` as the material's preview (icon and asset browser thumbnail)."""
    size = rgba.shape[0]
    preview = mat.preview_ensure()
    preview.image_size = (size, size)
    preview.image_pixels_float.foreach_set(rgba.astype(np.float32).ravel())
    preview.icon_size = (32, 32)
    small = rgba.reshape(32, size // 32, 32, size // 32, 4).mean(axis=(1, 3))
    preview.icon_pixels_float.foreach_set(small.astype(np.float32).ravel())
