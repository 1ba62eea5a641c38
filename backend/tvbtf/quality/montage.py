"""Pictures for a quick look at footage and rectified data (`tvbtf montage`)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..acquisition.calibrate import read_bracket
from ..acquisition.footage import load_footage
from ..acquisition.hdr import merge_bracket
from ..common.images import linear_to_srgb8, read_rgba
from ..format.errors import TvbtfError


def tone_map(image: np.ndarray, white: float | None = None) -> np.ndarray:
    """Linear HDR (H, W, 3) to 8-bit sRGB, the 99.5th percentile mapped to white."""
    white = white or float(np.percentile(image, 99.5)) or 1.0
    return linear_to_srgb8(image / white)


def aging_strip(footage_dir, camera: int, light: int) -> np.ndarray:
    """One camera under one flash across the aging steps, faded from left to right."""
    f = load_footage(footage_dir)
    nominal = np.array([e.nominal_factor for e in f.exposures])
    shots = []
    for s in range(len(f.steps)):
        merged = merge_bracket(read_bracket(f, s, light, camera), f.sensor, nominal, f.isos())
        rgb, _ = merged.demosaic()
        shots.append(rgb)
    white = float(np.percentile(shots[0], 99.5)) or 1.0
    h, w, _ = shots[0].shape
    x = np.linspace(0, len(shots) - 1, w)  # position along the strip in "steps"
    out = np.zeros_like(shots[0])
    for s, img in enumerate(shots):
        weight = np.clip(1 - np.abs(x - s), 0, 1)[None, :, None]
        out += weight * img
    return tone_map(out, white)


def contact_sheet(rectified_dir, step: int, max_side: int = 4096) -> np.ndarray:
    """All rectified images of one step in a grid (rows: views, columns: lights), tone-mapped together."""
    from ..acquisition.rectify import image_name, load_rectified

    index = load_rectified(rectified_dir)
    if not 0 <= step < len(index["time"]["steps"]):
        raise TvbtfError(rectified_dir, f"has no aging step {step} (it holds {len(index['time']['steps'])})")
    n_v, n_l = len(index["views"]), len(index["lights"])
    r = index["resolution"][0]
    tile = max(4, min(r, max_side // max(n_v, n_l)))
    images = np.zeros((n_v, n_l, tile, tile, 3), np.float32)
    root = Path(rectified_dir)
    import cv2

    for v in range(n_v):
        for l in range(n_l):
            path = root / image_name(step, v, l)
            if path.is_file():
                img = read_rgba(path.read_bytes(), str(path))[:, :, :3]
                images[v, l] = cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
    sheet = images.transpose(0, 2, 1, 3, 4).reshape(n_v * tile, n_l * tile, 3)
    # the specular diagonal (view = light) is far brighter than the rest: let it clip
    return tone_map(sheet, float(np.percentile(sheet, 95)) or 1.0)


def write_png(path: str | os.PathLike, rgb8: np.ndarray, overwrite: bool = True) -> None:
    import cv2

    from ..common.atomic import atomic_file

    ok, data = cv2.imencode(".png", rgb8[:, :, ::-1])
    with atomic_file(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(data.tobytes())
