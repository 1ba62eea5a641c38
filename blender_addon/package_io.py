"""Loading a TV-BTF package into Blender: validation (the vendored reader), EXR pixels through
Blender's own image loader, and the atlas image the shaders sample.

Uses bpy and numpy only. A package that fails validation raises TvbtfError with the reader's
message and nothing is added to the file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import zipfile

import bpy
import numpy as np

from .tvbtf_format.container import open_source, read_manifest
from .tvbtf_format.errors import PackageError
from .tvbtf_format.exr_float import read_data_window, write_rgba_float
from .tvbtf_format.render_tables import build_atlas
from .tvbtf_format.schema import (
    analytic_map_problem, padded_analytic, component_stack_shape, packed_image_size, unpack_components,
    warp_map_problem,
)


def _image_pixels(path: str, where: str, shape) -> np.ndarray:
    """(H, W, 4) float32, row 0 at the top (as in the file), of an EXR loaded by Blender."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if read_data_window(head, where) != tuple(shape):  # before Blender allocates what it declares
        h, w = read_data_window(head, where)
        raise PackageError(where, f"is {w} x {h} pixels, expected {shape[1]} x {shape[0]}")
    img = bpy.data.images.load(path, check_existing=False)
    try:
        img.colorspace_settings.name = "Non-Color"
        w, h = img.size
        if (h, w) != tuple(shape):
            raise PackageError(where, f"is {w} x {h} pixels, expected {shape[1]} x {shape[0]}")
        buf = np.empty(w * h * 4, np.float32)
        img.pixels.foreach_get(buf)
    finally:
        bpy.data.images.remove(img)
    pixels = buf.reshape(h, w, 4)[::-1]  # Blender stores the bottom row first
    if not np.isfinite(pixels).all():
        raise PackageError(where, "holds a non-finite value (NaN or Inf)")
    return np.ascontiguousarray(pixels)


class LoadedPackage:
    """A validated package extracted to a folder Blender can read images from."""

    def __init__(self, path: str):
        self.path = path
        source = open_source(path)
        try:
            self.manifest = read_manifest(source, verify=True)
        finally:
            source.close()
        if os.path.isdir(path):
            self.folder = path
            self._tmp = None
        else:
            # Blender reads images from files: extract the (already validated) members.
            self._tmp = tempfile.mkdtemp(prefix="tvbtf-")
            self.folder = self._tmp
            with zipfile.ZipFile(path) as zf:
                for ref in self.manifest.files():
                    target = os.path.join(self.folder, *ref.path.split("/"))
                    os.makedirs(os.path.dirname(target), exist_ok=True)
                    with zf.open(ref.path) as src, open(target, "wb") as dst:
                        shutil.copyfileobj(src, dst)
                    with open(target, "rb") as f:
                        if hashlib.sha256(f.read()).hexdigest() != ref.sha256:
                            raise PackageError(f"{path}!{ref.path}", "SHA-256 does not match manifest.json")

    def factors(self, step: int, channel: int):
        m = self.manifest
        entry = m.factor(step, channel)
        out = {}
        for role in ("mean", "spatial", "angular"):
            ref = getattr(entry, role)
            rows, cols, comps = component_stack_shape(role, m, entry.components)
            image = _image_pixels(os.path.join(self.folder, *ref.path.split("/")), f"{self.path}!{ref.path}",
                                  packed_image_size(rows, cols, comps))
            out[role] = unpack_components(image, rows, comps)
        return out["mean"][:, :, 0], np.asarray(entry.singular_values), out["spatial"], out["angular"]

    def time_warp(self, interval: int):
        """(H, W, 3) onset, width, changed of the interval after step `interval`, or None for a
        package without time-warp maps (format version 1)."""
        m = self.manifest
        if not m.time_warp:
            return None
        ref = m.time_warp[interval].file
        where = f"{self.path}!{ref.path}"
        maps = _image_pixels(os.path.join(self.folder, *ref.path.split("/")), where, (m.height, m.width))[:, :, :3]
        problem = warp_map_problem(maps, (m.height, m.width))
        if problem:
            raise PackageError(where, problem)
        return maps

    def analytic(self, step: int):
        """(H, W, 12) Principled inputs of step `step` (format version 4, schema.ANALYTIC_CHANNELS; a
        package written before the normal map has the surface's normal)."""
        m = self.manifest
        ref = m.analytic[step].file
        where = f"{self.path}!{ref.path}"
        channels = len(m.analytic_channels)
        image = _image_pixels(os.path.join(self.folder, *ref.path.split("/")), where,
                              packed_image_size(m.height, m.width, channels))
        maps = padded_analytic(unpack_components(image, m.height, channels))
        problem = analytic_map_problem(maps, (m.height, m.width))
        if problem:
            raise PackageError(where, problem)
        return maps

    def close(self):
        if self._tmp:
            shutil.rmtree(self._tmp, ignore_errors=True)


def write_atomic(path: str, data: bytes):
    """Write bytes under a temporary name, then rename: a reader never sees half a file."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-", suffix=os.path.splitext(path)[1])
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atlas_pixels(pkg: LoadedPackage, components: int):
    """(pixels (H, W, 4) float32, row 0 at the bottom; layout) of the package's atlas, the
    layout with "mean_albedo": the first step's average albedo (the Solid-view colour)."""
    components = max(1, min(components, pkg.manifest.max_components()))
    layered = bool(pkg.manifest.analytic)
    pixels, layout = build_atlas(pkg.manifest, pkg.factors, components, load_warp=pkg.time_warp,
                                 load_analytic=pkg.analytic if layered else None)
    W, H = layout["resolution"]
    # a layered package's albedo block holds the residual's: its Base Color is the colour to show
    x, y = layout["analytic"][0] if layered else layout["albedo"]
    block = pixels[y + 1:y + 1 + H, x + 1:x + 1 + W, :3]
    layout["mean_albedo"] = [float(np.clip(v, 0.0, 1.0)) for v in block.mean(axis=(0, 1))]
    return pixels, layout


def atlas_image(pixels: np.ndarray, name: str, save_dir: str | None = None):
    """The atlas as a float, Non-Color Blender image, packed into the .blend so the file
    renders anywhere, with or without the extension.

    Written by our own float32 EXR writer (ids and weights need full float; Blender's image
    saving may pick half floats), loaded and packed; the file itself is temporary unless
    save_dir is given (kept there for inspection)."""
    folder = save_dir or tempfile.mkdtemp(prefix="tvbtf-atlas-")
    os.makedirs(folder, exist_ok=True)
    digest = hashlib.sha256(pixels.tobytes()).hexdigest()[:10]
    path = os.path.join(folder, f"{bpy.path.clean_name(name)}-{digest}.exr")
    write_rgba_float(path, pixels[::-1])  # the atlas is bottom-up, EXR files top-down
    try:
        img = bpy.data.images.load(path, check_existing=False)
        img.name = name
        img.colorspace_settings.name = "Non-Color"
        img.alpha_mode = "CHANNEL_PACKED"
        img.use_half_precision = False  # GPU textures default to half floats: ids, weights and PCA terms need float32
        img.pack()
        # where Image > Unpack would put it: next to the .blend
        img.filepath_raw = f"//textures/{os.path.basename(path)}"
    finally:
        if save_dir is None:
            shutil.rmtree(folder, ignore_errors=True)
    return img
