"""The extension reads an EXR's size from its header itself before Blender loads it: a
hostile package's image cannot make Blender allocate what its header declares."""

import struct

import numpy as np
import pytest

from tvbtf.format.errors import PackageError
from tvbtf.format.exr_float import read_data_window, write_rgba_float
from tvbtf.common.images import write_rgba


@pytest.mark.parametrize("writer", ["openexr-float", "openexr-half", "extension"])
def test_size_from_real_headers(tmp_path, writer):
    path = tmp_path / "a.exr"
    image = np.zeros((6, 9, 4), np.float32)
    if writer == "extension":
        write_rgba_float(str(path), image)
    else:
        write_rgba(path, image, half=writer.endswith("half"))
    assert read_data_window(path.read_bytes(), "a.exr") == (6, 9)


def test_a_forged_window_is_reported_without_reading_pixels(tmp_path):
    path = tmp_path / "a.exr"
    write_rgba_float(str(path), np.zeros((2, 2, 4), np.float32))
    data = bytearray(path.read_bytes())
    at = data.find(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    data[at:at + 16] = struct.pack("<iiii", 0, 0, 199_999, 199_999)  # 160 GB of float RGBA
    assert read_data_window(bytes(data[:400]), "a.exr") == (200_000, 200_000)
    data[at:at + 16] = struct.pack("<iiii", 5, 5, 0, 0)
    with pytest.raises(PackageError, match="inverted data window"):
        read_data_window(bytes(data), "a.exr")


@pytest.mark.parametrize("data", [b"", b"\x76\x2f\x31\x01", b"\x76\x2f\x31\x01\x02\0\0\0" + b"x" * 5000,
                                  b"\x76\x2f\x31\x01\x02\0\0\0dataWindow\0box2i\0\xff\xff\xff\x7f"])
def test_garbage_is_refused(data):
    with pytest.raises(PackageError, match="a.exr"):
        read_data_window(data, "a.exr")
