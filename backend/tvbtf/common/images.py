"""Image I/O for the backend: OpenEXR (linear float) and PNG previews.

The Blender add-on loads EXRs through Blender instead; this module is backend-only.
"""

from __future__ import annotations

import io
import os

import numpy as np
import OpenEXR

from .atomic import atomic_file
from ..format.errors import TvbtfError
from ..format.schema import clip

_RGBA = ("R", "G", "B", "A")


def write_rgba(path: str | os.PathLike, image: np.ndarray, half: bool = False) -> None:
    """Write an (H, W, 4) image as a plain scanline RGBA EXR (ZIP compressed, float32 or half)."""
    image = np.ascontiguousarray(image, dtype=np.float16 if half else np.float32)
    if image.ndim != 3 or image.shape[2] != 4:
        raise ValueError(f"expected (H, W, 4), got {image.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGBA": image}) as f:
        f.write(os.fspath(path))


# Pixels above this many decoded bytes must come from a file at least 1/ratio as large: deflate
# tops out near 1032:1, and factor images are far from constant, so a file claiming more is a
# bomb (or a lie about its size), refused before the decoder allocates for it.
_MAX_EXR_RATIO = 2000
_RATIO_FLOOR_BYTES = 64 * 2**20


def read_rgba(data: bytes, source: str, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an RGBA EXR from its bytes to (H, W, 4) float32; `shape` (H, W) is checked from the
    header before any pixel is decoded, so a hostile file cannot make us allocate more; so are the
    parts, the channels and the decoded size against the file's length."""
    try:
        head = OpenEXR.File(io.BytesIO(data), header_only=True)
        parts = len(head.parts)
        header = head.header() if parts else {}
        channels = header.get("channels")
        names = sorted(c.name for c in channels) if isinstance(channels, list) else []
        window = header.get("dataWindow")
    except Exception as e:  # OpenEXR raises RuntimeError / ValueError / UnicodeDecodeError for malformed files
        raise TvbtfError(source, f"is not a readable OpenEXR image ({_first_line(e)})") from None
    if parts != 1:
        raise TvbtfError(source, f"has {parts} parts; expected a plain single-part image")
    if header.get("type") not in (OpenEXR.scanlineimage, OpenEXR.tiledimage):
        kind = header.get("type", "typeless")
        raise TvbtfError(source, f"is a {kind} image; expected flat (scanline or tiled) pixels")
    if window is None:
        raise TvbtfError(source, "has no dataWindow")
    lo, hi = window
    # Python ints: the int32 corners of a hostile window overflow in numpy arithmetic
    height, width = int(hi[1]) - int(lo[1]) + 1, int(hi[0]) - int(lo[0]) + 1
    if height < 1 or width < 1:
        raise TvbtfError(source, f"has an empty data window ({width} x {height} pixels)")
    if shape is not None and (height, width) != tuple(shape):
        raise TvbtfError(source, f"is {width} x {height} pixels, expected {shape[1]} x {shape[0]}")
    if names != sorted(_RGBA):
        raise TvbtfError(source, f"must have exactly the channels R, G, B, A (found {_names(names)})")
    sub = [c.name for c in channels if (c.xSampling, c.ySampling) != (1, 1)]
    if sub:
        raise TvbtfError(source, f"channel {sub[0]} is subsampled; every channel must have one value per pixel")
    decoded = width * height * len(_RGBA) * 4  # float32 at most: half and float are the only types read
    if decoded > _RATIO_FLOOR_BYTES and decoded > _MAX_EXR_RATIO * len(data):
        raise TvbtfError(source, f"claims {width} x {height} pixels ({decoded // 2**20} MiB) in {len(data)} bytes, "
                                 "refused as a decompression bomb")
    try:
        f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
        decoded_parts = len(f.parts)
        planes_by_name = f.channels() if decoded_parts else {}
    except Exception as e:
        raise TvbtfError(source, f"is not a readable OpenEXR image ({_first_line(e)})") from None
    if not decoded_parts:  # the binding reports a failed pixel read by dropping the part
        raise TvbtfError(source, "is not a readable OpenEXR image (its pixel data is corrupt or truncated)")
    if sorted(planes_by_name) != sorted(_RGBA):
        raise TvbtfError(source, f"must have exactly the channels R, G, B, A (found {_names(planes_by_name)})")
    planes = []
    for c in _RGBA:
        pix = planes_by_name[c].pixels
        if pix is None or pix.dtype not in (np.float16, np.float32) or pix.shape != (height, width):
            found = f"{pix.dtype} {pix.shape[::-1]}" if pix is not None else "no pixels"
            raise TvbtfError(source, f"channel {c} must be half or float {width} x {height}, found {found}")
        planes.append(pix.astype(np.float32))
    return np.stack(planes, axis=-1)


def _names(names) -> str:
    shown = ", ".join(sorted(str(n)[:16] for n in names)[:8])
    return (shown + (", ..." if len(names) > 8 else "")) or "none"


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return clip(text[0], 200) if text else type(e).__name__


def linear_to_srgb8(image: np.ndarray) -> np.ndarray:
    """Linear Rec.709 float (H, W, 3) to 8-bit sRGB, clipped to [0, 1]."""
    x = np.clip(np.nan_to_num(image, nan=0.0), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def write_image(path: str | os.PathLike, image: np.ndarray, overwrite: bool = False) -> None:
    """Write (H, W, 3) linear RGB atomically: .exr as float32 RGB, .png as an sRGB preview."""
    import cv2

    image = np.asarray(image, dtype=np.float32)
    suffix = os.fspath(path).lower().rsplit(".", 1)[-1]
    with atomic_file(path, overwrite=overwrite) as tmp:
        if suffix == "exr":
            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            with OpenEXR.File(header, {"RGB": np.ascontiguousarray(image[:, :, :3])}) as f:
                f.write(os.fspath(tmp))
        elif suffix == "png":
            ok, data = cv2.imencode(".png", linear_to_srgb8(image[:, :, :3])[:, :, ::-1])
            if not ok:
                raise TvbtfError(path, "PNG encoding failed")
            tmp.write_bytes(data.tobytes())
        else:
            raise TvbtfError(path, "output must end in .exr or .png")


def read_rgb_exr(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) float32 from an RGB(A) EXR file on disk."""
    path = os.fspath(path)
    try:
        with OpenEXR.File(path) as f:
            channels = f.channels()
            key = "RGB" if "RGB" in channels else "RGBA" if "RGBA" in channels else None
            if key is None:
                raise TvbtfError(path, f"has no RGB channels (found {', '.join(channels)})")
            return np.asarray(channels[key].pixels[:, :, :3], dtype=np.float32)
    except TvbtfError:
        raise
    except Exception as e:
        raise TvbtfError(path, f"is not a readable OpenEXR image ({_first_line(e)})") from None
