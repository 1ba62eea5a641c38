"""Fuzzing harness for the package readers: seeds, mutators and guarded checks.

Shared by tests/test_fuzz.py (the short fuzz CI runs, driven by hypothesis) and
bench/fuzz_readers.py (the long run). Each `check_<target>(data)` feeds bytes to one reader;
the only exception a reader may raise is TvbtfError with a one-line message naming the file.
Anything else escaping is a *crash*, running past the time limit a *hang*, and memory beyond
the budget an *allocation* finding; a TvbtfError whose message breaks the rules is a
*message* finding.

Targets: `manifest` (manifest.json text through read_manifest), `zip` (a .tvbtf zip opened
and every factor image loaded), `folder` (the same for a folder package; the input is a zip
the harness unpacks), `exr` (images.read_rgba), `bonn` (read_bonn and the import conversion).
"""

from __future__ import annotations

import atexit
import functools
import hashlib
import io
import json
import os
import random
import re
import resource
import shutil
import signal
import stat
import struct
import sys
import tempfile
import time
import traceback
import warnings
import zipfile
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "backend") not in sys.path:
    sys.path.insert(0, str(ROOT / "backend"))

import OpenEXR  # noqa: E402

from tvbtf.common import images  # noqa: E402
from tvbtf.common.directions import direction_set, spherical_to_vectors  # noqa: E402
from tvbtf.format.bonn import BonnBTF, BonnChannel, parse_bonn, read_bonn, write_bonn  # noqa: E402
from tvbtf.format.container import PackageSource, read_manifest  # noqa: E402
from tvbtf.format.errors import TvbtfError  # noqa: E402
from tvbtf.format.exr_float import write_rgba_float  # noqa: E402
from tvbtf.format.schema import MANIFEST_NAME, TimeStep  # noqa: E402
from tvbtf.package.interop import bonn_to_content  # noqa: E402
from tvbtf.package.io import ChannelFactors, PackageContent, open_package, write_package  # noqa: E402

TARGETS = ("manifest", "zip", "folder", "exr", "bonn")
TIME_LIMIT_S = 2.0
MEMORY_LIMIT_MB = 1024
MAX_MESSAGE_CHARS = 1000
_ZIP_DATE = (2020, 1, 1, 0, 0, 0)

# ----------------------------------------------------------------------------- seeds


def _directions():
    # zenith and three at 45 degrees: the smallest dome that triangulates (3 triangles)
    return direction_set("fuzz-4", spherical_to_vectors([0.0, 45.0, 45.0, 45.0], [0.0, 0.0, 120.0, 240.0]))


def _content(width: int, height: int, steps: int, channels: Sequence[str], components: int, seed: int):
    rng = np.random.default_rng(seed)
    d = _directions()
    n = len(d)
    factors = [[ChannelFactors(
        mean=rng.uniform(0.05, 0.6, (n, n)).astype(np.float32),
        singular_values=np.sort(rng.uniform(1, 5, components))[::-1],
        spatial=rng.standard_normal((height, width, components)).astype(np.float32),
        angular=rng.standard_normal((n, n, components)).astype(np.float32),
    ) for _ in channels] for _ in range(steps)]
    return PackageContent(
        material_name="fuzz", size_mm=(4.0, 3.0), views=d, lights=d, time_unit="min",
        steps=[TimeStep(10.0 * s, f"{s}") for s in range(steps)], factors=factors, channels=tuple(channels),
    )


def _exr_bytes(image: np.ndarray, compression, tiled: bool = False) -> bytes:
    header = {"compression": compression, "type": OpenEXR.tiledimage if tiled else OpenEXR.scanlineimage}
    if tiled:
        tiles = OpenEXR.TileDescription()
        tiles.xSize, tiles.ySize, tiles.mode = 4, 4, OpenEXR.ONE_LEVEL
        header["tiles"] = tiles
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "s.exr")
        with OpenEXR.File(header, {"RGBA": image}) as f:
            f.write(path)
        return Path(path).read_bytes()


def _bonn_seed(scalar: int, rotations: int, seed: int, color_model: int = 0, cosine_flag: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    d = _directions()
    angles = np.radians(d.angles_deg()).astype(np.float32)
    n, w, h, k = len(d), 4, 3, 2
    channels = [BonnChannel(S=np.array([2.0, 1.0], np.float32), U=rng.uniform(-1, 1, (n * n, k)).astype(np.float32),
                            SxV=rng.uniform(-1, 1, (w * h, k)).astype(np.float32)) for _ in range(3)]
    btf = BonnBTF(views=angles, lights=angles, width=w, height=h, channels=channels, xml="<x/>",
                  measurement_setup="fuzz", rotations=np.tile(np.eye(3, dtype=np.float32), (rotations, 1, 1)),
                  color_model=color_model, cosine_flag=cosine_flag, pixels_per_mm=2.0,
                  color_mean=np.array([0.1, 0.2, 0.3], np.float32),
                  color_transform=np.array([[0.6, 0.5, 0.6], [0.6, -0.8, 0.1], [0.5, 0.3, -0.8]], np.float32))
    buf = io.BytesIO()
    write_bonn(buf, btf, scalar_size=scalar)
    return buf.getvalue()


def _bonn_old_header(data: bytes, version: int) -> bytes:
    """A write_bonn file rewritten with header `version` (1..3) and no rotations block, as
    older Bonn files are: the version-4 fields past the cutoff are dropped."""
    pos = 10  # signature + R
    size = struct.unpack_from("<I", data, pos)[0]
    body = data[pos + 4:pos + size]
    fixed = body[:4 + 3 * 80 + 16]
    rest = body[len(fixed):]
    cosine, rest = rest[:4], rest[4:]
    xml_len = struct.unpack_from("<I", rest)[0]
    xml = rest[:4 + xml_len]
    new = struct.pack("<I", version) + fixed[4:] + (cosine if version > 1 else b"") + (xml if version > 2 else b"")
    tail = data[pos + size:]
    n_views = struct.unpack_from("<I", tail)[0]
    n_lights = struct.unpack_from("<I", tail, 12)[0]
    dims_end = 4 + n_views * (8 + 4 + 8 * n_lights) + 8
    n_rot = struct.unpack_from("<I", tail, dims_end)[0]
    tail = tail[:dims_end] + tail[dims_end + 4 + 36 * n_rot:]
    return b"!DFMF08FC" + struct.pack("<I", len(new) + 4) + new + tail


@functools.lru_cache(maxsize=None)
def seeds() -> dict[str, tuple[bytes, ...]]:
    """Small valid inputs per target, made by the library's own writers (each reads in ~1 ms)."""
    out: dict[str, list[bytes]] = {t: [] for t in TARGETS}
    with tempfile.TemporaryDirectory() as tmp:
        packages = [
            write_package(Path(tmp) / "a.tvbtf", _content(4, 4, 1, ("R",), 2, 0)),
            write_package(Path(tmp) / "b.tvbtf", _content(4, 3, 1, ("R", "G"), 5, 1), half=True),
        ]
        many_steps = write_package(Path(tmp) / "c.tvbtf", _content(2, 2, 3, ("R", "G", "B"), 1, 2))
        with zipfile.ZipFile(many_steps) as zf:
            out["manifest"].append(zf.read(MANIFEST_NAME))
        for path in packages:
            data = path.read_bytes()
            out["zip"].append(data)
            out["folder"].append(data)
            with zipfile.ZipFile(io.BytesIO(data)) as zf:
                out["manifest"].append(zf.read(MANIFEST_NAME))
                out["exr"].append(zf.read(sorted(n for n in zf.namelist() if n.endswith("spatial.exr"))[0]))
        members = _unzip(out["zip"][0])
        out["zip"].append(_rezip([Member(m.name, m.data, zipfile.ZIP_DEFLATED) for m in members]))
        write_rgba_float(os.path.join(tmp, "plain.exr"), np.arange(48, dtype=np.float32).reshape(4, 3, 4),
                         compression="none")
        out["exr"].append(Path(tmp, "plain.exr").read_bytes())
    # smooth 8 x 8 images, so that every codec really compresses (tiny noise is stored raw)
    y, x = np.mgrid[0:8, 0:8]
    smooth = np.stack([x * 0.25, y * 0.5, x * y * 0.1, np.ones_like(x)], -1).astype(np.float32)
    for name, dtype in (("RLE", np.float32), ("ZIPS", np.float16), ("ZIP", np.float32), ("PIZ", np.float16),
                        ("PXR24", np.float32), ("B44", np.float16), ("DWAA", np.float32), ("ZSTD", np.float32),
                        ("HTJ2K32", np.float16)):
        out["exr"].append(_exr_bytes(smooth.astype(dtype), getattr(OpenEXR, f"{name}_COMPRESSION")))
    out["exr"].append(_exr_bytes(smooth, OpenEXR.ZIP_COMPRESSION, tiled=True))
    out["bonn"] += [_bonn_seed(2, 0, 0), _bonn_seed(4, 1, 1), _bonn_seed(8, 0, 2), _bonn_seed(4, 0, 3, color_model=3),
                    _bonn_seed(2, 0, 4, color_model=1, cosine_flag=0), _bonn_seed(4, 0, 5, color_model=4)]
    out["bonn"] += [_bonn_old_header(out["bonn"][0], v) for v in (1, 3)]
    return {t: tuple(v) for t, v in out.items()}


# ----------------------------------------------------------------------------- byte mutations

INTERESTING8 = (0, 1, 0x7F, 0x80, 0xFF)
INTERESTING32 = (0, 1, 2, 3, 4, 7, 8, 16, 255, 256, 4095, 4096, 4097, 0x7FFF, 0x8000, 0xFFFF, 0x10000,
                 1 << 24, 1 << 30, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFE, 0xFFFFFFFF)


class Log:
    """Names of the mutations applied to one input, and their counts over a run."""

    def __init__(self):
        self.total: Counter = Counter()
        self.current: list[str] = []

    def __call__(self, name: str) -> None:
        self.total[name] += 1
        self.current.append(name)

    def start(self) -> None:
        self.current = []


def _int_fields(data: bytes, window: int = 4096) -> np.ndarray:
    """Offsets where a little-endian u32 holding a small positive value starts: counts, sizes,
    lengths and offsets of the header, whatever the format."""
    head = np.frombuffer(data[:window + 3], dtype=np.uint8).astype(np.uint32)
    if len(head) < 4:
        return np.empty(0, dtype=np.int64)
    vals = head[:-3] | head[1:-2] << 8 | head[2:-1] << 16 | head[3:] << 24
    return np.flatnonzero((vals >= 1) & (vals <= 1 << 20))


def _set_int(rng: random.Random, data: bytearray, pos: int) -> None:
    old = struct.unpack_from("<I", data, pos)[0]
    new = rng.choice(INTERESTING32 + (old - 1, old + 1, old * 2, old << 8, old << 16, -old, len(data), len(data) - pos))
    if rng.random() < 0.2 and pos + 8 <= len(data):
        struct.pack_into("<Q", data, pos, rng.choice((new % 2**32, 2**63 - 1, 2**64 - 1, 2**40)))
    else:
        struct.pack_into("<I", data, pos, new % 2**32)


def _span(rng: random.Random, n: int) -> tuple[int, int]:
    start = rng.randrange(n)
    length = min(n - start, rng.choice((1, 2, 4, 8, 16, 64, 256, rng.randrange(1, n + 1))))
    return start, length


def mutate_bytes(data: bytes, rng: random.Random, pool: Sequence[bytes], log: Log, ops: int | None = None) -> bytes:
    """1-4 generic byte edits: bit flips, interesting bytes, header integers made huge or
    negative, truncation, chunk deletion/duplication/insertion, splicing with another input."""
    buf = bytearray(data)
    for _ in range(ops or rng.choice((1, 1, 1, 2, 2, 3, 4))):
        if not buf:
            buf += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16)))
            log("bytes.grow-empty")
            continue
        op = rng.choice(("bitflip", "bitflip", "byte", "byte-random", "int", "int", "int", "truncate",
                         "delete", "duplicate", "insert", "overwrite", "splice", "extend"))
        log(f"bytes.{op}")
        n = len(buf)
        if op == "bitflip":
            for _ in range(rng.choice((1, 1, 2, 4, 8))):
                buf[rng.randrange(n)] ^= 1 << rng.randrange(8)
        elif op == "byte":
            buf[rng.randrange(n)] = rng.choice(INTERESTING8)
        elif op == "byte-random":
            for _ in range(rng.choice((1, 2, 8))):
                buf[rng.randrange(n)] = rng.randrange(256)
        elif op == "int":
            fields = _int_fields(bytes(buf))
            pos = int(rng.choice(fields)) if len(fields) and rng.random() < 0.85 else rng.randrange(max(n - 3, 1))
            if pos + 4 <= n:
                _set_int(rng, buf, pos)
        elif op == "truncate":
            del buf[rng.randrange(n):]
        elif op == "delete":
            start, length = _span(rng, n)
            del buf[start:start + length]
        elif op == "duplicate":
            start, length = _span(rng, n)
            at = rng.randrange(n + 1)
            buf[at:at] = buf[start:start + length] * rng.choice((1, 1, 2, 16))
        elif op == "insert":
            at = rng.randrange(n + 1)
            size = rng.choice((1, 4, 16, 256))
            fill = bytes([rng.choice(INTERESTING8)]) * size if rng.random() < 0.5 else rng.randbytes(size)
            buf[at:at] = fill
        elif op == "overwrite":
            start, length = _span(rng, n)
            at = rng.randrange(n)
            buf[at:at + length] = buf[start:start + length]
        elif op == "splice":
            other = rng.choice(pool) if pool else bytes(buf)
            cut, cut_other = rng.randrange(n + 1), rng.randrange(len(other) + 1)
            buf = buf[:cut] + other[cut_other:]
        elif op == "extend":
            buf += bytes(rng.choice((1, 16, 4096))) if rng.random() < 0.5 else rng.randbytes(rng.choice((1, 16, 4096)))
    return bytes(buf)


# ----------------------------------------------------------------------------- JSON mutations


class _Raw:
    """A piece of JSON text that json.dumps cannot produce (infinite literals, deep nesting)."""

    def __init__(self, text: str):
        self.text = text


def _json_paths(value, out: list, depth: int = 0) -> list:
    if depth > 8:
        return out
    if isinstance(value, dict):
        for k, v in value.items():
            out.append((value, k))
            _json_paths(v, out, depth + 1)
    elif isinstance(value, list):
        for i, v in enumerate(value[:64]):
            out.append((value, i))
            _json_paths(v, out, depth + 1)
    return out


def _replacement(rng: random.Random, old):
    kind = rng.choice(("type", "number", "number", "special", "text", "text", "container", "container", "deep"))
    if kind == "type":
        return rng.choice((None, True, False, 0, 1, -1, 0.5, "", "1", [], {}, [old], {"x": old}))
    if kind == "number":
        base = old if isinstance(old, (int, float)) and not isinstance(old, bool) and abs(old) < 1e300 else 1
        return rng.choice((base + 1, base - 1, -base, base * 1000, float(base), int(base), 0, -1, 2**31, 2**32,
                           2**63, 2**64 + 1, -2**63, 10**30, 1e308, -1e308, 5e-324, -0.0, 1e-300, 0.1 + 0.2))
    if kind == "special":
        return _Raw(rng.choice(("1e999", "-1e999", "NaN", "Infinity", "-Infinity", "1" + "0" * 5000, "1e400",
                                "-0", "0.0000000000000000000000000001", "1E+2", "123456789012345678901234567890")))
    if kind == "text":
        s = old if isinstance(old, str) else "x"
        return rng.choice(("", s * 2, s[:-1], s + "\u0000", s + "\u00e9\u2603\U0001f600", "\ud800", "x" * 4097,
                           "y" * 100_000, "../" + s, "/" + s, s.replace("/", "\\"), "C:" + s, s + "/", "./" + s,
                           "step000//R_mean.exr", "step000/R_mean.exr", "manifest.json", s.upper(), " " + s, "%s%n"))
    if kind == "container":
        if isinstance(old, list) and old:
            return rng.choice((old[:-1], old + old[-1:], old[::-1], old * 10, old * 1025, [old[0]] * 4097, old[1:],
                               old[:1], [old], []))
        if isinstance(old, dict) and old:
            keys = list(old)
            drop = rng.choice(keys)
            return rng.choice(({k: v for k, v in old.items() if k != drop}, {**old, "extra": 1}, {},
                               list(old.values())))
        return rng.choice(([], {}, [old] * 3, [[old]]))
    depth = rng.choice((10, 100, 900, 990, 1000, 10_000, 100_000))
    return _Raw("[" * depth + "]" * depth if rng.random() < 0.5 else '{"a":' * depth + "1" + "}" * depth)


def _dumps(value, rng: random.Random) -> bytes:
    raws: list[str] = []

    def encode(v):
        if isinstance(v, _Raw):
            raws.append(v.text)
            return f"@@FUZZ{len(raws) - 1}@@"
        if isinstance(v, dict):
            return {k: encode(x) for k, x in v.items()}
        if isinstance(v, list):
            return [encode(x) for x in v]
        return v

    text = json.dumps(encode(value), indent=rng.choice((None, None, 1)), ensure_ascii=rng.random() < 0.5,
                      allow_nan=True)
    for i, raw in enumerate(raws):
        text = text.replace(f'"@@FUZZ{i}@@"', raw)
    return text.encode("utf-8", "surrogatepass")


def mutate_json(data: bytes, rng: random.Random, pool: Sequence[bytes], log: Log) -> bytes:
    """Replace 1-3 random values of a JSON document (another type, a huge or infinite number,
    a long string, deep nesting, a longer or shorter list), delete or add keys, swap values."""
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):  # the input is no longer JSON: mutate its bytes instead
        return mutate_bytes(data, rng, pool, log)
    for _ in range(rng.choice((1, 1, 1, 2, 3))):
        paths = _json_paths(doc, [])
        if not paths:
            doc = _replacement(rng, doc)
            log("json.replace-root")
            continue
        parent, key = rng.choice(paths)
        op = rng.choice(("replace", "replace", "replace", "delete", "add", "swap", "rename"))
        log(f"json.{op}")
        if op == "replace":
            parent[key] = _replacement(rng, parent[key])
        elif op == "delete":
            del parent[key]
        elif op == "add":
            if isinstance(parent, dict):
                parent[rng.choice(("extra", "script", "", "format", "\u0000"))] = _replacement(rng, None)
            else:
                parent.insert(rng.randrange(len(parent) + 1), rng.choice(parent))
        elif op == "swap":
            other_parent, other_key = rng.choice(paths)
            parent[key], other_parent[other_key] = other_parent[other_key], parent[key]
        elif op == "rename" and isinstance(parent, dict):
            parent[rng.choice(("Format", key + "_", key.upper() if isinstance(key, str) else "k"))] = parent.pop(key)
    try:
        text = _dumps(doc, rng)
    except (ValueError, RecursionError):  # a swap made a cycle or a too-deep tree: keep the input
        text = data
    if rng.random() < 0.15:
        text = mutate_bytes(text, rng, pool, log, ops=1)
    if rng.random() < 0.03:
        log("json.encoding")
        text = rng.choice((b"\xef\xbb\xbf" + text, text.decode("utf-8", "replace").encode("utf-16"), text + b"\0"))
    return text


# ----------------------------------------------------------------------------- EXR mutations


def _exr_attributes(data: bytes):
    """(attributes [(name, type, payload)], end of header) of a single-part EXR, or None."""
    if len(data) < 8:
        return None
    attrs, pos = [], 8
    while pos < len(data) and data[pos] != 0:
        end = data.find(b"\0", pos)
        end2 = data.find(b"\0", end + 1)
        if end < 0 or end2 < 0 or end2 + 5 > len(data):
            return None
        size = struct.unpack_from("<i", data, end2 + 1)[0]
        start = end2 + 5
        if size < 0 or start + size > len(data):
            return None
        attrs.append((data[pos:end], data[end + 1:end2], data[start:start + size]))
        pos = start + size
    return attrs, pos + 1


def _exr_join(version: bytes, attrs, rest: bytes) -> bytes:
    head = b"".join(n + b"\0" + t + b"\0" + struct.pack("<i", len(p)) + p for n, t, p in attrs)
    return version + head + b"\0" + rest


def mutate_exr(data: bytes, rng: random.Random, pool: Sequence[bytes], log: Log) -> bytes:
    """Edit one header attribute of an EXR (data window, channel list, compression, tiles...),
    or the offset table after the header; byte edits when the header no longer parses."""
    parsed = _exr_attributes(data)
    if parsed is None or not parsed[0]:
        return mutate_bytes(data, rng, pool, log)
    attrs, end = parsed
    version, rest = data[:8], data[end:]
    i = rng.randrange(len(attrs))
    name, kind, payload = attrs[i]
    op = rng.choice(("window", "window", "channels", "channels", "compression", "payload", "drop", "duplicate",
                     "offsets", "version", "type"))
    log(f"exr.{op}")
    if op == "window":
        i = next((j for j, a in enumerate(attrs) if a[0] == rng.choice((b"dataWindow", b"displayWindow"))), i)
        big = rng.choice((0, 1, 2, 3, 7, 8, 9, 15, 16, 255, 4095, 65535, 1 << 20, 1 << 24, 2**31 - 1, -1, -2**31))
        box = [0, 0, 3, 3]
        box[rng.randrange(4)] = big
        if rng.random() < 0.5:
            box[rng.randrange(4)] = rng.choice((0, -1, big, 2**30))
        attrs[i] = (attrs[i][0], attrs[i][1], struct.pack("<iiii", *box))
    elif op == "channels":
        i = next((j for j, a in enumerate(attrs) if a[0] == b"channels"), i)
        entries = [e for e in attrs[i][2].split(b"\0") if e]  # approximate: names only
        entries = entries[::2] if entries else [b"R"]
        names = [e for e in entries if e.isalpha()] or [b"R", b"G", b"B", b"A"]
        count = rng.choice((0, 1, 3, 4, 5, 64, 1000))
        names = [rng.choice(names + [b"Z", b"AA", b"R"]) for _ in range(count)] if rng.random() < 0.5 else names
        payload = b""
        for n in names:
            ptype = rng.choice((0, 1, 2, 2, 1, 3, 255, -1))
            xs, ys = rng.choice(((1, 1), (1, 1), (2, 2), (0, 1), (1, 0), (3, 1), (2**31 - 1, 1), (-1, -1)))
            payload += n + b"\0" + struct.pack("<iB3xii", ptype, 0, xs, ys)
        attrs[i] = (b"channels", b"chlist", payload + b"\0")
    elif op == "compression":
        i = next((j for j, a in enumerate(attrs) if a[0] == b"compression"), i)
        code = rng.choice((0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 255))
        attrs[i] = (b"compression", b"compression", bytes([code]))
    elif op == "payload":
        attrs[i] = (name, kind, mutate_bytes(payload, rng, pool, log, ops=1))
    elif op == "drop":
        del attrs[i]
    elif op == "duplicate":
        attrs.insert(rng.randrange(len(attrs) + 1), attrs[i])
    elif op == "offsets":
        table = bytearray(rest)
        if len(table) >= 8:
            pos = rng.randrange(0, len(table) - 7) if rng.random() < 0.3 else 8 * rng.randrange(len(table) // 8)
            struct.pack_into("<Q", table, pos, rng.choice((0, 1, len(data), len(data) + 1, 2**31, 2**63, 2**64 - 1)))
        rest = bytes(table)
    elif op == "version":
        # flags: 0x200 tiled, 0x400 long names, 0x800 deep, 0x1000 multi-part
        version = version[:4] + struct.pack("<I", 2 | rng.choice((0, 0x200, 0x400, 0x800, 0x1000, 0x1200, 0xFF00)))
    elif op == "type":
        kind = rng.choice((b"scanlineimage", b"tiledimage", b"deepscanline", b"deeptile", b"x"))
        attrs.append((b"type", b"string", kind))
        if rng.random() < 0.5:
            tiles = struct.pack("<IIB", rng.choice((1, 4, 0, 2**31)), 4, rng.choice((0, 1, 2, 255)))
            attrs.append((b"tiles", b"tiledesc", tiles))
    out = _exr_join(version, attrs, rest)
    return mutate_bytes(out, rng, pool, log, ops=1) if rng.random() < 0.2 else out


# ----------------------------------------------------------------------------- Bonn mutations

SPECIAL_FLOATS = (0.0, -0.0, 1.0, -1.0, np.nan, np.inf, -np.inf, 3e38, -3e38, 65504.0, 65520.0, 1e-45, 1e-8, 1e30)


def mutate_bonn(data: bytes, rng: random.Random, pool: Sequence[bytes], log: Log) -> bytes:
    """Edit the decoded file and write it again: directions made equal, coplanar, below the
    horizon or absurd; colour models and transforms with zeros, NaN, Inf or huge values; other
    channel counts, component counts, sizes, rotations and scalar sizes; byte edits when the
    input no longer parses."""
    try:
        btf = parse_bonn(data)
    except TvbtfError:
        return mutate_bytes(data, rng, pool, log)
    op = rng.choice(("directions", "directions", "color", "color", "cosine", "channels", "values", "size",
                     "rotations", "text", "scalar"))
    log(f"bonn.{op}")
    scalar = rng.choice((2, 4, 8)) if op == "scalar" else rng.choice((2, 4))
    if op == "directions":
        which = rng.choice(("views", "lights"))
        a = getattr(btf, which).astype(np.float64)
        how = rng.choice(("same", "zenith", "one-azimuth", "horizon", "below", "negative", "huge", "duplicate",
                          "few", "special", "reverse"))
        if how == "same":
            a[:] = a[rng.randrange(len(a))]
        elif how == "zenith":
            a[:, 0] = 0.0
        elif how == "one-azimuth":  # all on one great circle: a flat hull
            a[:, 1] = rng.choice((0.0, 1.0))
            a[:, 0] = np.linspace(0.1, 1.2, len(a))
        elif how == "horizon":
            a[rng.randrange(len(a)), 0] = np.pi / 2
        elif how == "below":
            a[rng.randrange(len(a)), 0] = rng.choice((2.0, np.pi, 4.0))
        elif how == "negative":
            a[:, 0] = -a[:, 0]
        elif how == "huge":
            a[rng.randrange(len(a)), rng.randrange(2)] = rng.choice((1e30, 3e38, -3e38, 1e10))
        elif how == "duplicate" and len(a) > 1:
            a[1] = a[0]
        elif how == "few":
            a = a[:rng.choice((1, 2, 3))]
        elif how == "special":
            a[rng.randrange(len(a)), rng.randrange(2)] = rng.choice(SPECIAL_FLOATS)
        elif how == "reverse":
            a = a[::-1]
        log(f"bonn.directions-{how}")
        setattr(btf, which, a.astype(np.float32))
        if how == "few" and which == "views":  # keep U's rows consistent, so the parser goes on
            btf.channels = [BonnChannel(c.S, c.U[:len(a) * len(btf.lights)], c.SxV) for c in btf.channels]
    elif op == "color":
        btf.color_model = rng.choice((0, 1, 2, 3, 3, 3, 4, 5, 6, 9, 12, 13, -1, 2**31 - 1))
        t = btf.color_transform.astype(np.float64)
        how = rng.choice(("entry", "row", "zero", "singular", "mean"))
        if how == "entry":
            t[rng.randrange(3), rng.randrange(3)] = rng.choice(SPECIAL_FLOATS)
        elif how == "row":
            t[rng.randrange(3)] = 0.0
        elif how == "zero":
            t[:] = 0.0
        elif how == "singular":
            t[2] = t[1]
        else:
            btf.color_mean = np.array([rng.choice(SPECIAL_FLOATS), 0.0, 0.0], np.float32)
        with np.errstate(all="ignore"):
            btf.color_transform = t.astype(np.float32)
    elif op == "cosine":
        btf.cosine_flag = rng.choice((0, 1, 2, 2**32 - 1))
    elif op == "channels":
        how = rng.choice(("drop", "add", "names", "components"))
        if how == "drop" and len(btf.channels) > 1:
            btf.channels = btf.channels[:-1]
        elif how == "add":
            btf.channels = btf.channels + btf.channels[:1]
        elif how == "names":
            btf.channel_names = btf.channel_names[:rng.choice((1, 2, 4))] or ["R"]
        else:
            k = rng.choice((1, 3, 8))
            btf.channels = [BonnChannel(np.resize(c.S, k), np.resize(c.U, (c.U.shape[0], k)),
                                        np.resize(c.SxV, (c.SxV.shape[0], k))) for c in btf.channels]
        if len(btf.channel_names) != len(btf.channels) and rng.random() < 0.7:
            btf.channel_names = [f"C{i}" for i in range(len(btf.channels))]
    elif op == "values":
        c = rng.choice(btf.channels)
        block = rng.choice(("U", "SxV", "S"))
        arr = getattr(c, block).astype(np.float64)
        how = rng.choice(("one", "all", "zero"))
        if how == "one":
            arr.flat[rng.randrange(arr.size)] = rng.choice(SPECIAL_FLOATS)
        elif how == "all":
            arr[:] = rng.choice(SPECIAL_FLOATS)
        else:
            arr[:] = 0.0
        with np.errstate(all="ignore"):
            setattr(c, block, arr.astype(np.float32))
    elif op == "size":
        w, h = rng.choice(((btf.height, btf.width), (1, btf.width * btf.height), (btf.width + 1, btf.height),
                           (1, 1), (65536, 1)))
        btf.width, btf.height = w, h
        if rng.random() < 0.8:  # consistent factors: the parser goes on
            btf.channels = [BonnChannel(c.S, c.U, np.resize(c.SxV, (w * h, c.SxV.shape[1])) if w * h < 2**17
                                        else c.SxV) for c in btf.channels]
    elif op == "rotations":
        n = rng.choice((0, 1, 3))
        r = np.tile(np.eye(3, dtype=np.float32), (n, 1, 1))
        if n and rng.random() < 0.5:
            r[0, 0, 0] = rng.choice(SPECIAL_FLOATS)
        btf.rotations = r
    elif op == "text":
        btf.xml = rng.choice(("", "x" * 100_000, "\udcff", "\u00e9" * 10))
        btf.measurement_setup = rng.choice(("", "a" * 200, "\u00ff"))
    buf = io.BytesIO()
    try:
        with np.errstate(all="ignore"):
            write_bonn(buf, btf, scalar_size=scalar)
    except (ValueError, TypeError, struct.error, UnicodeError, IndexError, OverflowError):
        return mutate_bytes(data, rng, pool, log)  # an edit the writer cannot express
    out = buf.getvalue()
    return mutate_bytes(out, rng, pool, log, ops=1) if rng.random() < 0.15 else out


# ----------------------------------------------------------------------------- zip mutations


@dataclass
class Member:
    name: str
    data: bytes
    compress: int = zipfile.ZIP_STORED
    attr: int = 0o644 << 16
    flags: int = 0


def _unzip(data: bytes) -> list[Member] | None:
    try:
        with warnings.catch_warnings(), zipfile.ZipFile(io.BytesIO(data)) as zf:
            warnings.simplefilter("ignore")
            return [Member(i.filename, zf.read(i), i.compress_type, i.external_attr, i.flag_bits & 0x1)
                    for i in zf.infolist()]
    except Exception:  # noqa: BLE001 - the harness's own parse of a mutated zip: any failure means "raw bytes"
        return None


def _rezip(members: Sequence[Member]) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings(), zipfile.ZipFile(buf, "w") as zf:
        warnings.simplefilter("ignore")  # duplicate names are on purpose
        for m in members:
            info = zipfile.ZipInfo(m.name, date_time=_ZIP_DATE)
            info.compress_type = m.compress
            info.external_attr = m.attr
            zf.writestr(info, m.data)
            if m.flags:
                info.flag_bits |= m.flags  # written into the central directory on close
    return buf.getvalue()


def _fix_refs(members: list[Member], only: set[str] | None = None) -> None:
    """Make manifest.json's sha256/bytes match the (mutated) member bytes, so that the
    mutation reaches the EXR decoder instead of stopping at the checksum."""
    man = next((m for m in members if m.name == MANIFEST_NAME), None)
    if man is None:
        return
    try:
        doc = json.loads(man.data)
        by_name = {m.name: m.data for m in members}
        for entry in doc["factors"]:
            for role in ("mean", "spatial", "angular"):
                ref = entry[role]
                if ref["path"] in by_name and (only is None or ref["path"] in only):
                    ref["sha256"] = hashlib.sha256(by_name[ref["path"]]).hexdigest()
                    ref["bytes"] = len(by_name[ref["path"]])
    except (ValueError, RecursionError, KeyError, TypeError, IndexError, AttributeError):
        return  # a manifest mutated out of shape: leave it as it is
    man.data = json.dumps(doc, indent=1).encode()


HOSTILE_NAMES = ("../evil.exr", "/abs.exr", "a\\b.exr", "C:/x.exr", "step000/../m.exr", "./manifest.json", "",
                 "step000/", "step000//R_mean.exr", "x" * 300 + ".exr", "\u00e9.exr", "nul\0.exr", "extra.exr",
                 "manifest.json", "MANIFEST.JSON", "step000/R_mean.exr/", ".hidden.exr", "-.exr")


HUGE_SIZES = (2**32 - 1, 2**32 - 2, 2**31, 10**9, 1 << 24, 1 << 21)


def _patch_declared_size(data: bytes, name: str, value: int, rng: random.Random, log: Log) -> bytes:
    """Declare `value` bytes for member `name` in the central directory (and its local header)."""
    buf = bytearray(data)
    cd = buf.find(b"PK\x01\x02")
    while 0 <= cd <= len(buf) - 46:
        n = struct.unpack_from("<H", buf, cd + 28)[0]
        if bytes(buf[cd + 46:cd + 46 + n]) == name.encode():
            break
        cd = buf.find(b"PK\x01\x02", cd + 4)
    if cd < 0 or cd > len(buf) - 46:
        return data
    which = rng.choice(("both", "compressed", "uncompressed"))
    log(f"zip.declare-{which}")
    fields = {"compressed": (20, 18), "uncompressed": (24, 22)}
    local = struct.unpack_from("<I", buf, cd + 42)[0]
    patch_local = local + 30 <= len(buf) and buf.startswith(b"PK\x03\x04", local) and rng.random() < 0.7
    for key, (central_off, local_off) in fields.items():
        if which in ("both", key):
            struct.pack_into("<I", buf, cd + central_off, value)
            if patch_local:
                struct.pack_into("<I", buf, local + local_off, value)
    return bytes(buf)


def _patch_manifest_bytes(members: list[Member], name: str, value: int) -> None:
    man = next((m for m in members if m.name == MANIFEST_NAME), None)
    if man is None:
        return
    try:
        doc = json.loads(man.data)
        for entry in doc["factors"]:
            for role in ("mean", "spatial", "angular"):
                if entry[role]["path"] == name:
                    entry[role]["bytes"] = value
        man.data = json.dumps(doc).encode()
    except (ValueError, RecursionError, KeyError, TypeError, IndexError):
        pass


def mutate_zip(data: bytes, rng: random.Random, pool: Sequence[bytes], exr_pool: Sequence[bytes], log: Log,
               archive: bool = True) -> bytes:
    """Structure-aware edits of a package zip: mutate the manifest JSON or a member's bytes
    (fixing the manifest's checksums so the EXR decoder is reached) and re-zip; add, drop,
    rename or recompress members; set hostile attributes; declare huge sizes; or edit the raw
    zip bytes, the central directory included. `archive` False (a folder package carried as a
    zip) leaves out the edits that only mean something to an archive."""
    members = _unzip(data)
    if not members and not archive:  # nothing to lay out as a folder: keep the input
        return data
    if not members or (archive and rng.random() < 0.12):
        log("zip.raw")
        buf = data
        cd = buf.find(b"PK\x01\x02")
        if cd > 0 and rng.random() < 0.5:  # edit the central directory and end record only
            return buf[:cd] + mutate_bytes(buf[cd:], rng, pool, log)
        return mutate_bytes(buf, rng, pool, log)
    exr = [m for m in members if m.name != MANIFEST_NAME] or members
    ops = ["manifest", "manifest", "manifest", "member", "member", "member", "member-seed", "swap", "add", "drop",
           "rename", "attr"]
    op = rng.choice(ops + ["compress", "huge-size", "order"] if archive else ops)
    log(f"zip.{op}")
    huge = None
    if op == "manifest":
        man = next((m for m in members if m.name == MANIFEST_NAME), None)
        if man is not None:
            man.data = mutate_json(man.data, rng, pool, log)
    elif op == "member":
        m = rng.choice(exr)
        mutator = mutate_exr if rng.random() < 0.6 else mutate_bytes
        m.data = mutator(m.data, rng, exr_pool, log)
        if rng.random() < 0.9:
            _fix_refs(members, {m.name})
    elif op == "member-seed":
        m = rng.choice(exr)
        m.data = rng.choice(exr_pool)
        _fix_refs(members, {m.name})
    elif op == "swap":
        a, b = rng.choice(exr), rng.choice(exr)
        a.data, b.data = b.data, a.data
        if rng.random() < 0.8:
            _fix_refs(members)
    elif op == "add":
        name = rng.choice(HOSTILE_NAMES + ("step000/R_mean.exr",))
        members.insert(rng.randrange(len(members) + 1), Member(name, rng.choice(exr_pool)))
    elif op == "drop":
        members.remove(rng.choice(members))
    elif op == "rename":
        rng.choice(members).name = rng.choice(HOSTILE_NAMES)
    elif op == "compress":
        m = rng.choice(members)
        m.compress = rng.choice((zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA))
    elif op == "attr":
        m = rng.choice(members)
        which = rng.choice(("symlink", "dir", "fifo") + (("encrypted",) if archive else ()))
        if which == "symlink":
            m.attr = (stat.S_IFLNK | 0o777) << 16
        elif which == "dir":
            m.attr = (stat.S_IFDIR | 0o755) << 16 | 0x10
        elif which == "fifo":
            m.attr = (stat.S_IFIFO | 0o644) << 16
        else:
            m.flags = 0x1
    elif op == "huge-size":
        m = rng.choice(exr)
        huge = (m.name, rng.choice(HUGE_SIZES + (len(m.data) + 1, len(m.data) * 1000)))
        if rng.random() < 0.7:  # the manifest agrees with the lie: only the archive can tell
            _patch_manifest_bytes(members, *huge)
    elif op == "order":
        rng.shuffle(members)
    out = _rezip(members)
    if huge is not None:
        out = _patch_declared_size(out, *huge, rng, log)
    return mutate_bytes(out, rng, pool, log, ops=1) if archive and rng.random() < 0.05 else out


# ----------------------------------------------------------------------------- mutate(target)


def mutate(target: str, data: bytes, rng: random.Random, pool: Sequence[bytes], log: Log | None = None) -> bytes:
    """One mutated input for `target`, derived from `data` (pool: other inputs to splice with)."""
    log = log if log is not None else Log()
    if target == "manifest":
        return mutate_json(data, rng, pool, log) if rng.random() < 0.8 else mutate_bytes(data, rng, pool, log)
    if target in ("zip", "folder"):
        return mutate_zip(data, rng, pool, seeds()["exr"], log, archive=target == "zip")
    if target == "exr":
        return mutate_exr(data, rng, pool, log) if rng.random() < 0.45 else mutate_bytes(data, rng, pool, log)
    if target == "bonn":
        return mutate_bonn(data, rng, pool, log) if rng.random() < 0.5 else mutate_bytes(data, rng, pool, log)
    raise ValueError(f"unknown target {target!r}")


# ----------------------------------------------------------------------------- checks


class BadMessage(AssertionError):
    """A TvbtfError whose message breaks the rules (one line, names the file, bounded length)."""


class _MemorySource(PackageSource):
    """Just manifest.json, in memory: read_manifest parses it and then finds the files missing."""

    def __init__(self, data: bytes):
        self.path = "fuzz-pkg"
        self._data = data

    def names(self) -> set[str]:
        return {MANIFEST_NAME}

    def size(self, name: str) -> int:
        return len(self._data)

    def open(self, name: str):
        return io.BytesIO(self._data)


@functools.lru_cache(maxsize=None)
def _scratch() -> Path:
    # in memory where there is a tmpfs: the folder target makes and removes a folder per input
    shm = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    path = Path(tempfile.mkdtemp(prefix="tvbtf-fuzz-", dir=shm))
    atexit.register(shutil.rmtree, path, True)
    return path


def _expect_message(e: TvbtfError, prefix: str) -> str:
    text = str(e)
    if "\n" in text or "\r" in text:
        raise BadMessage(f"message spans lines: {text[:300]!r}") from e
    if not e.problem.strip():
        raise BadMessage(f"message has no problem: {text[:300]!r}") from e
    if not e.source.startswith(prefix):
        raise BadMessage(f"message does not name the input {prefix!r}: {text[:300]!r}") from e
    if len(text) > MAX_MESSAGE_CHARS:
        raise BadMessage(f"message is {len(text)} characters: {text[:300]!r}...") from e
    return "refused: " + text.replace(prefix, "<input>", 1)


def check_manifest(data: bytes) -> str:
    try:
        read_manifest(_MemorySource(data), verify=True)
    except TvbtfError as e:
        return _expect_message(e, "fuzz-pkg/")
    return "ok"


def _load_everything(path: Path) -> None:
    with open_package(path) as pkg:
        m = pkg.manifest
        for step in range(len(m.steps)):
            for channel in m.channels:
                f = pkg.factors(step, channel)
                assert f.spatial.shape == (m.height, m.width, f.components), f.spatial.shape


def check_zip(data: bytes) -> str:
    path = _scratch() / "fuzz.tvbtf"
    path.write_bytes(data)
    try:
        _load_everything(path)
    except TvbtfError as e:
        return _expect_message(e, str(path))
    return "ok"


def _unpack_folder(data: bytes, folder: Path) -> bool:
    """Lay a zip's members out as files (symlink entries as links); False when the harness
    cannot (not a zip, or a name that cannot be a file inside the folder)."""
    members = _unzip(data)
    if members is None:
        return False
    for m in members:
        name = m.name
        if not name or "\0" in name or os.path.isabs(name) or len(name) > 200:
            return False
        target = os.path.normpath(folder / name)
        if not target.startswith(str(folder) + os.sep):
            return False
        try:
            kind = (m.attr >> 16) & 0o170000
            if name.endswith("/") or kind == stat.S_IFDIR:
                os.makedirs(target, exist_ok=True)
                continue
            os.makedirs(os.path.dirname(target), exist_ok=True)
            if kind == stat.S_IFLNK:
                os.symlink(MANIFEST_NAME if os.path.dirname(target) == str(folder) else "../" + MANIFEST_NAME, target)
            elif kind == stat.S_IFIFO:
                os.mkfifo(target)
            else:
                # O_EXCL: a repeated name would write through the link or block on the FIFO made for it
                fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                with os.fdopen(fd, "wb") as f:
                    f.write(m.data)
        except OSError:  # a repeated name, or a file where a folder must go: no folder has that layout
            return False
    return True


def check_folder(data: bytes) -> str:
    folder = _scratch() / "pkg"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir()
    if not _unpack_folder(data, folder):
        return "skipped"
    try:
        _load_everything(folder)
    except TvbtfError as e:
        return _expect_message(e, str(folder))
    return "ok"


def check_exr(data: bytes) -> str:
    try:
        images.read_rgba(data, "fuzz.exr")
    except TvbtfError as e:
        return _expect_message(e, "fuzz.exr")
    # the package reader's call, with the size a manifest expects
    try:
        images.read_rgba(data, "fuzz.exr", (4, 4))
    except TvbtfError as e:
        return _expect_message(e, "fuzz.exr")
    return "ok"


def check_bonn(data: bytes) -> str:
    path = _scratch() / "fuzz.btf"
    path.write_bytes(data)
    try:
        btf = read_bonn(path)
        try:
            content = bonn_to_content(btf, str(path), "fuzz")
        except TvbtfError as e:
            if "--ignore-rotations" not in e.problem:
                raise
            content = bonn_to_content(btf, str(path), "fuzz", ignore_rotations=True)
    except TvbtfError as e:
        return _expect_message(e, str(path))
    # what the import hands the package writer, which refuses NaN/Inf and wrong shapes with ValueError
    for f in content.factors[0]:
        for role in ("mean", "spatial", "angular", "singular_values"):
            assert np.isfinite(getattr(f, role)).all(), f"the import made a non-finite {role}"
        assert f.spatial.shape == (btf.height, btf.width, f.components), f.spatial.shape
    return "ok"


CHECKS: dict[str, Callable[[bytes], str]] = {
    "manifest": check_manifest, "zip": check_zip, "folder": check_folder, "exr": check_exr, "bonn": check_bonn,
}


# ----------------------------------------------------------------------------- guards


class Hang(BaseException):
    """Raised by the alarm in a reader that ran past the time limit; a BaseException so that no
    `except Exception` in a reader or library swallows it."""


class Overallocation(BaseException):
    """An EXR decode was started for headers claiming more pixel memory than the budget."""


def _alarm(signum, frame):
    raise Hang()


def _statm() -> tuple[int, int]:
    """(virtual size, resident size) of this process in bytes."""
    with open("/proc/self/statm") as f:
        size, resident = f.read().split()[:2]
    page = os.sysconf("SC_PAGE_SIZE")
    return int(size) * page, int(resident) * page


def _peak_rss() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class _GuardedOpenEXR:
    """Stands in for the OpenEXR module inside tvbtf.common.images: before a full decode it adds up
    the pixel bytes the headers claim. OpenEXR's binding turns a failed allocation into a
    printed warning, so without this an over-allocation would go unseen."""

    def __init__(self, real, budget: int):
        self._real = real
        self.budget = budget

    def __getattr__(self, name):
        return getattr(self._real, name)

    def File(self, *args, **kwargs):  # noqa: N802 - mirrors OpenEXR.File
        stream = args[0] if args else None
        if not kwargs.get("header_only") and isinstance(stream, io.BytesIO):
            claimed = claimed_pixel_bytes(stream.getvalue())
            if claimed > self.budget:
                raise Overallocation(f"a full decode was started for headers claiming {claimed / 2**20:.0f} MiB "
                                     f"of pixels (file of {len(stream.getvalue())} bytes)")
        return self._real.File(*args, **kwargs)


def claimed_pixel_bytes(data: bytes) -> int:
    """Bytes of pixels an EXR's headers (every part) claim; 0 when the header does not read."""
    try:
        head = OpenEXR.File(io.BytesIO(data), header_only=True)
        total = 0
        for part in head.parts:
            lo, hi = part.header["dataWindow"]
            w, h = int(hi[0]) - int(lo[0]) + 1, int(hi[1]) - int(lo[1]) + 1
            chans = part.header["channels"]
            total += max(w, 0) * max(h, 0) * 4 * max(len(chans), 1)
        return total
    except Exception:  # noqa: BLE001 - unreadable headers claim nothing; the reader will refuse them
        return 0


@dataclass
class Finding:
    target: str
    kind: str  # crash, hang, allocation, message
    error: str
    where: str
    trace: str
    seconds: float
    data: bytes = field(repr=False, default=b"")

    @property
    def signature(self) -> str:
        return f"{self.target}:{self.kind}:{self.error.split(':', 1)[0]}:{self.where}"

    def report(self) -> str:
        return (f"{self.kind} in target {self.target} after {self.seconds:.2f} s: {self.error}\n  at {self.where}\n"
                f"{self.trace}")


def _where(tb) -> str:
    frames = traceback.extract_tb(tb)
    ours = [f for f in frames if "/tvbtf/" in f.filename] or frames
    if not ours:
        return "?"
    f = ours[-1]
    name = os.path.relpath(f.filename, ROOT) if f.filename.startswith(str(ROOT)) else f.filename
    return f"{name}:{f.lineno} {f.name}"


class Guard:
    """Runs checks under the time limit (SIGALRM), an address-space limit (RLIMIT_AS, so a
    runaway allocation fails instead of exhausting the machine) and RSS accounting."""

    def __init__(self, time_limit: float = TIME_LIMIT_S, memory_mb: int = MEMORY_LIMIT_MB, address_space: bool = True):
        self.time_limit = time_limit
        self.budget = memory_mb * 2**20
        self.address_space = address_space
        self.baseline_rss = _statm()[1]
        self.max_rss_growth = 0
        self.max_seconds = 0.0
        self._exr = _GuardedOpenEXR(images.OpenEXR if not isinstance(images.OpenEXR, _GuardedOpenEXR)
                                    else images.OpenEXR._real, self.budget)

    def run(self, target: str, data: bytes, check: Callable[[bytes], str] | None = None) -> tuple[str, Finding | None]:
        """(outcome, finding or None): outcome is "ok", "skipped" or "refused: <problem>", or the
        finding's kind. `check` replaces the target's own (to test the guard)."""
        check = check or CHECKS[target]
        old_handler = signal.signal(signal.SIGALRM, _alarm)
        old_limit = resource.getrlimit(resource.RLIMIT_AS)
        saved_exr, images.OpenEXR = images.OpenEXR, self._exr
        peak_before = _peak_rss()
        if self.address_space:
            limit = _statm()[0] + 2 * self.budget
            if old_limit[1] == resource.RLIM_INFINITY or limit < old_limit[1]:
                resource.setrlimit(resource.RLIMIT_AS, (limit, old_limit[1]))
        outcome, finding = "crash", None
        t0 = time.perf_counter()
        try:
            signal.setitimer(signal.ITIMER_REAL, self.time_limit)
            try:
                outcome = check(data)
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
        except KeyboardInterrupt:
            raise
        except BaseException as e:  # noqa: BLE001 - everything but TvbtfError is a finding
            kind = ("hang" if isinstance(e, Hang) else "allocation" if isinstance(e, (MemoryError, Overallocation))
                    else "message" if isinstance(e, BadMessage) else "crash")
            error = f"{type(e).__name__}: {e}".strip().splitlines()[0][:500] if str(e) else type(e).__name__
            if isinstance(e, Hang):
                error = f"Hang: still running after {self.time_limit:g} s"
            # a bad message is located where the TvbtfError was raised, not in the harness
            origin = e.__cause__ if isinstance(e, BadMessage) and e.__cause__ is not None else e
            finding = Finding(target, kind, error, _where(origin.__traceback__),
                              "".join(traceback.format_exception(e)[-12:]), 0.0, data)
            outcome = kind
        finally:
            resource.setrlimit(resource.RLIMIT_AS, old_limit)
            images.OpenEXR = saved_exr
            signal.signal(signal.SIGALRM, old_handler)
        seconds = time.perf_counter() - t0
        self.max_seconds = max(self.max_seconds, seconds)
        rss = _statm()[1]
        growth = max(rss, _peak_rss()) - self.baseline_rss
        self.max_rss_growth = max(self.max_rss_growth, rss - self.baseline_rss)
        if finding is None and _peak_rss() > peak_before and _peak_rss() - self.baseline_rss > self.budget:
            finding = Finding(target, "allocation", f"resident memory grew {growth / 2**20:.0f} MiB (limit "
                              f"{self.budget / 2**20:.0f} MiB)", "?", "", seconds, data)
        if finding is not None:
            finding.seconds = seconds
        return outcome, finding


def outcome_key(outcome: str) -> str:
    """An outcome with numbers and quoted values blanked: one key per distinct reader path."""
    return re.sub(r"'[^']*'|\"[^\"]*\"|-?\d+(\.\d+)?(e[-+]?\d+)?", "#", outcome)[:200]
