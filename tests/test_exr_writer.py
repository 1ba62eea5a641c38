"""The extension's own OpenEXR writer (tvbtf.format.exr_float.write_rgba_float): uncompressed
or ZIP, float32 or half, read back exactly by the OpenEXR library (and by Blender)."""

import importlib.util
import struct
import subprocess
import sys

import numpy as np
import OpenEXR
import pytest

from tvbtf.format.exr_float import read_data_window, write_rgba_float

OPTIONS = [("none", False), ("zip", False), ("none", True), ("zip", True)]
SHAPES = [(37, 5), (1, 1), (100, 33), (16, 7), (17, 3), (5, 300)]  # (rows, columns): one block, a block + 1 line, ...


def _image(shape, seed, half):
    """Normal values with zeros, negative zeros, large and tiny values, whole zero rows (runs
    the ZIP predictor really compresses) and, for float32, random bit patterns (NaN, Inf and
    subnormals included, which deflate cannot shrink)."""
    rng = np.random.default_rng(seed)
    h, w = shape
    img = rng.standard_normal((h, w, 4)).astype(np.float32)
    mask = rng.random((h, w, 4))
    img[mask < 0.15] = 0.0
    img[(mask >= 0.15) & (mask < 0.2)] = -0.0
    large = (mask >= 0.2) & (mask < 0.25)
    img[large] = rng.uniform(-1, 1, large.sum()) * (6e4 if half else 3e38)
    img[(mask >= 0.25) & (mask < 0.3)] *= 1e-6 if half else 1e-38  # half: subnormal or flushed by rounding
    img[::3] = 0.0
    if not half:
        bits = rng.integers(0, 2**32, size=(h, w, 4), dtype=np.uint64).astype(np.uint32).view(np.float32)
        img[1::5] = bits[1::5]
    return img


def _read(path):
    with OpenEXR.File(str(path), separate_channels=True) as f:
        header = dict(f.header())  # emptied when the file closes
        channels = f.channels()
        assert sorted(channels) == ["A", "B", "G", "R"]
        return header, np.stack([channels[c].pixels for c in "RGBA"], axis=-1)


def _chunk_sizes(data: bytes, header_end: int, count: int):
    offsets = struct.unpack_from(f"<{count}Q", data, header_end)
    return [struct.unpack_from("<ii", data, o) for o in offsets]


@pytest.mark.parametrize("compression,half", OPTIONS)
@pytest.mark.parametrize("shape", SHAPES)
def test_written_values_read_back_exactly(tmp_path, shape, compression, half):
    image = _image(shape, seed=shape[0] * 1000 + shape[1], half=half)
    path = tmp_path / "a.exr"
    write_rgba_float(str(path), image, compression=compression, half=half)
    header, got = _read(path)
    want = image.astype(np.float16) if half else image
    assert got.dtype == want.dtype and got.shape == want.shape
    bits = np.uint16 if half else np.uint32
    np.testing.assert_array_equal(got.view(bits), want.view(bits))  # bit for bit: NaN payloads, -0.0
    assert header["compression"] == (OpenEXR.ZIP_COMPRESSION if compression == "zip" else OpenEXR.NO_COMPRESSION)
    low, high = header["dataWindow"]
    assert low.tolist() == [0, 0] and high.tolist() == [shape[1] - 1, shape[0] - 1]
    assert read_data_window(path.read_bytes(), "a.exr") == shape


def test_the_default_is_zip_float32(tmp_path):
    image = _image((20, 9), 1, half=False)
    write_rgba_float(str(tmp_path / "a.exr"), image)
    header, got = _read(tmp_path / "a.exr")
    assert header["compression"] == OpenEXR.ZIP_COMPRESSION and got.dtype == np.float32
    np.testing.assert_array_equal(got.view(np.uint32), image.view(np.uint32))


def test_zip_blocks_are_16_lines_and_incompressible_ones_are_stored_raw(tmp_path):
    """Rows 0-15 random bits (deflate gains nothing: stored raw, as OpenEXR does), rows 16-31
    zeros (compressed), rows 32-36 a short last block."""
    rng = np.random.default_rng(7)
    image = np.zeros((37, 64, 4), np.float32)
    image[:16] = rng.integers(0, 2**32, size=(16, 64, 4), dtype=np.uint64).astype(np.uint32).view(np.float32)
    image[32:] = 1.5
    path = tmp_path / "a.exr"
    write_rgba_float(str(path), image)
    data = path.read_bytes()
    header_end = data.index(b"screenWindowWidth\0float\0") + len(b"screenWindowWidth\0float\0") + 4 + 4 + 1
    chunks = _chunk_sizes(data, header_end, 3)
    raw = 64 * 4 * 4
    assert [y for y, _ in chunks] == [0, 16, 32]
    assert chunks[0][1] == 16 * raw
    assert chunks[1][1] < raw and chunks[2][1] < raw
    _, got = _read(path)
    np.testing.assert_array_equal(got.view(np.uint32), image.view(np.uint32))


@pytest.mark.parametrize("half", [False, True])
def test_a_mostly_zero_image_compresses_to_a_small_fraction(tmp_path, half):
    image = np.zeros((512, 512, 4), np.float32)
    image[:40, :100] = np.random.default_rng(2).random((40, 100, 4))
    image[-1, :30] = np.arange(120).reshape(30, 4)  # like the atlas's directory row
    sizes = {}
    for compression in ("none", "zip"):
        path = tmp_path / f"{compression}.exr"
        write_rgba_float(str(path), image, compression=compression, half=half)
        sizes[compression] = path.stat().st_size
        _, got = _read(path)
        np.testing.assert_array_equal(got, image.astype(np.float16) if half else image)
    assert sizes["none"] > 512 * 512 * 4 * (2 if half else 4)
    assert sizes["zip"] < sizes["none"] / 20, sizes


def test_half_refuses_values_beyond_its_range(tmp_path):
    image = np.zeros((2, 2, 4), np.float32)
    image[0, 0, 0] = 65519.0  # rounds to 65504, the largest half
    write_rgba_float(str(tmp_path / "a.exr"), image, half=True)
    assert _read(tmp_path / "a.exr")[1][0, 0, 0] == 65504
    image[1, 1, 2] = -65520.0  # rounds to -inf
    with pytest.raises(ValueError, match="half-float range"):
        write_rgba_float(str(tmp_path / "b.exr"), image, half=True)
    assert not (tmp_path / "b.exr").exists()
    image[1, 1, 2] = np.inf  # infinity itself is written as it is
    write_rgba_float(str(tmp_path / "c.exr"), image, half=True)
    assert _read(tmp_path / "c.exr")[1][1, 1, 2] == np.inf


@pytest.mark.parametrize("image,kwargs,match", [
    (np.zeros((4, 4, 3), np.float32), {}, "RGBA"),
    (np.zeros((4, 4), np.float32), {}, "RGBA"),
    (np.zeros((4, 4, 4, 1), np.float32), {}, "RGBA"),
    (np.zeros((0, 4, 4), np.float32), {}, "non-empty"),
    (np.zeros((4, 0, 4), np.float32), {}, "non-empty"),
    (np.zeros((4, 4, 4), np.complex64), {}, "real numbers"),
    (np.full((4, 4, 4), "x"), {}, "real numbers"),
    (np.zeros((4, 4, 4), np.float32), {"compression": "piz"}, "compression"),
    (np.zeros((4, 4, 4), np.float32), {"compression": 3}, "compression"),
    (np.zeros((4, 4, 4), np.float32), {"half": "yes"}, "half"),
])
def test_wrong_input_is_a_clear_value_error(tmp_path, image, kwargs, match):
    with pytest.raises(ValueError, match=match):
        write_rgba_float(str(tmp_path / "a.exr"), image, **kwargs)
    assert not (tmp_path / "a.exr").exists()


def test_float64_and_integer_input_is_converted(tmp_path):
    image = np.arange(3 * 5 * 4, dtype=np.float64).reshape(3, 5, 4) / 7
    for source, half in ((image, False), (image, True), (np.arange(60).reshape(3, 5, 4), False)):
        write_rgba_float(str(tmp_path / "a.exr"), source, half=half)
        np.testing.assert_array_equal(_read(tmp_path / "a.exr")[1], source.astype(np.float16 if half else np.float32))


@pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="bpy (Blender module) not installed")
def test_blender_reads_the_zip_files_exactly(tmp_path):
    """Blender's own loader (the extension's reader of its atlas), in a subprocess."""
    images = {False: _image((37, 21), 3, half=False), True: _image((37, 21), 3, half=True)}
    images[False][~np.isfinite(images[False])] = 0.0
    for compression, half in OPTIONS:
        write_rgba_float(str(tmp_path / f"{compression}-{half}.exr"), images[half], compression=compression, half=half)
        np.save(tmp_path / f"{compression}-{half}.npy", images[half].astype(np.float16 if half else np.float32))
    script = f"""
import bpy, numpy as np
for name in {[f'{c}-{h}' for c, h in OPTIONS]!r}:
    ref = np.load({str(tmp_path)!r} + '/' + name + '.npy').astype(np.float32)
    img = bpy.data.images.load({str(tmp_path)!r} + '/' + name + '.exr')
    img.colorspace_settings.name = 'Non-Color'
    w, h = img.size
    buf = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(buf)
    got = buf.reshape(h, w, 4)[::-1]
    assert (h, w) == ref.shape[:2], (name, w, h)
    assert np.array_equal(got.view(np.uint32), ref.view(np.uint32)), name
print('ok')
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stdout[-2000:] + proc.stderr[-2000:]
