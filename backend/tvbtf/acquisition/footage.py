"""The footage contract: the folder layout dome footage follows, simulated or real.

docs/footage-format.md is the prose version. A footage folder holds `footage.json`
(dome, sensor, holder, calibration target, exposures, steps), the LED-target calibration
shots and, per aging step, one raw shot per (light, camera, exposure). The simulator writes
it; calibrate, rectify and process read it.
"""

from __future__ import annotations

import json
import os
import sys
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..format.errors import TvbtfError

FOOTAGE_NAME = "footage.json"
FOOTAGE_FORMAT = "tvbtf-footage"
FOOTAGE_VERSION = 1
# camera raws LibRaw (rawpy) decodes: their black and white levels and CFA pattern are in the
# file, so footage.json may leave them out
LIBRAW_FORMATS = ("dng", "cr2", "cr3", "nef", "nrw", "arw", "srf", "sr2", "raf", "orf", "rw2", "pef", "srw",
                  "3fr", "iiq", "erf", "kdc", "mef", "mos", "mrw", "raw", "rwl")
RAW_FORMATS = (*LIBRAW_FORMATS, "png", "tiff", "exr")
FROM_METADATA = ("cfa", "black_level", "white_level", "bits")  # sensor fields a LibRaw raw can supply
CFA_PATTERNS = ("RGGB", "BGGR", "GRBG", "GBRG")  # colours of the top-left 2 x 2 pixels, row by row
ARUCO_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_6X6_50")
MAX_IMAGE_SIDE = 16384
MAX_CAMERAS = 4096
# a camera's flash_offset_m and its flash's position_m may disagree by this much (a dome's
# nominal drawing rounds positions; a wrong frame or unit is off by centimetres or more)
FLASH_MOUNT_TOLERANCE_MM = 5.0


@dataclass
class Sensor:
    width: int
    height: int
    cfa: str = "RGGB"
    bits: int = 16
    black_level: int = 512
    white_level: int = 16383
    # Noise model (optional; from the camera's photon transfer curve): digital numbers per
    # electron at ISO 100, read noise (electrons, before the ISO gain), ADC noise (DN, after it).
    # With it the exposure levels are merged by inverse variance.
    dn_per_electron: float | None = None
    read_noise_e: float | None = None
    adc_noise_dn: float | None = None


@dataclass
class Camera:
    """Nominal geometry of one camera: what the dome was built to be (calibration refines it)."""

    id: int
    direction_deg: tuple[float, float]  # (theta, phi) of the camera seen from the sample centre
    position_m: tuple[float, float, float]
    rotation: list[list[float]]  # world -> camera, 3 x 3
    focal_px: float
    principal_px: tuple[float, float]
    flash: int  # id of the flash mounted with this camera
    # where that flash sits in this camera's frame (x right, y down, z forward; metres), when it
    # is mounted beside the lens: calibrate then places the flash at the calibrated camera pose
    # plus this offset. Without it a flash at the camera's nominal position takes the calibrated
    # camera centre, and any other flash keeps its nominal position.
    flash_offset_m: tuple[float, float, float] | None = None


@dataclass
class Flash:
    id: int
    position_m: tuple[float, float, float]


@dataclass
class Exposure:
    """One level of the exposure bracket, as set on the dome (nominal; rectify measures the truth)."""

    iso: float
    flash_power: float

    @property
    def nominal_factor(self) -> float:
        return self.iso / 100.0 * self.flash_power


def reference_level(nominal_factors) -> int:
    """Index of the level whose nominal exposure factor is closest to 1 (in stops).

    HDR values are "reference DN": DN above black at nominal exposure factor 1. Measured
    factors are chained from this level, so a ladder that adds a darker level for highlights
    (a fraction of the flash power) keeps its units, and its darkest level, with the fewest
    photons on the targets, is not what every other level's factor hangs on."""
    return int(np.argmin(np.abs(np.log2(np.asarray(nominal_factors, dtype=np.float64)))))


@dataclass
class Marker:
    id: int
    centre_mm: tuple[float, float]


@dataclass
class Target:
    albedo: float
    centre_mm: tuple[float, float]


@dataclass
class Holder:
    """The sample holder in its own frame (mm, origin at the sample centre, +y = up in the
    sample image): the sample window, ArUco corner markers and Lambertian reflectance targets."""

    sample_mm: tuple[float, float] = (50.0, 50.0)  # the measured region, centred in the window
    # The frame's opening is wider than the measured region, so that no measured texel sees the
    # frame through the blur of an oblique camera (a pixel there spans several millimetres).
    window_mm: tuple[float, float] = (56.0, 56.0)
    extent_mm: float = 92.0  # the frame is a square of this side
    frame_albedo: float = 0.35
    marker_dictionary: str = "DICT_4X4_50"
    marker_size_mm: float = 12.0
    marker_black: float = 0.03
    marker_white: float = 0.85
    markers: list[Marker] = field(default_factory=lambda: [
        Marker(0, (-38.0, 38.0)), Marker(1, (38.0, 38.0)), Marker(2, (38.0, -38.0)), Marker(3, (-38.0, -38.0))])
    target_size_mm: float = 10.0
    targets: list[Target] = field(default_factory=lambda: [
        Target(0.05, (0.0, 38.0)), Target(0.2, (38.0, 0.0)), Target(0.5, (0.0, -38.0)), Target(0.9, (-38.0, 0.0))])

    def frame_tiles_mm(self, tile_mm: float = 6.0, margin_mm: float = 1.5) -> list[tuple[float, float, float, float]]:
        """(x0, y0, x1, y1) squares of bare frame on a grid of `tile_mm`, at least `margin_mm`
        from the window, the markers, the targets and the frame's edge: uniform regions besides
        the targets, on which the exposure levels of a shot are compared (tvbtf.acquisition.hdr)."""
        e, window = self.extent_mm / 2 - margin_mm, self.window_mm[0] / 2
        n = int(self.extent_mm // tile_mm)
        start = -n * tile_mm / 2
        keep_out = [(0.0, 0.0, window)] + [(*m.centre_mm, self.marker_size_mm / 2) for m in self.markers] \
            + [(*t.centre_mm, self.target_size_mm / 2) for t in self.targets]
        tiles = []
        for i in range(n):
            for j in range(n):
                x0, y0 = max(start + i * tile_mm, -e), max(start + j * tile_mm, -e)
                x1, y1 = min(start + (i + 1) * tile_mm, e), min(start + (j + 1) * tile_mm, e)
                if min(x1 - x0, y1 - y0) < tile_mm / 2:
                    continue
                if any(x1 > cx - half - margin_mm and x0 < cx + half + margin_mm and
                       y1 > cy - half - margin_mm and y0 < cy + half + margin_mm for cx, cy, half in keep_out):
                    continue
                tiles.append((x0, y0, x1, y1))
        return tiles

    def marker_corners_mm(self, marker: Marker) -> np.ndarray:
        """(4, 2) outer corners in ArUco order: top-left, top-right, bottom-right, bottom-left."""
        h = self.marker_size_mm / 2
        cx, cy = marker.centre_mm
        return np.array([[cx - h, cy + h], [cx + h, cy + h], [cx + h, cy - h], [cx - h, cy - h]])


@dataclass
class LedTarget:
    """The calibration board: rows x cols LEDs at `pitch_mm`, centred on the board's origin.
    LED (0, 0) is at (-x, +y) (top-left seen from above); rows go down (-y), columns right (+x)."""

    rows: int = 11
    cols: int = 11
    pitch_mm: float = 6.0
    led_radius_mm: float = 1.3

    def points_mm(self) -> np.ndarray:
        """(rows * cols, 3) LED centres in board coordinates (mm, z = 0), row-major."""
        r, c = np.mgrid[0:self.rows, 0:self.cols]
        x = (c - (self.cols - 1) / 2) * self.pitch_mm
        y = ((self.rows - 1) / 2 - r) * self.pitch_mm
        return np.stack([x.ravel(), y.ravel(), np.zeros(r.size)], axis=1).astype(np.float64)


@dataclass
class CalibrationShot:
    camera: int
    pose: int
    zoom: int
    file: str


@dataclass
class Step:
    age: float
    label: str


@dataclass
class Footage:
    sensor: Sensor
    cameras: list[Camera]
    flashes: list[Flash]
    holder: Holder
    led_target: LedTarget
    calibration: list[CalibrationShot]
    exposures: list[Exposure]
    time_unit: str
    steps: list[Step]
    raw_format: str = "dng"
    dome_radius_m: float = 0.65
    zoom_steps: list[float] = field(default_factory=lambda: [1.0])  # nominal focal multipliers
    measurement_zoom: int = 0  # index into zoom_steps of the zoom the steps are shot at
    generator: str = ""
    root: Path = field(default=Path("."), repr=False, compare=False)

    # -------------------------------------------------------------- paths

    def shot_name(self, step: int, light: int, camera: int, exposure: int) -> str:
        return f"steps/S{step:02d}/L{light:03d}/C{camera:03d}_E{exposure}.{self.raw_format}"

    def shot_path(self, step: int, light: int, camera: int, exposure: int) -> Path:
        return self.root / self.shot_name(step, light, camera, exposure)

    def calibration_name(self, camera: int, pose: int, zoom: int = 0) -> str:
        return f"calibration/Z{zoom}/C{camera:03d}_P{pose:02d}.{self.raw_format}"

    def isos(self) -> list[float]:
        """The ISO of each exposure level (the noise model's gain per level)."""
        return [e.iso for e in self.exposures]

    def reference_level(self) -> int:
        """The exposure level that HDR values are measured in (reference_level)."""
        return reference_level([e.nominal_factor for e in self.exposures])

    def shots_per_step(self) -> int:
        return len(self.flashes) * len(self.cameras) * len(self.exposures)

    def camera_by_id(self, cam_id: int) -> Camera:
        return self.cameras[cam_id]

    # -------------------------------------------------------------- json

    def to_dict(self) -> dict:
        d = {
            "format": FOOTAGE_FORMAT, "format_version": FOOTAGE_VERSION, "generator": self.generator,
            "raw_format": self.raw_format, "sensor": asdict(self.sensor),
            "dome": {"radius_m": self.dome_radius_m, "cameras": [asdict(c) for c in self.cameras],
                     "flashes": [asdict(f) for f in self.flashes]},
            "holder": asdict(self.holder),
            "calibration": {"led_target": asdict(self.led_target), "zoom_steps": list(self.zoom_steps),
                            "measurement_zoom": self.measurement_zoom,
                            "shots": [asdict(s) for s in self.calibration]},
            "exposures": [{"iso": e.iso, "flash_power": e.flash_power, "nominal_factor": e.nominal_factor}
                          for e in self.exposures],
            "time": {"unit": self.time_unit, "steps": [asdict(s) for s in self.steps]},
            "shot_pattern": "steps/S{step:02d}/L{light:03d}/C{camera:03d}_E{exposure}.{raw_format}",
        }
        return d

    def save(self, folder: str | os.PathLike) -> None:
        from ..common.atomic import atomic_file

        text = json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"
        load_footage_dict(json.loads(text), Path(folder) / FOOTAGE_NAME)  # never write what we cannot read
        with atomic_file(Path(folder) / FOOTAGE_NAME, overwrite=True) as tmp:
            tmp.write_text(text, encoding="utf-8")


# ----------------------------------------------------------------------------- reading


class _Check:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, problem: str):
        raise TvbtfError(self.source, f"{where}: {problem}")

    def get(self, obj: Any, key: str, where: str, kind=None):
        if not isinstance(obj, dict):
            self.fail(where, "must be an object")
        if key not in obj:
            self.fail(f"{where}.{key}" if where else key, "missing")
        value = obj[key]
        if kind is not None:
            self.kind(value, kind, f"{where}.{key}" if where else key)
        return value

    def kind(self, value, kind, where):
        if kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                self.fail(where, f"must be a finite number, not {value!r}")
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                self.fail(where, f"must be an integer, not {value!r}")
        elif not isinstance(value, kind):
            self.fail(where, f"must be {getattr(kind, '__name__', kind)}, not {type(value).__name__}")
        return value

    def vec(self, value, n, where):
        if not isinstance(value, list) or len(value) != n:
            self.fail(where, f"must be a list of {n} numbers")
        for i, v in enumerate(value):
            self.kind(v, float, f"{where}[{i}]")
        return tuple(float(v) for v in value)

    def positive(self, value, where):
        self.kind(value, float, where)
        if value <= 0:
            self.fail(where, f"must be positive, not {value}")
        return float(value)


def load_footage(folder: str | os.PathLike) -> Footage:
    """Read and validate `folder/footage.json`; TvbtfError names the field on any problem."""
    folder = Path(folder)
    path = folder / FOOTAGE_NAME
    if not folder.is_dir():
        raise TvbtfError(folder, "is not a footage folder (does not exist or is not a folder)")
    if not path.is_file():
        raise TvbtfError(path, "is missing: not a footage folder, or its simulation did not finish")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise TvbtfError(path, "is not UTF-8 text") from None
    except json.JSONDecodeError as e:
        raise TvbtfError(path, f"is not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    footage = load_footage_dict(data, path)
    footage.root = folder
    _fill_from_metadata(footage, path)
    return footage


def check_sensor_levels(c: "_Check", sensor: Sensor) -> None:
    if sensor.cfa not in CFA_PATTERNS:
        c.fail("sensor.cfa", f"{sensor.cfa!r} is not supported (supported: {', '.join(CFA_PATTERNS)})")
    if sensor.bits not in (8, 10, 12, 14, 16):
        c.fail("sensor.bits", f"{sensor.bits} is not a supported bit depth")
    if not 0 <= sensor.black_level < sensor.white_level <= 2 ** sensor.bits - 1:
        c.fail("sensor.white_level", f"black {sensor.black_level} and white {sensor.white_level} must satisfy "
                                     f"0 <= black < white <= {2 ** sensor.bits - 1}")


def _cfa_of(raw) -> str:
    """The CFA pattern of an open rawpy image, e.g. desc RGBG, pattern [[0, 1], [3, 2]] -> RGGB."""
    pattern = raw.raw_pattern
    if pattern is None:
        return ""
    desc = raw.color_desc.decode()
    return "".join(desc[i] for i in pattern.ravel())


def raw_metadata(path: Path) -> dict:
    """CFA pattern, black and white level of a camera raw, as LibRaw reads them from the file."""
    import rawpy

    try:
        with _libraw_quiet(), rawpy.imread(os.fspath(path)) as raw:
            pattern = raw.raw_pattern
            cfa = _cfa_of(raw)
            blacks = [int(b) for b in raw.black_level_per_channel]
            white = int(raw.white_level)
    except Exception as e:  # LibRaw raises its own error types for truncated or foreign files
        raise TvbtfError(path, f"is not a raw LibRaw can read ({type(e).__name__}: {e})") from None
    if pattern is None or pattern.shape != (2, 2):
        raise TvbtfError(path, "is not a Bayer raw (no 2 x 2 colour filter pattern)")
    if len(set(blacks)) != 1:
        raise TvbtfError(path, f"has per-channel black levels {blacks}: give sensor.black_level in footage.json")
    bits = next((b for b in (8, 10, 12, 14, 16) if white <= 2 ** b - 1), 16)
    return {"cfa": cfa, "black_level": blacks[0], "white_level": white, "bits": bits}


def _fill_from_metadata(footage: "Footage", source: Path) -> None:
    """The sensor fields footage.json left out, from the first shot's raw metadata."""
    deferred = getattr(footage.sensor, "deferred", [])
    if not deferred:
        return
    shot = footage.shot_path(0, 0, 0, 0)
    meta = raw_metadata(shot)
    for key in deferred:
        setattr(footage.sensor, key, meta[key])
    footage.sensor.deferred = []
    check_sensor_levels(_Check(f"{source} (sensor from {shot.name})"), footage.sensor)


def load_footage_dict(data: Any, source: str | os.PathLike) -> Footage:
    c = _Check(str(source))
    if not isinstance(data, dict) or data.get("format") != FOOTAGE_FORMAT:
        c.fail("format", f"must be {FOOTAGE_FORMAT!r}: not a tvbtf footage description")
    version = c.get(data, "format_version", "", int)
    if version > FOOTAGE_VERSION:
        c.fail("format_version", f"footage format {version} is newer than this reader ({FOOTAGE_VERSION}); update tvbtf")
    raw_format = c.get(data, "raw_format", "", str)
    if raw_format not in RAW_FORMATS:
        c.fail("raw_format", f"{raw_format!r} is not one of {', '.join(RAW_FORMATS)}")

    s = c.get(data, "sensor", "", dict)
    # fields a LibRaw raw carries may be left out: they are read from the first shot (load_footage)
    deferred = [k for k in FROM_METADATA if raw_format in LIBRAW_FORMATS and isinstance(s, dict) and k not in s]
    kinds = {"cfa": str, "bits": int, "black_level": int, "white_level": int}
    given = {k: c.get(s, k, "sensor", kinds[k]) for k in FROM_METADATA if k not in deferred}
    sensor = Sensor(width=c.get(s, "width", "sensor", int), height=c.get(s, "height", "sensor", int), **given)
    sensor.deferred = deferred
    noise = [s.get(k) for k in ("dn_per_electron", "read_noise_e", "adc_noise_dn")]
    if any(v is not None for v in noise):
        if any(v is None for v in noise):
            c.fail("sensor.dn_per_electron", "the noise model needs dn_per_electron, read_noise_e and adc_noise_dn")
        sensor.dn_per_electron = c.positive(noise[0], "sensor.dn_per_electron")
        sensor.read_noise_e, sensor.adc_noise_dn = (c.positive(v, f"sensor.{k}") if v != 0 else 0.0
                                                    for v, k in zip(noise[1:], ("read_noise_e", "adc_noise_dn")))
    for name in ("width", "height"):
        if not 8 <= getattr(sensor, name) <= MAX_IMAGE_SIDE or getattr(sensor, name) % 2:
            c.fail(f"sensor.{name}", f"{getattr(sensor, name)} must be even and within [8, {MAX_IMAGE_SIDE}]")
    if not deferred:
        check_sensor_levels(c, sensor)

    dome = c.get(data, "dome", "", dict)
    radius = c.positive(c.get(dome, "radius_m", "dome"), "dome.radius_m")
    raw_flashes = c.get(dome, "flashes", "dome", list)
    flashes = []
    for i, f in enumerate(raw_flashes):
        where = f"dome.flashes[{i}]"
        if c.get(f, "id", where, int) != i:
            c.fail(f"{where}.id", f"must be {i} (flashes are listed in id order)")
        flashes.append(Flash(i, c.vec(c.get(f, "position_m", where), 3, f"{where}.position_m")))
    raw_cams = c.get(dome, "cameras", "dome", list)
    if not 1 <= len(raw_cams) <= MAX_CAMERAS:
        c.fail("dome.cameras", f"has {len(raw_cams)} cameras, expected 1 to {MAX_CAMERAS}")
    cameras = []
    for i, cam in enumerate(raw_cams):
        where = f"dome.cameras[{i}]"
        if c.get(cam, "id", where, int) != i:
            c.fail(f"{where}.id", f"must be {i} (cameras are listed in id order)")
        rot = c.get(cam, "rotation", where, list)
        if len(rot) != 3:
            c.fail(f"{where}.rotation", "must be a 3 x 3 matrix")
        R = np.array([c.vec(row, 3, f"{where}.rotation[{k}]") for k, row in enumerate(rot)])
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            c.fail(f"{where}.rotation", "is not a rotation matrix")
        flash = c.get(cam, "flash", where, int)
        if not 0 <= flash < len(flashes):
            c.fail(f"{where}.flash", f"flash {flash} does not exist ({len(flashes)} flashes)")
        cameras.append(Camera(
            i, c.vec(c.get(cam, "direction_deg", where), 2, f"{where}.direction_deg"),
            c.vec(c.get(cam, "position_m", where), 3, f"{where}.position_m"), R.tolist(),
            c.positive(c.get(cam, "focal_px", where), f"{where}.focal_px"),
            c.vec(c.get(cam, "principal_px", where), 2, f"{where}.principal_px"), flash))
        if cam.get("flash_offset_m") is not None:
            offset = c.vec(cam["flash_offset_m"], 3, f"{where}.flash_offset_m")
            cameras[-1].flash_offset_m = offset
            # the offset and the flash's nominal position describe one mount: refuse a dome file
            # where they disagree (an offset in another frame or unit, or the wrong flash id)
            mounted = np.asarray(cameras[-1].position_m) + R.T @ np.asarray(offset)
            apart = 1000 * float(np.linalg.norm(mounted - np.asarray(flashes[flash].position_m)))
            if apart > FLASH_MOUNT_TOLERANCE_MM:
                c.fail(f"{where}.flash_offset_m", f"puts flash {flash} {apart:.1f} mm from its position_m (more than "
                                                  f"{FLASH_MOUNT_TOLERANCE_MM:g} mm): the offset is in the camera's frame "
                                                  f"(x right, y down, z forward), in metres")

    h = c.get(data, "holder", "", dict)
    markers = [Marker(c.get(m, "id", f"holder.markers[{i}]", int), c.vec(c.get(m, "centre_mm", f"holder.markers[{i}]"), 2,
                                                                           f"holder.markers[{i}].centre_mm"))
               for i, m in enumerate(c.get(h, "markers", "holder", list))]
    targets = [Target(c.positive(c.get(t, "albedo", f"holder.targets[{i}]"), f"holder.targets[{i}].albedo"),
                      c.vec(c.get(t, "centre_mm", f"holder.targets[{i}]"), 2, f"holder.targets[{i}].centre_mm"))
               for i, t in enumerate(c.get(h, "targets", "holder", list))]
    if len(markers) != 4:
        c.fail("holder.markers", f"has {len(markers)} markers; the four corners need 4")
    if not targets:
        c.fail("holder.targets", "needs at least one reflectance target")
    for i, t in enumerate(targets):
        if t.albedo > 1:
            c.fail(f"holder.targets[{i}].albedo", f"{t.albedo} is above 1")
    dictionary = c.get(h, "marker_dictionary", "holder", str)
    if dictionary not in ARUCO_DICTIONARIES:
        c.fail("holder.marker_dictionary", f"{dictionary!r} is not one of {', '.join(ARUCO_DICTIONARIES)}")
    holder = Holder(
        sample_mm=c.vec(c.get(h, "sample_mm", "holder"), 2, "holder.sample_mm"),
        window_mm=c.vec(c.get(h, "window_mm", "holder"), 2, "holder.window_mm"),
        extent_mm=c.positive(c.get(h, "extent_mm", "holder"), "holder.extent_mm"),
        frame_albedo=c.positive(c.get(h, "frame_albedo", "holder"), "holder.frame_albedo"),
        marker_dictionary=dictionary, marker_size_mm=c.positive(c.get(h, "marker_size_mm", "holder"), "holder.marker_size_mm"),
        marker_black=c.get(h, "marker_black", "holder", float), marker_white=c.get(h, "marker_white", "holder", float),
        markers=markers, target_size_mm=c.positive(c.get(h, "target_size_mm", "holder"), "holder.target_size_mm"),
        targets=targets)
    if holder.sample_mm[0] > holder.window_mm[0] or holder.sample_mm[1] > holder.window_mm[1]:
        c.fail("holder.sample_mm", f"the measured region {holder.sample_mm} is larger than the window {holder.window_mm}")

    cal = c.get(data, "calibration", "", dict)
    lt = c.get(cal, "led_target", "calibration", dict)
    led = LedTarget(rows=c.get(lt, "rows", "calibration.led_target", int), cols=c.get(lt, "cols", "calibration.led_target", int),
                    pitch_mm=c.positive(c.get(lt, "pitch_mm", "calibration.led_target"), "calibration.led_target.pitch_mm"),
                    led_radius_mm=c.positive(c.get(lt, "led_radius_mm", "calibration.led_target"),
                                             "calibration.led_target.led_radius_mm"))
    if not (3 <= led.rows <= 64 and 3 <= led.cols <= 64):
        c.fail("calibration.led_target", f"{led.rows} x {led.cols} LEDs is outside 3..64 per side")
    zooms = [c.positive(z, f"calibration.zoom_steps[{i}]") for i, z in enumerate(c.get(cal, "zoom_steps", "calibration", list))]
    if not zooms:
        c.fail("calibration.zoom_steps", "needs at least one zoom step")
    mzoom = c.get(cal, "measurement_zoom", "calibration", int)
    if not 0 <= mzoom < len(zooms):
        c.fail("calibration.measurement_zoom", f"{mzoom} is not an index of zoom_steps")
    shots = []
    for i, s in enumerate(c.get(cal, "shots", "calibration", list)):
        where = f"calibration.shots[{i}]"
        shot = CalibrationShot(c.get(s, "camera", where, int), c.get(s, "pose", where, int),
                               c.get(s, "zoom", where, int), c.get(s, "file", where, str))
        if not 0 <= shot.camera < len(cameras):
            c.fail(f"{where}.camera", f"camera {shot.camera} does not exist")
        if not 0 <= shot.zoom < len(zooms):
            c.fail(f"{where}.zoom", f"zoom {shot.zoom} is not an index of zoom_steps")
        _check_relative(c, shot.file, f"{where}.file")
        shots.append(shot)

    exposures = []
    for i, e in enumerate(c.get(data, "exposures", "", list)):
        where = f"exposures[{i}]"
        exposures.append(Exposure(c.positive(c.get(e, "iso", where), f"{where}.iso"),
                                  c.positive(c.get(e, "flash_power", where), f"{where}.flash_power")))
    if not exposures:
        c.fail("exposures", "needs at least one exposure level")
    factors = [e.nominal_factor for e in exposures]
    if any(b <= a for a, b in zip(factors, factors[1:])):
        c.fail("exposures", f"nominal exposure factors {factors} must increase strictly")

    t = c.get(data, "time", "", dict)
    unit = c.get(t, "unit", "time", str)
    steps = []
    for i, s in enumerate(c.get(t, "steps", "time", list)):
        where = f"time.steps[{i}]"
        age = float(c.get(s, "age", where, float))
        if age < 0:
            c.fail(f"{where}.age", f"must not be negative ({age})")
        if steps and age <= steps[-1].age:
            c.fail(f"{where}.age", f"ages must increase strictly ({age} after {steps[-1].age})")
        steps.append(Step(age, c.get(s, "label", where, str)))
    if not steps:
        c.fail("time.steps", "needs at least one aging step")
    return Footage(sensor=sensor, cameras=cameras, flashes=flashes, holder=holder, led_target=led,
                   calibration=shots, exposures=exposures, time_unit=unit, steps=steps, raw_format=raw_format,
                   dome_radius_m=radius, zoom_steps=zooms, measurement_zoom=mzoom,
                   generator=str(data.get("generator", "")))


def _check_relative(c: _Check, path: str, where: str) -> None:
    if path.startswith("/") or "\\" in path or any(p in ("", ".", "..") for p in path.split("/")) \
            or not re.match(r"^[A-Za-z0-9_./-]+$", path):
        c.fail(where, f"{path!r} must be a plain relative path inside the footage folder")


# ----------------------------------------------------------------------------- raw shots


def write_raw(path: Path, mosaic: np.ndarray, sensor: Sensor, fmt: str) -> None:
    """Write a Bayer mosaic (H, W) uint16 in digital numbers: DNG (with black/white levels and
    CFA tags), 16-bit PNG or TIFF, or float EXR (one channel `Y`)."""
    if fmt == "dng":
        path.write_bytes(_dng_bytes(mosaic, sensor))
    elif fmt in ("png", "tiff"):
        import cv2

        ok, data = cv2.imencode("." + fmt, mosaic.astype(np.uint16))
        if not ok:
            raise TvbtfError(path, f"{fmt.upper()} encoding failed")
        path.write_bytes(data.tobytes())
    elif fmt == "exr":
        import OpenEXR

        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"Y": mosaic.astype(np.float32)}) as f:
            f.write(os.fspath(path))
    else:
        raise ValueError(fmt)


def _dng_bytes(mosaic: np.ndarray, sensor: Sensor) -> bytes:
    from pidng.core import RAW2DNG, DNGTags, Tag
    from pidng.defs import CalibrationIlluminant, CFAPattern, DNGVersion, Orientation, PhotometricInterpretation

    h, w = mosaic.shape
    t = DNGTags()
    t.set(Tag.ImageWidth, w)
    t.set(Tag.ImageLength, h)
    t.set(Tag.TileWidth, w)
    t.set(Tag.TileLength, h)
    t.set(Tag.Orientation, Orientation.Horizontal)
    t.set(Tag.PhotometricInterpretation, PhotometricInterpretation.Color_Filter_Array)
    t.set(Tag.SamplesPerPixel, 1)
    t.set(Tag.BitsPerSample, 16)
    t.set(Tag.CFARepeatPatternDim, [2, 2])
    t.set(Tag.CFAPattern, getattr(CFAPattern, sensor.cfa))
    t.set(Tag.BlackLevel, sensor.black_level)
    t.set(Tag.WhiteLevel, sensor.white_level)
    t.set(Tag.ColorMatrix1, [[1, 1], [0, 1], [0, 1], [0, 1], [1, 1], [0, 1], [0, 1], [0, 1], [1, 1]])
    t.set(Tag.CalibrationIlluminant1, CalibrationIlluminant.D65)
    t.set(Tag.AsShotNeutral, [[1, 1], [1, 1], [1, 1]])
    t.set(Tag.Make, "tvbtf")
    t.set(Tag.Model, "dome simulator")
    t.set(Tag.DNGVersion, DNGVersion.V1_4)
    t.set(Tag.DNGBackwardVersion, DNGVersion.V1_2)
    writer = RAW2DNG()
    writer.options(t, path="", compress=False)
    return bytes(writer.convert(np.ascontiguousarray(mosaic, dtype=np.uint16)))


class _libraw_quiet:
    """LibRaw prints its own complaints (\"Unexpected end of file\") to file descriptor 2; the
    error we raise names the file and the problem, so keep stderr to that one line."""

    def __enter__(self):
        sys.stderr.flush()
        self._saved = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
        return self

    def __exit__(self, *exc):
        os.dup2(self._saved, 2)
        os.close(self._saved)
        return False


def read_raw(path: Path, sensor: Sensor) -> np.ndarray:
    """(H, W) float32 Bayer mosaic in digital numbers from a camera raw (DNG, CR2/CR3, NEF, ARW,
    ...: anything LibRaw reads), a 16-bit PNG/TIFF or an EXR shot.

    Camera raws are decoded by LibRaw (rawpy) without any processing: the visible raw values.
    """
    path = Path(path)
    if not path.is_file():
        raise TvbtfError(path, "is missing")
    if path.stat().st_size == 0:
        raise TvbtfError(path, "is empty (0 bytes)")
    suffix = path.suffix.lower().lstrip(".")
    if suffix in LIBRAW_FORMATS:
        import rawpy

        try:
            with _libraw_quiet(), rawpy.imread(os.fspath(path)) as raw:
                mosaic = raw.raw_image_visible.astype(np.float32)
                colors = _cfa_of(raw)
        except Exception as e:  # LibRaw raises its own error types for truncated or foreign files
            raise TvbtfError(path, f"is not a readable {suffix.upper()} raw ({type(e).__name__}: {e})") from None
        if colors != sensor.cfa:
            raise TvbtfError(path, f"has CFA pattern {colors}, expected {sensor.cfa}")
    elif suffix in ("png", "tiff", "tif"):
        import cv2

        mosaic = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
        if mosaic is None:
            raise TvbtfError(path, f"is not a readable {suffix.upper()} image")
        if mosaic.ndim != 2 or mosaic.dtype != np.uint16:
            raise TvbtfError(path, f"must be a 16-bit single-channel mosaic, found {mosaic.dtype} with shape {mosaic.shape}")
        mosaic = mosaic.astype(np.float32)
    elif suffix == "exr":
        import OpenEXR

        try:
            with OpenEXR.File(os.fspath(path), separate_channels=True) as f:
                channels = f.channels()
                if list(channels) != ["Y"]:
                    raise TvbtfError(path, f"must hold one channel Y (the mosaic), found {', '.join(channels)}")
                mosaic = np.asarray(channels["Y"].pixels, dtype=np.float32)
        except TvbtfError:
            raise
        except Exception as e:
            raise TvbtfError(path, f"is not a readable OpenEXR image ({e})") from None
    else:
        raise TvbtfError(path, f"has unsupported raw type .{suffix}")
    if mosaic.shape != (sensor.height, sensor.width):
        raise TvbtfError(path, f"is {mosaic.shape[1]} x {mosaic.shape[0]} pixels, footage.json says "
                               f"{sensor.width} x {sensor.height}")
    if not np.isfinite(mosaic).all():
        raise TvbtfError(path, "holds NaN or Inf values")
    top = float(mosaic.max()) if mosaic.size else 0.0
    if top > 2 ** sensor.bits - 1:
        # a shot of another bit depth (e.g. a 16-bit file in 14-bit footage) would pass as
        # never clipped, and its exposure would be off by the ratio of the ranges
        raise TvbtfError(path, f"holds values up to {top:.0f}, beyond the {sensor.bits}-bit range footage.json declares")
    return mosaic


def demosaic(mosaic: np.ndarray, sensor: Sensor) -> np.ndarray:
    """(H, W, 3) float32 linear RGB in digital numbers above black, from a Bayer mosaic of the
    sensor's CFA pattern (OpenCV's bilinear demosaicing; linear, so subtracting the black
    level after it is exact)."""
    import cv2

    dn = np.clip(np.rint(mosaic), 0, 65535).astype(np.uint16)
    rgb = cv2.cvtColor(dn, getattr(cv2, f"COLOR_Bayer{sensor.cfa}2RGB")).astype(np.float32)
    return rgb - np.float32(sensor.black_level)
