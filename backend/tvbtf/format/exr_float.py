"""A minimal OpenEXR writer: uncompressed scanline RGBA float32, in numpy.

For the Blender extension, which must save its atlas exactly (ids and weight rows need
full float32; Blender's own image saving may choose half floats) and cannot use the OpenEXR
library. Readers: any OpenEXR reader (tests read it back with OpenEXR and with Blender).
"""

from __future__ import annotations

import struct

import numpy as np

_MAGIC = 20000630
_FLOAT = 2


def _attr(name: str, kind: str, payload: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(payload)) + payload


def write_rgba_float(path: str, image: np.ndarray) -> None:
    """Write (H, W, 4) float32 RGBA, row 0 = the top of the image, to `path`."""
    image = np.ascontiguousarray(image, dtype="<f4")
    h, w, c = image.shape
    if c != 4:
        raise ValueError("expected RGBA")
    names = ["A", "B", "G", "R"]  # channels are stored in alphabetical order
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, w - 1, h - 1)
    header = (struct.pack("<ii", _MAGIC, 2)
              + _attr("channels", "chlist", chlist)
              + _attr("compression", "compression", b"\0")
              + _attr("dataWindow", "box2i", box)
              + _attr("displayWindow", "box2i", box)
              + _attr("lineOrder", "lineOrder", b"\0")
              + _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0))
              + _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0))
              + _attr("screenWindowWidth", "float", struct.pack("<f", 1.0))
              + b"\0")
    line_bytes = w * 4 * 4
    first = len(header) + 8 * h
    offsets = np.arange(h, dtype="<u8") * (8 + line_bytes) + first
    planar = image[:, :, [3, 2, 1, 0]].transpose(0, 2, 1)  # (H, channel A..R, W)
    with open(path, "wb") as f:
        f.write(header)
        f.write(offsets.tobytes())
        for y in range(h):
            f.write(struct.pack("<ii", y, line_bytes))
            f.write(planar[y].tobytes())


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
