"""The University of Bonn UBO2014 `.btf` file, DFMF variant (`!DFMF08FC`, optionally `R`).

Layout as read by Bonn's btflib (MATLAB) and the btf.hh loader behind btf-extractor; see
docs/bonn-btf.md for the field list and what tvbtf supports. Little-endian throughout.
Pure standard library + numpy; every size is checked against the file's length before
anything is allocated, so a hostile header cannot exhaust memory.
"""

from __future__ import annotations

import mmap
import os
import struct
from dataclasses import dataclass, field

import numpy as np

from .errors import PackageError

SIGNATURE = b"!DFMF08FC"
ROTATIONS_FLAG = b"R"
HEADER_VERSION = 4
_TEXT_FIELD = 80
_SCALARS = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
MAX_DIRECTIONS = 4096
MAX_CHANNELS = 16
MAX_COMPONENTS = 4096
MAX_TEXT = 1 << 20

# Colour models of btflib's undecorrelate.m that are linear (rgb = A @ c + b) and so can be
# folded into per-channel PCA factors exactly; 3 (PCA) uses the file's own transform and mean.
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
YCOCG_TO_RGB = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]])
COLOR_MODEL_NAMES = {0: "RGB", 1: "YUV", 2: "Lab", 3: "PCA", 4: "YCoCg", 5: "spectral", 6: "spectral linear",
                     9: "log Y, U, V", 10: "log Y, log U, log V", 11: "log Y, U/Y, V/Y", 12: "log RGB"}


@dataclass
class BonnChannel:
    """One channel's factors: value[v * L + l, y * W + x] = sum_k U[., k] * SxV[., k]."""

    S: np.ndarray  # (k,) informational: readers do not use it (it is folded into SxV)
    U: np.ndarray  # (views * lights, k)
    SxV: np.ndarray  # (width * height, k); texel row y counted from the bottom of the image


@dataclass
class BonnBTF:
    views: np.ndarray  # (V, 2) theta, phi in radians
    lights: np.ndarray  # (L, 2) theta, phi in radians, the same list for every view
    width: int
    height: int
    channels: list[BonnChannel]
    color_model: int = 0
    color_mean: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.float32))
    color_transform: np.ndarray = field(default_factory=lambda: np.eye(3, dtype=np.float32))
    cosine_flag: int = 1  # 1: the cosine of the light's polar angle is in the data
    pixels_per_mm: float = 0.0
    rgb_scale: np.ndarray = field(default_factory=lambda: np.ones(3, dtype=np.float32))
    measurement_setup: str = ""
    image_sensor: str = ""
    light_source: str = ""
    xml: str = ""
    channel_names: list[str] = field(default_factory=lambda: ["R", "G", "B"])
    version: int = HEADER_VERSION
    rotations: np.ndarray | None = None  # (n, 3, 3) when the signature ends in R

    def color_map(self, source: str) -> tuple[np.ndarray, np.ndarray]:
        """(A, b) with rgb = A @ channel_values + b, for the linear colour models."""
        if len(self.channels) != 3:
            raise PackageError(source, f"has {len(self.channels)} channels; only 3-channel colour files are supported")
        if self.color_model == 0:
            return np.eye(3), np.zeros(3)
        if self.color_model == 1:
            return YUV_TO_RGB, np.zeros(3)
        if self.color_model == 3:
            return self.color_transform.astype(np.float64).T, self.color_mean.astype(np.float64)
        if self.color_model == 4:
            return YCOCG_TO_RGB, np.zeros(3)
        name = COLOR_MODEL_NAMES.get(self.color_model, "unknown")
        raise PackageError(source, f"uses colour model {self.color_model} ({name}), which is not linear; "
                                   "supported: 0 RGB, 1 YUV, 3 PCA, 4 YCoCg")


class _Cursor:
    def __init__(self, buf, source: str):
        self.buf = buf
        self.pos = 0
        self.source = source

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > len(self.buf):
            raise PackageError(self.source, f"is truncated: {what} needs {n} bytes at offset {self.pos}, "
                                            f"file has {len(self.buf)}")

    def take(self, n: int, what: str) -> bytes:
        self.need(n, what)
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += n
        return out

    def u32(self, what: str) -> int:
        return struct.unpack("<I", self.take(4, what))[0]

    def i32(self, what: str) -> int:
        return struct.unpack("<i", self.take(4, what))[0]

    def u8(self, what: str) -> int:
        return self.take(1, what)[0]

    def array(self, dtype, count: int, what: str) -> np.ndarray:
        dtype = np.dtype(dtype)
        self.need(count * dtype.itemsize, what)
        out = np.frombuffer(self.buf, dtype=dtype, count=count, offset=self.pos).copy()
        self.pos += count * dtype.itemsize
        return out

    def text(self, n: int, what: str) -> str:
        return self.take(n, what).split(b"\0", 1)[0].decode("latin-1")

    def bounded(self, value: int, lo: int, hi: int, what: str) -> int:
        if not lo <= value <= hi:
            raise PackageError(self.source, f"{what} is {value}, outside [{lo}, {hi}]")
        return value


def read_bonn(path: str | os.PathLike) -> BonnBTF:
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise PackageError(path, "is empty (0 bytes)")
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                return parse_bonn(mm, path)
    except OSError as e:
        raise PackageError(path, f"cannot be read ({e.strerror or e})") from None


def parse_bonn(buf, source: str = "<btf>") -> BonnBTF:
    """Parse a DFMF .btf from a bytes-like object."""
    c = _Cursor(buf, source)
    if len(buf) < len(SIGNATURE) or bytes(buf[:len(SIGNATURE)]) != SIGNATURE:
        head = bytes(buf[:10])
        raise PackageError(source, f"is not a Bonn DFMF .btf (signature {head!r}, expected {SIGNATURE!r})")
    c.pos = len(SIGNATURE)
    with_rotations = c.pos < len(buf) and bytes(buf[c.pos:c.pos + 1]) == ROTATIONS_FLAG
    c.pos += with_rotations

    start = c.pos
    header_size = c.u32("header size")
    c.need(header_size - 4, "header")
    version = c.bounded(c.u32("header version"), 1, 4, "header version")
    setup = c.text(_TEXT_FIELD, "measurement setup")
    sensor = c.text(_TEXT_FIELD, "image sensor")
    light = c.text(_TEXT_FIELD, "light source")
    ppmm = struct.unpack("<f", c.take(4, "pixels per mm"))[0]
    rgb_scale = c.array("<f4", 3, "RGB scale")
    cosine_flag, xml, names = 0, "", ["R", "G", "B"]
    if version > 1:
        cosine_flag = c.u32("cosine flag")
    if version > 2:
        n = c.bounded(c.u32("XML length"), 0, MAX_TEXT, "XML length")
        xml = c.take(n, "XML").decode("utf-8", "replace")
    if version > 3:
        count = c.bounded(c.u32("channel count"), 1, MAX_CHANNELS, "channel count")
        names = []
        for i in range(count):
            n = c.bounded(c.u32("channel name length"), 0, 256, f"channel {i} name length")
            names.append(c.take(n, "channel name").decode("latin-1"))
    if c.pos - start != header_size:
        raise PackageError(source, f"header size field says {header_size} bytes, fields take {c.pos - start}")

    n_views = c.bounded(c.u32("view count"), 1, MAX_DIRECTIONS, "view count")
    views = np.empty((n_views, 2), dtype=np.float32)
    lights = None
    for v in range(n_views):
        views[v] = c.array("<f4", 2, f"view {v} direction")
        n_lights = c.bounded(c.u32("light count"), 1, MAX_DIRECTIONS, f"view {v} light count")
        these = c.array("<f4", 2 * n_lights, f"view {v} light directions").reshape(n_lights, 2)
        if lights is None:
            lights = these
        elif these.shape != lights.shape or not np.array_equal(these, lights):
            raise PackageError(source, f"view {v} has a different light list from view 0; "
                                       "only a common light set is supported")
    width = c.bounded(c.u32("width"), 1, 1 << 16, "width")
    height = c.bounded(c.u32("height"), 1, 1 << 16, "height")
    rotations = None
    if with_rotations:
        n_rot = c.u32("rotation count")
        c.need(n_rot * 36, "rotations")
        rotations = c.array("<f4", 9 * n_rot, "rotations").reshape(n_rot, 3, 3)

    n_comp = c.bounded(c.u32("component count"), 1, MAX_COMPONENTS, "component count")
    color_model = c.i32("colour model")
    color_mean = c.array("<f4", 3, "colour mean")
    color_transform = c.array("<f4", 9, "colour transform").reshape(3, 3)
    if not (np.isfinite(color_mean).all() and np.isfinite(color_transform).all()):
        raise PackageError(source, "colour mean or transform holds NaN or Inf")
    rows_expected = n_views * len(lights)
    cols_expected = width * height
    channels = []
    for ch in range(len(names)):
        what = f"channel {ch}"
        scalar = c.u8(f"{what} scalar size")
        if scalar not in _SCALARS:
            raise PackageError(source, f"{what} scalar size is {scalar}; expected 2 (half), 4 (float) or 8 (double)")
        dtype = _SCALARS[scalar]
        k = c.bounded(c.u32(f"{what} components"), 1, n_comp, f"{what} components")
        rows = c.u32(f"{what} rows")
        cols = c.u32(f"{what} columns")
        if rows != rows_expected or cols != cols_expected:
            raise PackageError(source, f"{what} is {rows} x {cols}, expected (views x lights) {rows_expected} "
                                       f"x (width x height) {cols_expected}")
        c.need((k + rows * k + cols * k) * dtype.itemsize, f"{what} factors")
        with np.errstate(over="ignore"):  # doubles beyond float32 become Inf, refused just below
            S = c.array(dtype, k, f"{what} S").astype(np.float32)
            U = c.array(dtype, rows * k, f"{what} U").reshape(rows, k).astype(np.float32)
            SxV = c.array(dtype, cols * k, f"{what} SxV").reshape(cols, k).astype(np.float32)
        for name, a in (("S", S), ("U", U), ("SxV", SxV)):
            if not np.isfinite(a).all():
                raise PackageError(source, f"{what} {name} holds NaN or Inf")
        channels.append(BonnChannel(S, U, SxV))
    if c.pos != len(buf):
        raise PackageError(source, f"has {len(buf) - c.pos} unexpected bytes after the last channel")
    for name, a in (("view", views), ("light", lights)):
        if not np.isfinite(a).all():
            raise PackageError(source, f"a {name} direction is NaN or Inf")
    return BonnBTF(
        views=views, lights=lights, width=width, height=height, channels=channels, color_model=color_model,
        color_mean=color_mean, color_transform=color_transform, cosine_flag=cosine_flag, pixels_per_mm=ppmm,
        rgb_scale=rgb_scale, measurement_setup=setup, image_sensor=sensor, light_source=light, xml=xml,
        channel_names=names, version=version, rotations=rotations,
    )


def _text80(s: str) -> bytes:
    raw = s.encode("latin-1", "replace")[:_TEXT_FIELD - 1]
    return raw + b"\0" * (_TEXT_FIELD - len(raw))


def write_bonn(f, btf: BonnBTF, scalar_size: int = 2) -> None:
    """Write `btf` to the binary file object `f` (header version 4, signature with R)."""
    dtype = _SCALARS[scalar_size]
    rotations = btf.rotations if btf.rotations is not None else np.zeros((0, 3, 3), dtype=np.float32)
    f.write(SIGNATURE + ROTATIONS_FLAG)
    xml = btf.xml.encode("utf-8")
    body = bytearray()
    body += struct.pack("<I", HEADER_VERSION)
    body += _text80(btf.measurement_setup) + _text80(btf.image_sensor) + _text80(btf.light_source)
    body += struct.pack("<f", btf.pixels_per_mm) + np.asarray(btf.rgb_scale, "<f4").tobytes()
    body += struct.pack("<I", btf.cosine_flag)
    body += struct.pack("<I", len(xml)) + xml
    body += struct.pack("<I", len(btf.channel_names))
    for name in btf.channel_names:
        raw = name.encode("latin-1")
        body += struct.pack("<I", len(raw)) + raw
    f.write(struct.pack("<I", len(body) + 4) + body)
    lights = np.asarray(btf.lights, "<f4")
    light_block = struct.pack("<I", len(lights)) + lights.tobytes()
    f.write(struct.pack("<I", len(btf.views)))
    for v in np.asarray(btf.views, "<f4"):
        f.write(v.tobytes() + light_block)
    f.write(struct.pack("<II", btf.width, btf.height))
    f.write(struct.pack("<I", len(rotations)) + np.asarray(rotations, "<f4").tobytes())
    f.write(struct.pack("<I", max(ch.U.shape[1] for ch in btf.channels)))
    f.write(struct.pack("<i", btf.color_model))
    f.write(np.asarray(btf.color_mean, "<f4").tobytes() + np.asarray(btf.color_transform, "<f4").tobytes())
    for ch in btf.channels:
        k = ch.U.shape[1]
        f.write(struct.pack("<BIII", scalar_size, k, ch.U.shape[0], ch.SxV.shape[0]))
        for a in (ch.S, ch.U, ch.SxV):
            f.write(np.ascontiguousarray(a, dtype=dtype).tobytes())
