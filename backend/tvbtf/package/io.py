"""Reading and writing TV-BTF packages (folder or `.tvbtf` zip) with their factor arrays.

The manifest rules live in tvbtf.format.schema, container safety in tvbtf.format.container;
this module adds the EXR payloads (OpenEXR) and atomic writing.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .. import __version__
from ..common.atomic import atomic_dir, atomic_file, check_destination, os_error
from ..common.images import read_rgba, write_rgba
from ..format.container import PACKAGE_SUFFIX, PackageSource, open_source, read_manifest
from ..format.errors import PackageError, TvbtfError
from ..format.schema import (
    ANALYTIC_MODEL, ANALYTIC_MODELS, MANIFEST_NAME, ROLES, AnalyticEntry, DirectionSet, FactorEntry, FileRef,
    Manifest, TimeStep, WarpEntry, analytic_map_problem, component_stack_shape, manifest_to_dict, pack_components,
    packed_image_size, padded_analytic, parse_manifest, unpack_components, warp_map_problem,
)

# Zip members keep a fixed timestamp so that the same content gives the same bytes.
_ZIP_EPOCH = (2020, 1, 1, 0, 0, 0)


@dataclass
class ChannelFactors:
    """PCA factors of one (time step, colour channel).

    mean (V, L) float32, singular_values (c,) float64 non-increasing,
    spatial (H, W, c) float32 eigen-textures (row 0 = top), angular (V, L, c) float32;
    value[y, x, v, l] = mean[v, l] + sum_k spatial[y, x, k] * singular_values[k] * angular[v, l, k].
    """

    mean: np.ndarray
    singular_values: np.ndarray
    spatial: np.ndarray
    angular: np.ndarray

    @property
    def components(self) -> int:
        return len(self.singular_values)

    def reconstruct(self) -> np.ndarray:
        """(H, W, V, L) float32: the full BTF of this step and channel (small packages only)."""
        h, w, c = self.spatial.shape
        v, l, _ = self.angular.shape
        scaled = self.spatial.reshape(h * w, c).astype(np.float64) * self.singular_values
        full = scaled @ self.angular.reshape(v * l, c).T.astype(np.float64) + self.mean.reshape(1, v * l)
        return full.reshape(h, w, v, l).astype(np.float32)


@dataclass
class PackageContent:
    """Everything a package holds, in memory (the writer's input)."""

    material_name: str
    size_mm: tuple[float, float]
    views: DirectionSet
    lights: DirectionSet
    time_unit: str
    steps: Sequence[TimeStep]
    factors: Sequence[Sequence[ChannelFactors]]  # [step][channel]
    channels: Sequence[str] = ("R", "G", "B")
    material_description: str = ""
    # per interval between steps, (H, W, 3) onset, width, changed (tvbtf.compression.warp); None: linear only
    time_warp: Sequence[np.ndarray] | None = None
    # flat columns clipped at every exposure for part of the sample (kept with the time warp)
    unmeasured_columns: Sequence[int] = ()
    # per step, (H, W, 12) Principled inputs (schema.ANALYTIC_CHANNELS, tvbtf.shading.layer); the
    # factors then hold the residual (format version 4). None: no analytic layer
    analytic: Sequence[np.ndarray] | None = None
    # which model the maps are inputs of (schema.ANALYTIC_MODELS; tvbtf.shading.principled.MODELS)
    analytic_model: str = ANALYTIC_MODEL


def _file_name(step: int, channel: str, role: str) -> str:
    return f"step{step:03d}/{channel}_{role}.exr"


def write_package(dest: str | os.PathLike, content: PackageContent, overwrite: bool = False,
                  half: bool = False) -> Path:
    """Write `content` as a folder, or as a zip when `dest` ends in `.tvbtf`; atomically.

    The manifest is built and validated by the same parser readers use before anything is
    renamed into place, so a package that is written can always be read back.
    """
    dest = Path(dest)
    _materialize(dest, overwrite, lambda folder: _write_files(folder, content, dest, half))
    return dest


def _materialize(dest: Path, overwrite: bool, fill) -> None:
    """Run fill(folder) on an empty staging folder, then make it `dest` atomically:
    renamed into place for a folder package, zipped for a `.tvbtf`."""
    if dest.suffix != PACKAGE_SUFFIX:
        with atomic_dir(dest, overwrite=overwrite) as tmp:
            fill(tmp)
        return
    check_destination(dest, overwrite)
    try:
        with tempfile.TemporaryDirectory(prefix=f".{dest.name}.", suffix=".staging", dir=dest.parent) as tmp:
            fill(Path(tmp))
            _zip_folder(Path(tmp), dest, overwrite)
    except OSError as e:
        raise os_error(dest, e) from None


def _write_files(folder: Path, content: PackageContent, dest: Path, half: bool) -> None:
    """The EXR files and manifest.json of `content`, written into an empty `folder`."""
    height, width, _ = content.factors[0][0].spatial.shape
    if len(content.factors) != len(content.steps):
        raise ValueError(f"{len(content.factors)} steps of factors for {len(content.steps)} time steps")
    entries = []
    for s, per_channel in enumerate(content.factors):
        if len(per_channel) != len(content.channels):
            raise ValueError(f"step {s}: {len(per_channel)} channel factors for {len(content.channels)} channels")
        for channel, f in zip(content.channels, per_channel):
            _check_factor_shapes(f, (height, width), len(content.views), len(content.lights), s, channel)
            refs = {}
            arrays = {"mean": f.mean[:, :, None], "spatial": f.spatial, "angular": f.angular}
            for role in ROLES:
                refs[role] = _write_member(folder, _file_name(s, channel, role),
                                           pack_components(np.asarray(arrays[role], dtype=np.float32)), half)
            entries.append(FactorEntry(s, channel, f.components, tuple(float(x) for x in f.singular_values),
                                       refs["mean"], refs["spatial"], refs["angular"]))
    warps = []
    if content.time_warp is not None:
        if len(content.time_warp) != len(content.steps) - 1:
            raise ValueError(f"{len(content.time_warp)} time-warp maps for {len(content.steps) - 1} intervals")
        for i, maps in enumerate(content.time_warp):
            maps = np.asarray(maps, dtype=np.float32)
            problem = warp_map_problem(maps, (height, width))
            if problem:
                raise ValueError(f"time-warp map {i} {problem}")
            image = np.concatenate([maps, np.ones((height, width, 1), np.float32)], -1)
            warps.append(WarpEntry(i, _write_member(folder, f"warp/interval{i:03d}.exr", image)))  # float: onsets
    layers = []
    if content.analytic is not None:
        if len(content.analytic) != len(content.steps):
            raise ValueError(f"{len(content.analytic)} analytic maps for {len(content.steps)} time steps")
        if tuple(content.channels) != ("R", "G", "B"):
            raise ValueError(f"an analytic layer needs the channels R, G, B, not {list(content.channels)}")
        if content.analytic_model not in ANALYTIC_MODELS:
            raise ValueError(f"unknown analytic model {content.analytic_model!r} (one of {', '.join(ANALYTIC_MODELS)})")
        for s, maps in enumerate(content.analytic):
            maps = padded_analytic(np.asarray(maps, dtype=np.float32))
            problem = analytic_map_problem(maps, (height, width))
            if problem:
                raise ValueError(f"analytic map of step {s} {problem}")
            # float: the inputs at full precision
            layers.append(AnalyticEntry(s, _write_member(folder, f"step{s:03d}/analytic.exr", pack_components(maps))))
    manifest = Manifest(
        material_name=content.material_name, material_description=content.material_description,
        size_mm=tuple(float(x) for x in content.size_mm), resolution=(width, height),
        views=content.views, lights=content.lights, time_unit=content.time_unit,
        steps=tuple(content.steps), channels=tuple(content.channels), factors=tuple(entries),
        generator=f"tvbtf {__version__}", time_warp=tuple(warps),
        unmeasured_columns=tuple(sorted({int(c) for c in content.unmeasured_columns})) if warps else (),
        analytic=tuple(layers), analytic_model=content.analytic_model,
    )
    text = json.dumps(manifest_to_dict(manifest), indent=1, allow_nan=False) + "\n"
    parse_manifest(json.loads(text), f"{dest}/{MANIFEST_NAME}")  # refuse to write what we could not read
    (folder / MANIFEST_NAME).write_text(text, encoding="utf-8")


def _write_member(folder: Path, rel: str, image: np.ndarray, half: bool = False) -> FileRef:
    """Write one RGBA EXR member of the package at `rel` and return its manifest reference."""
    path = folder / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    write_rgba(path, image, half=half)
    return FileRef(rel, _sha256_file(path), path.stat().st_size)


def _check_factor_shapes(f: ChannelFactors, hw, views: int, lights: int, step: int, channel: str) -> None:
    c = len(f.singular_values)
    want = {"mean": (views, lights), "spatial": (*hw, c), "angular": (views, lights, c)}
    for role, shape in want.items():
        got = getattr(f, role).shape
        if got != shape:
            raise ValueError(f"step {step} channel {channel}: {role} has shape {got}, expected {shape}")
    for role in ("mean", "spatial", "angular", "singular_values"):
        if not np.isfinite(getattr(f, role)).all():
            raise ValueError(f"step {step} channel {channel}: {role} has NaN or Inf")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _zip_folder(folder: Path, dest: Path, overwrite: bool) -> None:
    """Zip a package folder: manifest first, members stored (EXR is compressed already)."""
    names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    names.remove(MANIFEST_NAME)
    with atomic_file(dest, overwrite=overwrite) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name in [MANIFEST_NAME, *names]:
                info = zipfile.ZipInfo(name, date_time=_ZIP_EPOCH)
                info.external_attr = 0o644 << 16
                with open(folder / name, "rb") as src, zf.open(info, "w", force_zip64=True) as out:
                    for block in iter(lambda: src.read(1 << 20), b""):
                        out.write(block)


class Package:
    """An opened, validated package. Factor arrays load on demand (`factors(step, channel)`)."""

    def __init__(self, source: PackageSource, manifest: Manifest):
        self.source = source
        self.manifest = manifest
        self._cache: dict[tuple[int, str], ChannelFactors] = {}

    @property
    def path(self) -> str:
        return self.source.path

    def factors(self, step: int, channel: str | int) -> ChannelFactors:
        entry = self.manifest.factor(step, channel)
        key = (step, entry.channel)
        if key not in self._cache:
            self._cache[key] = self._load(entry)
        return self._cache[key]

    def _load(self, entry: FactorEntry) -> ChannelFactors:
        m = self.manifest
        arrays = {}
        for role in ROLES:
            rows, cols, comps = component_stack_shape(role, m, entry.components)
            image, where = self._checked_image(getattr(entry, role), packed_image_size(rows, cols, comps))
            stack = unpack_components(image, rows, comps)
            if not np.isfinite(stack).all():
                bad = np.argwhere(~np.isfinite(stack))[0]
                raise PackageError(where, f"holds a non-finite value (NaN or Inf) at row {bad[0]}, column {bad[1]}, "
                                          f"component {bad[2]}")
            arrays[role] = stack
        return ChannelFactors(
            mean=arrays["mean"][:, :, 0], singular_values=np.array(entry.singular_values, dtype=np.float64),
            spatial=arrays["spatial"], angular=arrays["angular"],
        )

    def check_all(self) -> None:
        """Load every factor and time-warp map once (shapes, finite values), without keeping them."""
        for entry in self.manifest.factors:
            self._load(entry)
        for w in self.manifest.time_warp:
            self._load_warp(w.interval)
        for a in self.manifest.analytic:
            self._load_analytic(a.step)

    @property
    def has_analytic(self) -> bool:
        return bool(self.manifest.analytic)

    @property
    def analytic_model(self) -> str:
        """The model the analytic maps are inputs of (schema.ANALYTIC_MODELS)."""
        return self.manifest.analytic_model

    def analytic(self, step: int) -> np.ndarray:
        """(H, W, 12) float64 Principled inputs of step `step` (schema.ANALYTIC_CHANNELS, format
        version 4; a package written before the normal map has the surface's normal);
        PackageError if the package has no analytic layer."""
        key = (step, "analytic")
        if key not in self._cache:
            self._cache[key] = self._load_analytic(step)
        return self._cache[key]

    def _load_analytic(self, step: int) -> np.ndarray:
        m = self.manifest
        if not m.analytic:
            raise PackageError(self.path, "has no analytic layer (format version 3 or older, or written without one)")
        ref = m.analytic[step].file
        channels = len(m.analytic_channels)
        image, where = self._checked_image(ref, packed_image_size(m.height, m.width, channels))
        maps = padded_analytic(unpack_components(image, m.height, channels).astype(np.float64))
        problem = analytic_map_problem(maps, (m.height, m.width))
        if problem:
            raise PackageError(where, problem)
        return maps

    def _checked_image(self, ref: FileRef, shape) -> tuple[np.ndarray, str]:
        """The RGBA pixels of a member whose checksum matches the manifest, checked to be `shape`
        (H, W) before decoding, and the name to report it by."""
        where = self.source.display(ref.path)
        data = self.source.read_bytes(ref.path, ref.bytes)
        if hashlib.sha256(data).hexdigest() != ref.sha256:
            raise PackageError(where, "SHA-256 does not match manifest.json (file corrupt or altered)")
        try:
            return read_rgba(data, where, shape), where
        except TvbtfError as e:
            raise PackageError(e.source, e.problem) from None

    @property
    def has_time_warp(self) -> bool:
        return bool(self.manifest.time_warp)

    def time_warp(self, interval: int) -> np.ndarray:
        """(H, W, 3) float64 onset, width, changed of the interval between steps `interval` and
        `interval + 1` (format version 2); PackageError if the package has none."""
        key = (interval, "time_warp")
        if key not in self._cache:
            self._cache[key] = self._load_warp(interval)
        return self._cache[key]

    def _load_warp(self, interval: int) -> np.ndarray:
        m = self.manifest
        if not m.time_warp:
            raise PackageError(self.path, "has no time-warp maps (format version 1, or written without them)")
        image, where = self._checked_image(m.time_warp[interval].file, (m.height, m.width))
        maps = image[:, :, :3].astype(np.float64)
        problem = warp_map_problem(maps, (m.height, m.width))
        if problem:
            raise PackageError(where, problem)
        return maps

    def bytes_on_disk(self) -> int:
        if os.path.isdir(self.path):
            return sum(self.source.size(n) for n in self.source.names())
        return os.path.getsize(self.path)

    def compression_ratio_hdr(self) -> float:
        return self.manifest.hdr_bytes() / self.bytes_on_disk()

    def close(self) -> None:
        self.source.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_package(path: str | os.PathLike, verify: bool = True) -> Package:
    """Open and validate a package folder or `.tvbtf` zip (see docs/format.md)."""
    source = open_source(path)
    try:
        return Package(source, read_manifest(source, verify=verify))
    except BaseException:
        source.close()
        raise


def copy_package(src: str | os.PathLike, dest: str | os.PathLike, overwrite: bool = False) -> Path:
    """Copy a package between folder and `.tvbtf` zip forms, byte for byte, after full validation."""
    dest = Path(dest)
    with open_package(src) as pkg:
        pkg.check_all()

        def fill(folder: Path) -> None:
            for name in sorted(pkg.source.names()):
                target = folder / name
                target.parent.mkdir(parents=True, exist_ok=True)
                with pkg.source.open(name) as fin, open(target, "wb") as fout:
                    for block in iter(lambda: fin.read(1 << 20), b""):
                        fout.write(block)

        _materialize(dest, overwrite, fill)
    return dest
