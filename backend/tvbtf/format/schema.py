"""The TV-BTF manifest (manifest.json): its fields, and the validation every reader applies.

Pure standard library + numpy, shared verbatim with the Blender extension.
docs/format.md is the prose version of this module; keep the two in step.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import PackageError

FORMAT_NAME = "tvbtf"
FORMAT_VERSION = 4  # the newest this reader understands; writers use the oldest that holds the content
# Version 2 adds the optional `time_warp` (per-texel onsets between steps); a package without
# one is still written as version 1, which every reader since the first understands. Version 3
# adds `time_warp.unmeasured_columns` (columns clipped at every exposure for part of the sample,
# left out of warp estimation); a package without any is still written as version 2. Version 4
# adds the optional `analytic` layer (a Principled BSDF per texel and step; the factors then
# hold the residual); a package without one is still written as version 3 or older.
TIME_WARP_MODEL = "per-texel-ramp"
TIME_WARP_DEFINITION = (
    "between steps i and i+1, at fraction tau = (age - age_i) / (age_i+1 - age_i): "
    "d = width / (1 + changed * (sharpness - 1)), lo = max(0, onset - d/2), hi = min(1, onset + d/2), "
    "w = clip((tau - lo) / (hi - lo), 0, 1) per texel, "
    "value = (1 - w) * value_i + w * value_i+1; onset, width, changed = R, G, B of the interval's "
    "image (bilinear at uv, like the spatial factors); linear interpolation is w = tau")
MANIFEST_NAME = "manifest.json"

COLOR_SPACE = "linear-rec709"
VALUE_QUANTITY = "reflectance-factor"
VALUE_DEFINITION = (
    "radiance of the sample toward the camera divided by the radiance of a white Lambertian "
    "reference facing the light at the same distance; the cosine of the light's polar angle is "
    "included, so a Lambertian sample of albedo rho reads rho * cos(theta_light)"
)
FRAME_DEFINITION = (
    "tangent frame of the sample: x = direction of increasing u (texel column), "
    "y = direction of increasing v (up in the image, toward texel row 0), z = surface normal; "
    "directions point away from the surface, azimuth phi measured from x toward y"
)
MODEL_TYPE = "pca"
MODEL_DEFINITION = (
    "value(x, y, view v, light l) = mean[v, l] + sum_k spatial[y, x, k] * sigma[k] * angular[v, l, k], "
    "per time step and colour channel"
)
PACKING = "rgba-stack"
ROLES = ("mean", "spatial", "angular")

# Bounds that keep a hostile manifest from asking for absurd allocations.
MAX_RESOLUTION = 16384
MAX_TEXELS = 8192 * 8192
MAX_DIRECTIONS = 4096
MAX_COMPONENTS = 1024
MAX_STEPS = 4096
MAX_CHANNELS = 4
MAX_TEXT = 4096
MAX_FILE_BYTES = 64 * 2**30
MAX_PATH_CHARS = 256
UNIT_TOLERANCE = 1e-6

_PATH_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*(/[A-Za-z0-9_][A-Za-z0-9_.-]*)*$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_CHANNEL_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,15}$")


@dataclass(frozen=True)
class FileRef:
    """One EXR file of the package: relative POSIX path, SHA-256 of its bytes, size in bytes."""

    path: str
    sha256: str
    bytes: int


@dataclass(frozen=True, eq=False)
class DirectionSet:
    """Unit vectors (n, 3) in the tangent frame and their spherical triangulation (m, 3).

    The triangles are a consistently oriented (counter-clockwise seen from outside)
    triangulation of a spherical cap: the decoder interpolates barycentrically over them.
    """

    name: str
    vectors: np.ndarray
    triangles: np.ndarray

    def __len__(self) -> int:
        return len(self.vectors)

    def angles_deg(self) -> np.ndarray:
        """(n, 2) float64: polar angle theta and azimuth phi in [0, 360), degrees."""
        v = self.vectors
        theta = np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0)))
        phi = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360.0
        phi[np.hypot(v[:, 0], v[:, 1]) < 1e-12] = 0.0
        return np.stack([theta, phi], axis=1)


@dataclass(frozen=True)
class TimeStep:
    age: float
    label: str


@dataclass(frozen=True)
class FactorEntry:
    """The PCA factors of one (time step, colour channel)."""

    step: int
    channel: str
    components: int
    singular_values: tuple[float, ...]
    mean: FileRef
    spatial: FileRef
    angular: FileRef

    def files(self) -> tuple[FileRef, FileRef, FileRef]:
        return (self.mean, self.spatial, self.angular)


@dataclass(frozen=True)
class WarpEntry:
    """The time-warp image of the interval between steps `interval` and `interval + 1`."""

    interval: int
    file: FileRef


@dataclass(frozen=True)
class AnalyticEntry:
    """The analytic layer's map of one time step: ANALYTIC_CHANNELS packed as RGBA blocks."""

    step: int
    file: FileRef


ANALYTIC_MODEL = "principled-ggx-reflection-1"
ANALYTIC_DEFINITION = (
    "Blender's Principled BSDF per texel (distribution GGX, reflection only: no transmission, subsurface, "
    "sheen, emission or thin film; Diffuse Roughness 0; IOR 1.5, Coat IOR 1.5, Specular Tint and Coat Tint "
    "white; Normal the map's normal (normal_x, normal_y), Coat Normal the surface's; tangent the frame's x "
    "axis, turned by Anisotropic Rotation about the Normal), its inputs "
    "read bilinearly at uv from the step's map; value = pi * f * cos(theta_light) of that BSDF + the "
    "factors' value (the residual), interpolated between steps with the same weights")
# the second model: a coat with Schlick's Fresnel beside the BSDF (car paint's coat, which
# Principled's own coat, with the exact dielectric Fresnel, cannot match; docs/principled.md)
SCHLICK_COAT_MODEL = "principled-ggx-reflection-schlick-coat-1"
SCHLICK_COAT_F0 = 0.04  # the coat's Fresnel at normal incidence (car paint's, a dielectric of IOR 1.5)
SCHLICK_COAT_DEFINITION = (
    "As principled-ggx-reflection-1 with that BSDF's Coat Weight 0, times 1 - w F(cos theta_view), plus w times "
    "a GGX lobe (height-correlated Smith, no energy compensation) of roughness Coat Roughness and Fresnel "
    "F(cos theta_h); F(c) = 0.04 + 0.96 (1 - c)^5 (Schlick's), w = Coat Weight")
ANALYTIC_MODELS = {ANALYTIC_MODEL: ANALYTIC_DEFINITION, SCHLICK_COAT_MODEL: SCHLICK_COAT_DEFINITION}
# the map's channels in order (pack_components blocks of 4: Base Color and Metallic, Roughness to
# Anisotropic Rotation, the coat's two and the normal map's). The normal map's channels hold the
# Normal input's x and y in the surface's frame (x the tangent) as 0.5 + 0.5 n, its z the rest
# of a unit vector (normal_from_channels); 0.5, 0.5 is the surface's own normal.
ANALYTIC_CHANNELS = ("base_color_r", "base_color_g", "base_color_b", "metallic", "roughness", "specular_ior_level",
                     "anisotropic", "anisotropic_rotation", "coat_weight", "coat_roughness", "normal_x", "normal_y")
# what format version 4 packages wrote before the normal map (read with the surface's normal)
ANALYTIC_CHANNELS_FLAT = ANALYTIC_CHANNELS[:10]
FLAT_NORMAL_CHANNEL = 0.5


def normal_from_channels(x, y) -> np.ndarray:
    """(..., 3) unit Normal inputs of the map's normal_x, normal_y (...,): (2 x - 1, 2 y - 1, the
    rest), scaled onto the unit circle if x and y reach past it."""
    nx, ny = 2.0 * np.asarray(x, np.float64) - 1.0, 2.0 * np.asarray(y, np.float64) - 1.0
    r2 = nx * nx + ny * ny
    scale = np.where(r2 > 1.0, 1.0 / np.sqrt(np.maximum(r2, 1e-300)), 1.0)
    nx, ny = nx * scale, ny * scale
    return np.stack([nx, ny, np.sqrt(np.maximum(1.0 - nx * nx - ny * ny, 0.0))], -1)


def channels_from_normal(normal) -> np.ndarray:
    """(..., 2) the map's normal_x, normal_y of unit Normal inputs (..., 3): normal_from_channels'
    inverse."""
    normal = np.asarray(normal, np.float64)
    return FLAT_NORMAL_CHANNEL + 0.5 * normal[..., 0:2]


def has_normal_map(maps: np.ndarray) -> bool:
    """Whether analytic maps (..., 12) hold a normal other than the surface's anywhere."""
    return bool(np.any(maps[..., 10:12] != FLAT_NORMAL_CHANNEL))


def padded_analytic(maps: np.ndarray) -> np.ndarray:
    """An analytic map of ANALYTIC_CHANNELS_FLAT (an older package's) with the normal map's
    channels added at the surface's normal; a map of ANALYTIC_CHANNELS as it is."""
    if maps.shape[-1] == len(ANALYTIC_CHANNELS):
        return maps
    flat = np.full(maps.shape[:-1] + (len(ANALYTIC_CHANNELS) - maps.shape[-1],), FLAT_NORMAL_CHANNEL, maps.dtype)
    return np.concatenate([maps, flat], -1)


def analytic_map_problem(maps: np.ndarray, hw) -> str | None:
    """What is wrong with an analytic map, if anything: (H, W, 12) of ANALYTIC_CHANNELS, finite,
    every input in [0, 1] (the node's ranges) and Anisotropic Rotation in [0, 0.5] (a lobe
    turned by half a turn is itself)."""
    if maps.shape != (*hw, len(ANALYTIC_CHANNELS)):
        return f"has shape {maps.shape}, expected {(*hw, len(ANALYTIC_CHANNELS))}"
    if not np.isfinite(maps).all():
        return "holds NaN or Inf"
    for k, name in enumerate(ANALYTIC_CHANNELS):
        hi = 0.5 if name == "anisotropic_rotation" else 1.0
        if maps[..., k].min() < 0 or maps[..., k].max() > hi:
            return f"has {name} outside [0, {hi:g}]"
    return None


@dataclass(frozen=True, eq=False)
class Manifest:
    material_name: str
    material_description: str
    size_mm: tuple[float, float]
    resolution: tuple[int, int]  # (width, height) in texels
    views: DirectionSet
    lights: DirectionSet
    time_unit: str
    steps: tuple[TimeStep, ...]
    channels: tuple[str, ...]
    factors: tuple[FactorEntry, ...]  # step-major, then channel in `channels` order
    generator: str = ""
    format_version: int = FORMAT_VERSION
    time_warp: tuple[WarpEntry, ...] = ()  # one per interval between steps, or none
    # flat (view * L + light) columns whose values were not measured everywhere (clipped at
    # every exposure for some texels in some step): the compression filled them in
    unmeasured_columns: tuple[int, ...] = ()
    analytic: tuple[AnalyticEntry, ...] = ()  # one per step (format version 4), or none
    analytic_model: str = ANALYTIC_MODEL  # one of ANALYTIC_MODELS
    analytic_channels: tuple[str, ...] = ANALYTIC_CHANNELS  # or ANALYTIC_CHANNELS_FLAT (written before the normal map)
    _index: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def width(self) -> int:
        return self.resolution[0]

    @property
    def height(self) -> int:
        return self.resolution[1]

    @property
    def ages(self) -> np.ndarray:
        return np.array([s.age for s in self.steps], dtype=np.float64)

    def factor(self, step: int, channel: str | int) -> FactorEntry:
        if isinstance(channel, int):
            channel = self.channels[channel]
        if not self._index:
            self._index.update({(f.step, f.channel): f for f in self.factors})
        return self._index[(step, channel)]

    def files(self) -> list[FileRef]:
        return ([ref for entry in self.factors for ref in entry.files()] + [w.file for w in self.time_warp]
                + [a.file for a in self.analytic])

    def hdr_bytes(self) -> int:
        """Bytes of the float32 HDR data the package encodes (all texels, directions, channels, steps)."""
        return 4 * self.width * self.height * len(self.views) * len(self.lights) * len(self.channels) * len(self.steps)

    def max_components(self) -> int:
        return max(f.components for f in self.factors)


def component_stack_shape(role: str, manifest: Manifest, components: int) -> tuple[int, int, int]:
    """Expected (rows, columns, components) of a factor before RGBA packing."""
    if role == "mean":
        return (len(manifest.views), len(manifest.lights), 1)
    if role == "spatial":
        return (manifest.height, manifest.width, components)
    if role == "angular":
        return (len(manifest.views), len(manifest.lights), components)
    raise ValueError(role)


def packed_image_size(rows: int, cols: int, components: int) -> tuple[int, int]:
    """(height, width) of the RGBA image holding a component stack: component k sits in
    rows [k//4 * rows, (k//4 + 1) * rows) and channel 'RGBA'[k % 4]."""
    return (rows * ((components + 3) // 4), cols)


def warp_map_problem(maps: np.ndarray, hw) -> str | None:
    """What is wrong with a time-warp map, if anything: it must be (H, W, 3) of onset in
    [0, 1], width in (0, 1] and changed 0 or 1."""
    problem = None
    if maps.shape != (*hw, 3):
        problem = f"has shape {maps.shape}, expected {(*hw, 3)}"
    elif not np.isfinite(maps).all():
        problem = "holds NaN or Inf"
    elif maps[..., 0].min() < 0 or maps[..., 0].max() > 1:
        problem = "has an onset outside [0, 1]"
    elif maps[..., 1].min() <= 0 or maps[..., 1].max() > 1:
        problem = "has a width outside (0, 1]"
    elif not np.isin(maps[..., 2], (0.0, 1.0)).all():
        problem = "has a changed flag other than 0 or 1"
    return problem


def pack_components(stack: np.ndarray) -> np.ndarray:
    """(rows, cols, c) -> (rows * ceil(c/4), cols, 4) RGBA image, unused channels zero."""
    rows, cols, c = stack.shape
    blocks = (c + 3) // 4
    padded = np.zeros((rows, cols, blocks * 4), dtype=stack.dtype)
    padded[:, :, :c] = stack
    return padded.reshape(rows, cols, blocks, 4).transpose(2, 0, 1, 3).reshape(blocks * rows, cols, 4)


def unpack_components(image: np.ndarray, rows: int, components: int) -> np.ndarray:
    """Inverse of pack_components: (rows * blocks, cols, 4) -> (rows, cols, components)."""
    blocks = image.shape[0] // rows
    cols = image.shape[1]
    stack = image.reshape(blocks, rows, cols, 4).transpose(1, 2, 0, 3).reshape(rows, cols, blocks * 4)
    return np.ascontiguousarray(stack[:, :, :components])


# ----------------------------------------------------------------------------- parsing


def clip(text: str, limit: int = 80) -> str:
    """`text` cut to `limit` characters, so that a hostile value cannot flood a one-line message."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _show(value: Any) -> str:
    """A value as a message shows it: scalars by repr (clipped), containers by kind and size only
    (a repr of a big or deeply nested one would be huge, or recurse too deep)."""
    if isinstance(value, list):
        return f"a list of {len(value)} entries"
    if isinstance(value, dict):
        return f"an object of {len(value)} fields"
    if isinstance(value, int) and value.bit_length() > 256:
        return f"an integer of {value.bit_length()} bits"
    return clip(repr(value))


class _Fields:
    """Typed access to a JSON object that reports the dotted field path on every error."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, problem: str):
        raise PackageError(self.source, f"{where}: {problem}" if where else problem)

    def obj(self, value: Any, where: str, keys: set[str], optional: set[str] = frozenset()) -> dict:
        if not isinstance(value, dict):
            self.fail(where, f"must be an object, not {type(value).__name__}")
        missing = sorted(keys - set(value))
        if missing:
            self.fail(_join(where, missing[0]), "missing")
        extra = sorted(set(value) - keys - set(optional))
        if extra:
            self.fail(_join(where, extra[0]), "unknown field")
        return value

    def text(self, value: Any, where: str, allow_empty: bool = False) -> str:
        if not isinstance(value, str):
            self.fail(where, f"must be a string, not {type(value).__name__}")
        if not value and not allow_empty:
            self.fail(where, "must not be empty")
        if len(value) > MAX_TEXT:
            self.fail(where, f"longer than {MAX_TEXT} characters")
        return value

    def const(self, value: Any, where: str, expected: str) -> str:
        if value != expected:
            self.fail(where, f"must be {expected!r}, not {_show(value)}")
        return value

    def integer(self, value: Any, where: str, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(where, f"must be an integer, not {type(value).__name__}")
        if not lo <= value <= hi:
            self.fail(where, f"{_show(value)} is outside [{lo}, {hi}]")
        return value

    def number(self, value: Any, where: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(where, f"must be a number, not {type(value).__name__}")
        value = float(value)
        if not math.isfinite(value):
            self.fail(where, f"is not finite ({value})")
        if positive and value <= 0:
            self.fail(where, f"must be positive, not {value}")
        return value

    def array(self, value: Any, where: str, max_len: int, min_len: int = 0) -> list:
        if not isinstance(value, list):
            self.fail(where, f"must be a list, not {type(value).__name__}")
        if not min_len <= len(value) <= max_len:
            self.fail(where, f"has {len(value)} entries, expected {min_len} to {max_len}")
        return value


def _join(where: str, key: Any) -> str:
    if isinstance(key, int):
        return f"{where}[{key}]"
    key = clip(str(key), 40)
    return f"{where}.{key}" if where else key


def parse_manifest(data: Any, source: str = MANIFEST_NAME) -> Manifest:
    """Validate a decoded manifest.json and return it as a Manifest; raises PackageError
    naming `source` and the offending field."""
    f = _Fields(source)
    if not isinstance(data, dict):
        f.fail("", "manifest must be a JSON object")
    if data.get("format") != FORMAT_NAME:
        f.fail("format", f"must be {FORMAT_NAME!r}: this is not a TV-BTF manifest")
    version = data.get("format_version")
    f.integer(version, "format_version", 1, 1_000_000)
    if version > FORMAT_VERSION:
        f.fail("format_version", f"package is format version {version}, newer than this reader "
                                 f"understands ({FORMAT_VERSION}); update tvbtf")
    top = {"format", "format_version", "generator", "material", "sample", "color_space", "value",
           "frame", "views", "lights", "time", "channels", "model", "factors"}
    f.obj(data, "", top, optional=({"time_warp"} if version >= 2 else set()) | ({"analytic"} if version >= 4 else set()))
    generator = f.text(data["generator"], "generator", allow_empty=True)

    material = f.obj(data["material"], "material", {"name", "description"})
    name = f.text(material["name"], "material.name")
    description = f.text(material["description"], "material.description", allow_empty=True)

    sample = f.obj(data["sample"], "sample", {"size_mm", "resolution"})
    size = f.array(sample["size_mm"], "sample.size_mm", 2, 2)
    size_mm = tuple(f.number(v, f"sample.size_mm[{i}]", positive=True) for i, v in enumerate(size))
    res = f.array(sample["resolution"], "sample.resolution", 2, 2)
    resolution = tuple(f.integer(v, f"sample.resolution[{i}]", 1, MAX_RESOLUTION) for i, v in enumerate(res))
    if resolution[0] * resolution[1] > MAX_TEXELS:
        f.fail("sample.resolution", f"{resolution[0]} x {resolution[1]} texels exceeds the limit of {MAX_TEXELS}")

    f.const(data["color_space"], "color_space", COLOR_SPACE)
    value = f.obj(data["value"], "value", {"quantity", "cosine", "definition"})
    f.const(value["quantity"], "value.quantity", VALUE_QUANTITY)
    f.const(value["cosine"], "value.cosine", "included")
    f.text(value["definition"], "value.definition")
    f.text(data["frame"], "frame")

    views = _parse_directions(f, data["views"], "views")
    lights = _parse_directions(f, data["lights"], "lights")

    time = f.obj(data["time"], "time", {"unit", "steps"})
    unit = f.text(time["unit"], "time.unit")
    raw_steps = f.array(time["steps"], "time.steps", MAX_STEPS, 1)
    steps = []
    for i, s in enumerate(raw_steps):
        where = f"time.steps[{i}]"
        f.obj(s, where, {"age", "label"})
        age = f.number(s["age"], f"{where}.age")
        if steps and age <= steps[-1].age:
            f.fail(f"{where}.age", f"ages must be strictly ascending ({age} follows {steps[-1].age})")
        steps.append(TimeStep(age, f.text(s["label"], f"{where}.label", allow_empty=True)))

    raw_channels = f.array(data["channels"], "channels", MAX_CHANNELS, 1)
    channels = []
    for i, c in enumerate(raw_channels):
        c = f.text(c, f"channels[{i}]")
        if not _CHANNEL_RE.match(c):
            f.fail(f"channels[{i}]", f"{_show(c)} is not a valid channel name")
        if c in channels:
            f.fail(f"channels[{i}]", f"duplicate channel {_show(c)}")
        channels.append(c)

    model = f.obj(data["model"], "model", {"type", "definition", "packing"})
    f.const(model["type"], "model.type", MODEL_TYPE)
    f.const(model["packing"], "model.packing", PACKING)
    f.text(model["definition"], "model.definition")

    raw_factors = f.array(data["factors"], "factors", MAX_STEPS * MAX_CHANNELS)
    expected = [(s, c) for s in range(len(steps)) for c in channels]
    if len(raw_factors) != len(expected):
        f.fail("factors", f"has {len(raw_factors)} entries, expected one per step and channel ({len(expected)})")
    factors = []
    seen_paths: dict[str, str] = {}
    for i, (entry, (step, channel)) in enumerate(zip(raw_factors, expected)):
        where = f"factors[{i}]"
        f.obj(entry, where, {"step", "channel", "components", "singular_values", *ROLES})
        if entry["step"] != step or entry["channel"] != channel:
            f.fail(where, f"expected step {step} channel {channel!r} here (step-major, channels in order), "
                          f"found step {_show(entry['step'])} channel {_show(entry['channel'])}")
        comps = f.integer(entry["components"], f"{where}.components", 1, MAX_COMPONENTS)
        sv_raw = f.array(entry["singular_values"], f"{where}.singular_values", MAX_COMPONENTS)
        if len(sv_raw) != comps:
            f.fail(f"{where}.singular_values", f"has {len(sv_raw)} values for {comps} components")
        sv = tuple(f.number(v, f"{where}.singular_values[{k}]") for k, v in enumerate(sv_raw))
        for k, s in enumerate(sv):
            if s < 0:
                f.fail(f"{where}.singular_values[{k}]", f"is negative ({s})")
            if k and s > sv[k - 1]:
                f.fail(f"{where}.singular_values[{k}]", f"singular values must not increase ({s} > {sv[k - 1]})")
        refs = {}
        for role in ROLES:
            refs[role] = _parse_file(f, entry[role], f"{where}.{role}")
            other = seen_paths.setdefault(refs[role].path, f"{where}.{role}")
            if other != f"{where}.{role}":
                f.fail(f"{where}.{role}.path", f"{_show(refs[role].path)} is already used by {other}")
        factors.append(FactorEntry(step, channel, comps, sv, refs["mean"], refs["spatial"], refs["angular"]))

    warps, unmeasured = [], ()
    if "time_warp" in data:
        warp = f.obj(data["time_warp"], "time_warp", {"model", "definition", "intervals"},
                     optional={"unmeasured_columns"} if version >= 3 else set())
        f.const(warp["model"], "time_warp.model", TIME_WARP_MODEL)
        f.text(warp["definition"], "time_warp.definition")
        raw = f.array(warp["intervals"], "time_warp.intervals", MAX_STEPS)
        if len(raw) != len(steps) - 1:
            f.fail("time_warp.intervals", f"has {len(raw)} entries, expected one per interval between "
                                          f"steps ({len(steps) - 1})")
        warps = [WarpEntry(i, ref) for i, ref in
                 enumerate(_parse_ordered_files(f, raw, "time_warp.intervals", "from_step", "intervals", seen_paths))]
        if "unmeasured_columns" in warp:
            raw = f.array(warp["unmeasured_columns"], "time_warp.unmeasured_columns", len(views) * len(lights))
            unmeasured = tuple(f.integer(c, f"time_warp.unmeasured_columns[{i}]", 0, len(views) * len(lights) - 1)
                               for i, c in enumerate(raw))
            if list(unmeasured) != sorted(set(unmeasured)):
                f.fail("time_warp.unmeasured_columns", "must be increasing column indices, each once")

    analytic, analytic_model, analytic_channels = [], ANALYTIC_MODEL, ANALYTIC_CHANNELS
    if "analytic" in data:
        layer = f.obj(data["analytic"], "analytic", {"model", "definition", "channels", "steps"})
        if layer["model"] not in ANALYTIC_MODELS:
            f.fail("analytic.model", f"must be one of {', '.join(map(repr, ANALYTIC_MODELS))}, not {_show(layer['model'])}")
        analytic_model = layer["model"]
        f.text(layer["definition"], "analytic.definition")
        if layer["channels"] not in (list(ANALYTIC_CHANNELS), list(ANALYTIC_CHANNELS_FLAT)):
            f.fail("analytic.channels", f"must be {list(ANALYTIC_CHANNELS)} (or, before the normal map, "
                                        f"{list(ANALYTIC_CHANNELS_FLAT)})")
        analytic_channels = tuple(layer["channels"])
        if tuple(channels) != ("R", "G", "B"):
            f.fail("analytic", f"needs the channels R, G, B, the package has {list(channels)}")
        raw = f.array(layer["steps"], "analytic.steps", MAX_STEPS)
        if len(raw) != len(steps):
            f.fail("analytic.steps", f"has {len(raw)} entries, expected one per step ({len(steps)})")
        analytic = [AnalyticEntry(i, ref) for i, ref in
                    enumerate(_parse_ordered_files(f, raw, "analytic.steps", "step", "steps", seen_paths))]

    return Manifest(
        material_name=name, material_description=description, size_mm=size_mm, resolution=resolution,
        views=views, lights=lights, time_unit=unit, steps=tuple(steps), channels=tuple(channels),
        factors=tuple(factors), generator=generator, format_version=version, time_warp=tuple(warps),
        unmeasured_columns=unmeasured, analytic=tuple(analytic),
        analytic_model=analytic_model, analytic_channels=analytic_channels,
    )


def _parse_ordered_files(f: _Fields, raw: list, where: str, index_key: str, what: str, seen_paths: dict) -> list:
    """The FileRefs of a list of {index_key: i, "file": ...} entries that must come in order,
    each file path used once in the whole manifest (seen_paths: path -> where it was used)."""
    refs = []
    for i, entry in enumerate(raw):
        at = f"{where}[{i}]"
        f.obj(entry, at, {index_key, "file"})
        if entry[index_key] != i:
            f.fail(f"{at}.{index_key}", f"must be {i} ({what} in order), found {_show(entry[index_key])}")
        ref = _parse_file(f, entry["file"], f"{at}.file")
        other = seen_paths.setdefault(ref.path, f"{at}.file")
        if other != f"{at}.file":
            f.fail(f"{at}.file.path", f"{_show(ref.path)} is already used by {other}")
        refs.append(ref)
    return refs


def _parse_file(f: _Fields, value: Any, where: str) -> FileRef:
    f.obj(value, where, {"path", "sha256", "bytes"})
    path = f.text(value["path"], f"{where}.path")
    check_member_path(path, f.source, f"{where}.path")
    if not path.endswith(".exr"):
        f.fail(f"{where}.path", f"{_show(path)} is not an .exr file")
    digest = f.text(value["sha256"], f"{where}.sha256")
    if not _SHA_RE.match(digest):
        f.fail(f"{where}.sha256", "must be 64 lowercase hexadecimal digits")
    size = f.integer(value["bytes"], f"{where}.bytes", 1, MAX_FILE_BYTES)
    return FileRef(path, digest, size)


def check_member_path(path: str, source: str, where: str = "path") -> str:
    """Refuse anything but a plain relative POSIX path inside the package."""
    if len(path) > MAX_PATH_CHARS:
        raise PackageError(source, f"{where}: {_show(path)} is longer than {MAX_PATH_CHARS} characters")
    if "\\" in path or path.startswith("/") or re.match(r"^[A-Za-z]:", path):
        raise PackageError(source, f"{where}: {_show(path)} is not a relative POSIX path")
    if any(part in ("", ".", "..") for part in path.split("/")):
        raise PackageError(source, f"{where}: {_show(path)} leaves the package or has empty components")
    if not _PATH_RE.match(path):
        raise PackageError(source, f"{where}: {_show(path)} has characters outside [A-Za-z0-9_.-/]")
    return path


def _parse_directions(f: _Fields, value: Any, where: str) -> DirectionSet:
    f.obj(value, where, {"name", "vectors", "triangles"})
    name = f.text(value["name"], f"{where}.name")
    raw = f.array(value["vectors"], f"{where}.vectors", MAX_DIRECTIONS, 3)
    vectors = np.empty((len(raw), 3), dtype=np.float64)
    for i, v in enumerate(raw):
        f.array(v, f"{where}.vectors[{i}]", 3, 3)
        vectors[i] = [f.number(c, f"{where}.vectors[{i}][{j}]") for j, c in enumerate(v)]
        length = float(np.linalg.norm(vectors[i]))
        if abs(length - 1.0) > UNIT_TOLERANCE:
            f.fail(f"{where}.vectors[{i}]", f"is not a unit vector (length {length:.9g})")
        if vectors[i, 2] <= 0:
            f.fail(f"{where}.vectors[{i}]", "points below the sample's tangent plane (z <= 0)")
    i, j, closest = _closest_pair(vectors)
    if closest > 1.0 - 1e-9:
        f.fail(f"{where}.vectors[{max(i, j)}]", f"duplicates {where}.vectors[{min(i, j)}]")
    raw_tri = f.array(value["triangles"], f"{where}.triangles", 2 * MAX_DIRECTIONS, 1)
    triangles = np.empty((len(raw_tri), 3), dtype=np.int64)
    for t, tri in enumerate(raw_tri):
        f.array(tri, f"{where}.triangles[{t}]", 3, 3)
        triangles[t] = [f.integer(k, f"{where}.triangles[{t}][{j}]", 0, len(vectors) - 1) for j, k in enumerate(tri)]
    problem = triangulation_problem(vectors, triangles)
    if problem:
        f.fail(f"{where}.triangles", problem)
    return DirectionSet(name, vectors, triangles)


def _closest_pair(vectors: np.ndarray, block: int = 256) -> tuple[int, int, float]:
    """(i, j, dot) of the two most nearly equal directions (i != j), a block of rows at a time:
    the whole n x n matrix would take 128 MiB per copy at MAX_DIRECTIONS."""
    n = len(vectors)
    best = (0, 0, -2.0)
    for start in range(0, n, block):
        dots = vectors[start:start + block] @ vectors.T
        rows = np.arange(len(dots))
        dots[rows, start + rows] = -4.0
        i, j = divmod(int(np.argmax(dots)), n)
        if dots[i, j] > best[2]:
            best = (start + i, j, float(dots[i, j]))
    return best


def triangulation_problem(vectors: np.ndarray, triangles: np.ndarray) -> str | None:
    """Why `triangles` is not a consistently oriented triangulation of a spherical cap, or None."""
    n = len(vectors)
    for t, (a, b, c) in enumerate(triangles):
        if len({a, b, c}) < 3:
            return f"triangle {t} repeats a vertex"
    det = np.einsum("ij,ij->i", vectors[triangles[:, 0]], np.cross(vectors[triangles[:, 1]], vectors[triangles[:, 2]]))
    bad = np.flatnonzero(det <= 1e-9)
    if bad.size:
        return f"triangle {bad[0]} is degenerate or not counter-clockwise seen from outside"
    used = np.zeros(n, dtype=bool)
    used[triangles.ravel()] = True
    if not used.all():
        return f"direction {np.flatnonzero(~used)[0]} is in no triangle"
    directed: set[tuple[int, int]] = set()
    for a, b, c in triangles.tolist():
        for e in ((a, b), (b, c), (c, a)):
            if e in directed:
                return f"edge {e} is used twice in the same direction (overlapping or flipped triangles)"
            directed.add(e)
    boundary = [e for e in directed if (e[1], e[0]) not in directed]
    if not boundary:
        return "covers a closed surface; a cap with a boundary (the lowest ring) is required"
    nxt = {}
    for a, b in boundary:
        if a in nxt:
            return f"boundary touches itself at direction {a}"
        nxt[a] = b
    start = boundary[0][0]
    walk, v = 0, start
    while True:
        v = nxt.get(v)
        walk += 1
        if v is None or walk > len(boundary):
            return "boundary is not a closed loop"
        if v == start:
            break
    if walk != len(boundary):
        return "boundary has more than one loop (the set has holes)"
    edges = (len(directed) + len(boundary)) // 2
    if n - edges + len(triangles) != 1:
        return "is not a single disc (Euler characteristic != 1)"
    return None


# ----------------------------------------------------------------------------- writing


def manifest_to_dict(m: Manifest) -> dict:
    """The JSON object for a Manifest (inverse of parse_manifest)."""

    def dirs(d: DirectionSet) -> dict:
        return {"name": d.name, "vectors": [[float(c) for c in v] for v in d.vectors],
                "triangles": [[int(k) for k in t] for t in d.triangles]}

    def ref(r: FileRef) -> dict:
        return {"path": r.path, "sha256": r.sha256, "bytes": r.bytes}

    doc = {
        "format": FORMAT_NAME,
        "format_version": 4 if m.analytic else (3 if m.unmeasured_columns else (2 if m.time_warp else 1)),
        "generator": m.generator,
        "material": {"name": m.material_name, "description": m.material_description},
        "sample": {"size_mm": [float(s) for s in m.size_mm], "resolution": [int(r) for r in m.resolution]},
        "color_space": COLOR_SPACE,
        "value": {"quantity": VALUE_QUANTITY, "cosine": "included", "definition": VALUE_DEFINITION},
        "frame": FRAME_DEFINITION,
        "views": dirs(m.views),
        "lights": dirs(m.lights),
        "time": {"unit": m.time_unit, "steps": [{"age": float(s.age), "label": s.label} for s in m.steps]},
        "channels": list(m.channels),
        "model": {"type": MODEL_TYPE, "definition": MODEL_DEFINITION, "packing": PACKING},
        "factors": [
            {"step": e.step, "channel": e.channel, "components": e.components,
             "singular_values": [float(s) for s in e.singular_values],
             "mean": ref(e.mean), "spatial": ref(e.spatial), "angular": ref(e.angular)}
            for e in m.factors
        ],
    }
    if m.time_warp:
        doc["time_warp"] = {"model": TIME_WARP_MODEL, "definition": TIME_WARP_DEFINITION,
                            "intervals": [{"from_step": w.interval, "file": ref(w.file)} for w in m.time_warp]}
        if m.unmeasured_columns:
            doc["time_warp"]["unmeasured_columns"] = [int(c) for c in m.unmeasured_columns]
    if m.analytic:
        doc["analytic"] = {"model": m.analytic_model, "definition": ANALYTIC_MODELS[m.analytic_model],
                           "channels": list(m.analytic_channels),
                           "steps": [{"step": a.step, "file": ref(a.file)} for a in m.analytic]}
    return doc
