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
