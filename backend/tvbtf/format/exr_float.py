"""A minimal OpenEXR writer in numpy: scanline RGBA, float32 or half, uncompressed or ZIP.

For the Blender extension, which must save its atlas exactly (ids and weight rows need
full float32; Blender's own image saving may choose half floats) and cannot use the OpenEXR
library. Readers: any OpenEXR reader (tests read it back with OpenEXR and with Blender).

ZIP (OpenEXR compression 3, ZIP_COMPRESSION) as the OpenEXR library writes it: blocks of 16
scanlines, each block's bytes (scanline by scanline, channel-planar within a line) split into
the even-indexed bytes followed by the odd-indexed ones, then delta-coded bytewise (every byte
but the first becomes (b[i] - b[i - 1] + 128) mod 256 of the split bytes), then deflated with
zlib; a block that does not get smaller is stored as it was, which readers recognise by its
size. Lossless: a reader gets back exactly the float32 (or half) values written.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_MAGIC = 20000630
_HALF = 1
_FLOAT = 2
COMPRESSIONS = {"none": 0, "zip": 3}  # name -> OpenEXR compression code
_LINES_PER_BLOCK = {"none": 1, "zip": 16}
ZIP_LEVEL = 4  # the OpenEXR library's default zlib level for ZIP
HALF_MAX = 65504.0


def _attr(name: str, kind: str, payload: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(payload)) + payload


def _zip_block(raw: bytes) -> bytes:
    """One ZIP chunk's data: byte split and predictor, then zlib; raw if that is not smaller."""
    b = np.frombuffer(raw, np.uint8)
    split = np.concatenate([b[0::2], b[1::2]])  # even-indexed bytes first ((n + 1) // 2 of them)
    coded = split.copy()
    coded[1:] = np.diff(split) + np.uint8(128)  # uint8 arithmetic: modulo 256
    packed = zlib.compress(coded.tobytes(), ZIP_LEVEL)
    return packed if len(packed) < len(raw) else raw


def write_rgba_float(path: str, image: np.ndarray, compression: str = "zip", half: bool = False) -> None:
    """Write (H, W, 4) RGBA, row 0 = the top of the image, to `path` as a scanline OpenEXR.

    compression: "zip" (lossless, OpenEXR's ZIP_COMPRESSION, 16 lines a block) or "none".
    half: store 16-bit half floats (numpy's float16 rounding, to nearest even) instead of
    float32; a finite value beyond the half range (+-65504) is refused rather than written as
    infinity. NaN and infinity are written as they are. Raises ValueError for a wrong shape,
    dtype or option; the file is written in place (callers that need atomicity rename)."""
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression {compression!r} is not one of {', '.join(map(repr, COMPRESSIONS))}")
    if not isinstance(half, (bool, np.bool_)):
        raise ValueError(f"half must be True or False, not {half!r}")
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 4:
        raise ValueError(f"expected an (H, W, 4) RGBA image, got shape {image.shape}")
    h, w = image.shape[:2]
    if h < 1 or w < 1:
        raise ValueError(f"expected a non-empty image, got {w} x {h} pixels")
    if image.dtype.kind not in "fiub":
        raise ValueError(f"expected real numbers, got dtype {image.dtype}")
    if h > 2**31 - 1 or w > 2**31 - 1:
        raise ValueError(f"{w} x {h} pixels do not fit an OpenEXR data window")
    pixel_type, dtype = (_HALF, "<f2") if half else (_FLOAT, "<f4")
    if half:
        with np.errstate(over="ignore", invalid="ignore"):
            stored = image.astype(dtype)
        overflow = np.isinf(stored) & np.isfinite(image)
        if overflow.any():
            worst = float(np.max(np.abs(image[overflow])))
            raise ValueError(f"value {worst:g} is beyond the half-float range (+-{HALF_MAX:g}): write float32")
    else:
        stored = image.astype(dtype, copy=False)
    names = ["A", "B", "G", "R"]  # channels are stored in alphabetical order
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", pixel_type, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = (struct.pack("<ii", _MAGIC, 2)
              + _attr("channels", "chlist", chlist)
              + _attr("compression", "compression", bytes([COMPRESSIONS[compression]]))
              + _attr("dataWindow", "box2i", box)
              + _attr("displayWindow", "box2i", box)
              + _attr("lineOrder", "lineOrder", b"\0")
              + _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
              + _attr("screenWindowWidth", "float", struct.pack("<f", 1.0))
              + b"\0")
    lines = _LINES_PER_BLOCK[compression]
    count = -(-h // lines)
    offsets = np.zeros(count, "<u8")
    with open(path, "wb") as f:
        f.write(header)
        f.write(offsets.tobytes())  # filled in below, once the chunks' sizes are known
        pos = len(header) + 8 * count
        for k, y in enumerate(range(0, h, lines)):
            # (lines, channel A..R, W): each scanline holds all of A, then B, G, R
            raw = stored[y:y + lines, :, [3, 2, 1, 0]].transpose(0, 2, 1).tobytes()
            data = _zip_block(raw) if compression == "zip" else raw
            f.write(struct.pack("<ii", y, len(data)))
            f.write(data)
            offsets[k] = pos
            pos += 8 + len(data)
        f.seek(len(header))
        f.write(offsets.tobytes())


def read_data_window(data: bytes, source: str) -> tuple[int, int]:
    """(height, width) from an OpenEXR header, parsed without decoding any pixel.

    The extension calls this before handing a package's image to Blender's loader, which
    would allocate whatever a hostile header declares; a checksum in the manifest proves
    nothing, since whoever wrote the file wrote the manifest too."""
    from .errors import PackageError

    if len(data) < 8 or struct.unpack_from("<i", data, 0)[0] != _MAGIC:
        raise PackageError(source, "is not an OpenEXR image (bad magic number)")
    pos, end = 8, min(len(data), 1 << 20)  # real headers are a few hundred bytes
    while pos < end:
        if data[pos] == 0:
            break
        name_end = data.find(b"\0", pos, min(end, pos + 256))
        kind_end = data.find(b"\0", name_end + 1, min(end, name_end + 257)) if name_end >= 0 else -1
        if kind_end < 0 or kind_end + 5 > end:
            break
        name = data[pos:name_end]
        (size,) = struct.unpack_from("<i", data, kind_end + 1)
        payload = kind_end + 5
        if size < 0 or payload + size > end:
            break
        if name == b"dataWindow" and size == 16:
            x0, y0, x1, y1 = struct.unpack_from("<iiii", data, payload)
            if x1 < x0 or y1 < y0:
                raise PackageError(source, f"has an empty or inverted data window ({x0}, {y0})-({x1}, {y1})")
            return y1 - y0 + 1, x1 - x0 + 1
        pos = payload + size
    raise PackageError(source, "has a malformed OpenEXR header (no readable dataWindow)")
