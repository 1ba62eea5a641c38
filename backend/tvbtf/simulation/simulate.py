"""The dome simulator: physically based footage of an aging material, with ground truth.

It shoots what the dome would: every camera under every flash at every exposure level and
aging step, plus LED-target calibration shots, as Bayer raws with black level, shot and read
noise and clipping. The scene is the sample holder (sample window, ArUco corner markers,
Lambertian reflectance targets, grey frame) lying at a slightly different pose each step,
with the sample itself slightly moved in the holder after each aging step.

Rendering model (docs/footage-format.md, "The simulator"): a pixel sees the holder plane
through its true, distorted camera; the sample's radiance is the material's reflectance
factor for the shot's (view, light) directions, bilinear between texel centres, times the
flash's irradiance at that point (inverse square, its beam pattern, its tint and power) over
pi; Lambertian parts read albedo * cos(theta_light) likewise. The holder rendered is the one
made (true target albedos, printed markers), not the pipeline's model of it; SimConfig lists
these effects the pipeline does not share. Pixels integrate supersamples, and over
their whole area where a sharp edge (marker, target, LED) passes (integrate_pixels).

Every shot is seeded by (seed, step, light, camera, exposure), so the output is the same
bytes whatever the number of workers or the order, and an interrupted run resumes.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import scipy.sparse as sp
from scipy.ndimage import map_coordinates

from .. import __version__
from ..common.atomic import atomic_file, fsync_tree, write_text_atomic
from ..common.directions import dome_subset
from ..acquisition.footage import (
    FOOTAGE_NAME, CalibrationShot, Camera, Exposure, Flash, Footage, Holder, LedTarget, Sensor, Step, write_raw,
)
from ..format.errors import TvbtfError
from ..acquisition.geometry import camera_centre, intersect_plane, intrinsics, look_at, pixel_rays, project, rotation_about, \
    small_rotation
from ..acquisition.holder import HolderScene
from .materials import default_lobes, make_material, material_ages, reflectance, shadow_map
from ..common.parallel import run_tasks, worker_count

TRUTH_DIR = "ground_truth"
PROGRESS_DIR = ".simulation"
# Electrons a white Lambertian facing its flash at the dome radius collects at nominal exposure
# factor 1 (full flash power, ISO 100); a 40,000 e- full well leaves 6 stops of headroom there.
ELECTRONS_WHITE = 600.0
FULL_WELL = 40000.0
READ_NOISE_E = 3.0
ADC_NOISE_DN = 0.8
LED_ELECTRONS = 22000.0


def exposure_ladder(levels: int, dark_levels: int = 1) -> list[Exposure]:
    """The bracket an operator sets: `dark_levels` at ISO 100 and a quarter, a sixteenth, ...
    of the flash's power, for highlights that clip at full power (car paint's clear coat
    reaches a reflectance factor of 70, the 6 stops of headroom at full power end near 66),
    then `levels` with ISO and flash power doubling from ISO 100 at full power (factor 1)."""
    dark = [Exposure(iso=100.0, flash_power=4.0 ** -k) for k in range(dark_levels, 0, -1)]
    return dark + [Exposure(iso=100.0 * 2 ** k, flash_power=float(2 ** k)) for k in range(levels)]


# The SimConfig fields of the effects the pipeline does not share, at the value that turns each off.
EFFECTS_OFF = {"flash_offset_mm": 0.0, "flash_mount_mm": 0.0, "principal_drift_px": 0.0, "k3_sigma": 0.0,
               "prism_sigma": 0.0, "beam_exponent": 0.0, "beam_aim_deg": 0.0, "target_albedo_error": 0.0,
               "print_contrast": 1.0, "print_blur_mm": 0.0}


@dataclass
class SimConfig:
    """Options of `tvbtf simulate` (see its --help)."""

    material: str = "rust"
    lobes: str | None = None  # the steel's and flakes' distribution (materials.LOBE_SHAPES); None: the material's default
    dome: str = "tiny"
    steps: int | None = None
    resolution: int = 32
    exposures: int = 4  # levels from the flash's full power up (exposure_ladder)
    dark_levels: int = 1  # levels below it, each at a quarter of the power of the next
    raw: str = "dng"
    cfa: str = "RGGB"  # the sensor's Bayer pattern (RGGB, BGGR, GRBG, GBRG)
    seed: int = 0
    image_width: int | None = None
    image_height: int | None = None
    holder_shift_mm: float = 0.5
    holder_rotation_deg: float = 0.5
    # the sample settling inside its holder after aging (handling, drying): only registration
    # between steps undoes it; 0.3 mm / 0.3 degrees is what a sample loose in its window moves
    sample_shift_mm: float = 0.3
    sample_rotation_deg: float = 0.3
    # Effects of a real dome that the pipeline does not share (issue 18, item 3), each on at a
    # realistic size (docs/footage-format.md); 0 turns one off, and all at 0 give the dome of the
    # simulator before them, draw for draw (they take their own random stream).
    flash_offset_mm: float = 40.0  # each flash this far above its lens; footage.json states the mount
    flash_mount_mm: float = 1.0  # the true mount off that statement, sigma per axis
    principal_drift_px: float = 3.0  # principal point moves between zoom steps, sigma per axis (on top of 0.3)
    k3_sigma: float = 0.1  # sixth-order radial distortion term
    prism_sigma: float = 5e-4  # thin-prism distortion terms s1..s4
    beam_exponent: float = 3.0  # flash output falls as cos^n off the flash's axis (1 EV at 37.5 degrees)
    beam_aim_deg: float = 1.0  # that axis off the camera's optical axis, sigma per axis
    target_albedo_error: float = 0.01  # each target's albedo off its datasheet's, uniform within +-
    print_contrast: float = 0.9  # the markers' printed contrast relative to the holder model's (1: as modelled)
    print_blur_mm: float = 0.1  # their printed edges' blur, Gaussian sigma
    calibration_poses: int = 10
    zoom_steps: tuple[float, ...] = (0.25, 1.0)
    noise_free: bool = False  # for error budgets only: no shot, read or ADC noise
    supersample: int = 2
    workers: int = 0  # 0: all cores

    def without_effects(self, keep: tuple[str, ...] = ()) -> "SimConfig":
        """This configuration with every effect the pipeline does not share turned off, except `keep`."""
        return replace(self, **{k: v for k, v in EFFECTS_OFF.items() if k not in keep})

    def __post_init__(self):
        # recorded resolved, so truth.json names the lobes the footage was made with
        if self.lobes is None:
            self.lobes = default_lobes(self.material)

    def image_size(self) -> tuple[int, int]:
        w = self.image_width or max(320, 6 * self.resolution)
        h = self.image_height or (w * 3 // 4)
        return w + (w % 2), h + (h % 2)


def apply_effects(config: SimConfig, settings: list[str], none: bool = False) -> SimConfig:
    """`config` with every effect off (`none`, the CLI's --no-effects), then each NAME=VALUE of
    `settings` (--effect) applied."""
    if none:
        config = config.without_effects()
    for item in settings:
        name, sep, value = item.partition("=")
        if name not in EFFECTS_OFF or not sep:
            raise TvbtfError("--effect", f"{item!r} is not NAME=VALUE with NAME one of {', '.join(EFFECTS_OFF)}")
        try:
            number = float(value)
        except ValueError:
            raise TvbtfError("--effect", f"{item!r}: {value!r} is not a number") from None
        if not np.isfinite(number) or number < 0:
            raise TvbtfError("--effect", f"{item!r}: the value must be a finite number >= 0")
        config = replace(config, **{name: number})
    return config


# ----------------------------------------------------------------------------- ground truth


@dataclass
class CameraTruth:
    K: list  # 3 x 3, at the measurement zoom
    dist: list  # k1, k2, p1, p2, k3
    R: list  # world -> camera
    t: list  # metres
    gain_rgb: list
    zoom_K: list = field(default_factory=list)  # per zoom step
    zoom_dist: list = field(default_factory=list)


@dataclass
class Truth:
    cameras: list[CameraTruth]
    flash_position_m: list
    flash_tint_rgb: list
    flash_power: list
    holder_R: list  # per step, holder -> world rotation
    holder_t_m: list  # per step, holder origin in world (m)
    sample_angle_deg: list  # per step, sample rotation inside the holder
    sample_shift_mm: list  # per step, sample shift inside the holder (holder frame)
    board_R: list = field(default_factory=list)  # [camera][zoom][pose] board -> world
    board_t_m: list = field(default_factory=list)
    exposure_jitter_sigma: float = 0.02
    # the effects the pipeline does not share (SimConfig): each flash's beam axis (world) and
    # exponent, the targets' true albedos, the markers' printed contrast and blur
    flash_axis: list = field(default_factory=list)
    beam_exponent: float = 0.0
    target_albedo: list = field(default_factory=list)
    print_contrast: float = 1.0
    print_blur_mm: float = 0.0


def build_dome(config: SimConfig) -> tuple[Footage, Truth]:
    """The nominal footage description and the true dome, both determined by the seed."""
    rng = np.random.default_rng([config.seed, 11])
    dirs = dome_subset(config.dome)
    angles = dirs.angles_deg()
    width, height = config.image_size()
    holder = Holder()
    radius = 0.65
    # Focal length so that the whole holder fits 90 % of the image height from the zenith.
    f_nom = 0.9 * height * radius / (holder.extent_mm / 1000.0)
    centre = ((width - 1) / 2.0, (height - 1) / 2.0)
    cameras, flashes, truths, true_flashes, flash_axes = [], [], [], [], []
    zooms = tuple(config.zoom_steps)
    effects = np.random.default_rng([config.seed, 13])  # the effects' own stream (SimConfig)
    # the flash above the lens: camera y points down the image
    offset = np.array([0.0, -config.flash_offset_mm / 1000.0, 0.0])
    for i, d in enumerate(dirs.vectors):
        pos = radius * d
        R_nom = look_at(pos)
        cameras.append(Camera(i, (float(angles[i, 0]), float(angles[i, 1])), tuple(pos.tolist()), R_nom.tolist(),
                              f_nom * zooms[-1], centre, flash=i,
                              flash_offset_m=tuple(offset.tolist()) if config.flash_offset_mm else None))
        flashes.append(Flash(i, tuple((pos + R_nom.T @ offset).tolist())))
        true_pos = pos + rng.normal(0, 0.0015, 3)
        R = small_rotation(rng, np.radians(0.3)) @ look_at(true_pos)
        t = -R @ true_pos
        # the flash rides on its camera: the stated offset in the camera's true frame, plus the
        # mount's own error; its beam points along the optical axis, aimed a little off
        mount = offset + effects.normal(0, config.flash_mount_mm / 1000.0, 3)
        true_flashes.append((true_pos + R.T @ mount).tolist())
        aim = effects.normal(0, np.radians(config.beam_aim_deg), 3)
        flash_axes.append((R.T @ cv2.Rodrigues(aim)[0] @ np.array([0.0, 0.0, 1.0])).tolist())
        f_true = f_nom * (1 + rng.normal(0, 0.01))
        c_true = np.array(centre) + rng.normal(0, 4.0, 2)
        dist = np.array([rng.normal(-0.25, 0.08), rng.normal(0.0, 0.1), rng.normal(0, 3e-4), rng.normal(0, 3e-4), 0.0])
        higher = np.zeros(12)  # OpenCV's (k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4)
        higher[4] = effects.normal(0, config.k3_sigma)
        higher[8:12] = effects.normal(0, config.prism_sigma, 4)
        drift = effects.normal(0, config.principal_drift_px, (len(zooms), 2))
        zoom_K, zoom_dist = [], []
        for zi, z in enumerate(zooms):
            # Each zoom step has its own optics: the focal length scales (not exactly by the nominal
            # factor), the principal point wanders and barrel distortion grows toward wide.
            fz = f_true * z * (1 + rng.normal(0, 0.003) * (z != zooms[-1]))
            cz = c_true + (rng.normal(0, 0.3, 2) + drift[zi]) * (z != zooms[-1])
            dz = dist * np.array([1 + 0.6 * (1 - z), 1.0, 1.0, 1.0, 0.0])
            if higher.any():
                dz = np.concatenate([dz, np.zeros(7)]) + higher * np.r_[1, 1, 1, 1, 1 + 0.6 * (1 - z), 0, 0, 0, 1, 1, 1, 1]
            zoom_K.append(intrinsics(fz, cz).tolist())
            zoom_dist.append(dz.tolist())
        gain = rng.uniform(0.85, 1.15) * (1 + rng.normal(0, 0.03, 3))
        truths.append(CameraTruth(zoom_K[-1], zoom_dist[-1], R.tolist(), t.tolist(), gain.tolist(), zoom_K, zoom_dist))
    ages = material_ages(config.material, config.steps)
    holder_R, holder_t, s_angle, s_shift = [], [], [], []
    for s in range(len(ages)):
        angle = rng.normal(0, np.radians(config.holder_rotation_deg))
        holder_R.append(rotation_about((0, 0, 1), angle).tolist())
        holder_t.append((np.append(rng.normal(0, config.holder_shift_mm / np.sqrt(2), 2), 0.0) / 1000).tolist())
        if s == 0:  # the sample frame is defined by where the sample lies at step 0
            s_angle.append(0.0)
            s_shift.append([0.0, 0.0])
        else:
            s_angle.append(float(rng.normal(0, config.sample_rotation_deg)))
            s_shift.append(rng.normal(0, config.sample_shift_mm / np.sqrt(2), 2).tolist())
    truth = Truth(
        cameras=truths, flash_position_m=true_flashes,
        flash_tint_rgb=(1 + rng.normal(0, 0.04, (len(flashes), 3))).tolist(),
        flash_power=rng.uniform(0.9, 1.1, len(flashes)).tolist(),
        holder_R=holder_R, holder_t_m=holder_t, sample_angle_deg=s_angle, sample_shift_mm=s_shift,
        flash_axis=flash_axes, beam_exponent=config.beam_exponent,
        target_albedo=[t.albedo * (1 + effects.uniform(-1, 1) * config.target_albedo_error) for t in holder.targets],
        print_contrast=config.print_contrast, print_blur_mm=config.print_blur_mm,
    )
    truth.board_R, truth.board_t_m = _board_poses(config, cameras, truth, rng)
    exposures = exposure_ladder(config.exposures, config.dark_levels)
    unit = make_material(config.material, 4).unit
    footage = Footage(
        sensor=_sensor(width, height, config.cfa), cameras=cameras, flashes=flashes, holder=holder, led_target=LedTarget(),
        calibration=[CalibrationShot(c, p, z, "") for c in range(len(cameras)) for z in range(len(zooms))
                     for p in range(config.calibration_poses)],
        exposures=exposures, time_unit=unit, steps=[Step(float(a), f"{a:g} {unit}") for a in ages],
        raw_format=config.raw, dome_radius_m=radius, zoom_steps=list(zooms), measurement_zoom=len(zooms) - 1,
        generator=f"tvbtf {__version__} simulate (material {config.material}, seed {config.seed})",
    )
    for shot in footage.calibration:
        shot.file = footage.calibration_name(shot.camera, shot.pose, shot.zoom)
    return footage, truth


def _sensor(width: int, height: int, cfa: str = "RGGB") -> Sensor:
    """The simulated sensor, with the noise model `expose` applies (what a photon transfer
    curve would give for a real camera)."""
    from ..acquisition.footage import CFA_PATTERNS

    if cfa not in CFA_PATTERNS:
        raise TvbtfError("--cfa", f"{cfa!r} is not one of {', '.join(CFA_PATTERNS)}")
    sensor = Sensor(width, height, cfa=cfa)
    sensor.dn_per_electron = (sensor.white_level - sensor.black_level) / FULL_WELL
    sensor.read_noise_e, sensor.adc_noise_dn = READ_NOISE_E, ADC_NOISE_DN
    return sensor


def _board_poses(config: SimConfig, cameras: list[Camera], truth: Truth, rng):
    """Poses of the LED board per camera, zoom and pose: tilted toward the camera and varied, so
    that Zhang's method sees several orientations, and never seen flatter than 55 degrees. At a
    wide zoom step z the board is held closer (at z times the dome radius from the camera), so it
    fills the frame as at the measurement zoom but spans a wider angle: the perspective that
    pins down the principal point, which the calibration then carries to the measurement zoom."""
    all_R, all_t = [], []
    led = LedTarget()
    width, height = config.image_size()
    for cam, ct in zip(cameras, truth.cameras):
        view = np.asarray(cam.position_m) / np.linalg.norm(cam.position_m)
        theta = np.degrees(np.arccos(view[2]))
        toward = np.cross([0, 0, 1.0], view)
        per_zoom_R, per_zoom_t = [], []
        true_centre = camera_centre(np.array(ct.R), np.array(ct.t))
        for z, zoom in enumerate(config.zoom_steps):
            Rs, ts = [], []
            board_centre = true_centre * (1.0 - zoom)
            while len(Rs) < config.calibration_poses:
                R = rotation_about((0, 0, 1), np.radians(rng.uniform(-15, 15)))
                if np.linalg.norm(toward) > 1e-9:
                    R = rotation_about(toward, np.radians(max(0.0, theta - 20.0))) @ R
                axis = rng.normal(size=3)
                axis[2] = 0
                R = rotation_about(axis, np.radians(rng.uniform(12, 35))) @ R
                normal = R @ np.array([0, 0, 1.0])
                if normal @ view < np.cos(np.radians(55)):
                    continue
                t = board_centre + np.append(rng.normal(0, 0.003, 2), rng.normal(0, 0.002)) * zoom
                # the whole grid, with a margin of a few LED radii, must be in the picture
                px = project(led.points_mm() / 1000.0 @ R.T + t, np.array(ct.R), np.array(ct.t),
                             np.array(ct.zoom_K[z]), np.array(ct.zoom_dist[z]))
                margin = 8.0
                if (px < margin).any() or (px[:, 0] > width - 1 - margin).any() or (px[:, 1] > height - 1 - margin).any():
                    continue
                Rs.append(R.tolist())
                ts.append(t.tolist())
            per_zoom_R.append(Rs)
            per_zoom_t.append(ts)
        all_R.append(per_zoom_R)
        all_t.append(per_zoom_t)
    return all_R, all_t


# ----------------------------------------------------------------------------- scene


def _supersample_grid(width: int, height: int, s: int) -> np.ndarray:
    """(H * s * W * s, 2) sub-pixel positions, pixel-major (all s*s samples of a pixel together)."""
    offs = (np.arange(s) + 0.5) / s - 0.5
    ys, xs = np.mgrid[0:height, 0:width]
    oy, ox = np.meshgrid(offs, offs, indexing="ij")
    px = xs[:, :, None, None] + ox[None, None]
    py = ys[:, :, None, None] + oy[None, None]
    return np.stack([px.ravel(), py.ravel()], axis=1)


# Pixels where a sharp edge (marker cell, target, LED) passes are integrated with this many
# jittered samples per side: 2 x 2 point samples put an edge aligned with the pixel rows at
# one of two places per pixel, which moved the markers' apparent corners by up to a quarter
# of a pixel and the LEDs' centres by a few hundredths.
EDGE_SAMPLES = 8


def pixel_corner_grid(width: int, height: int) -> np.ndarray:
    """((H + 1) * (W + 1), 2) pixel-corner positions (pixel centres at integers)."""
    ys, xs = np.mgrid[0:height + 1, 0:width + 1]
    return np.stack([xs.ravel() - 0.5, ys.ravel() - 0.5], axis=1).astype(np.float64)


def integrate_pixels(corners: np.ndarray, valid: np.ndarray, value_at, width: int, height: int,
                     rng: np.random.Generator) -> np.ndarray:
    """(H * W,) average of value_at over each pixel's area, for piecewise-constant scenes.

    corners: ((H + 1) * (W + 1), 2) where each pixel corner lands in the plane value_at is
    defined on (mm), valid: which corners hit it. Over one pixel that mapping (perspective and
    lens distortion) is bilinear to far better than a micrometre, so points inside a pixel are
    interpolated from its corners. Each pixel is read at its centre; a pixel whose centre value
    differs from one of its 8 neighbours' has an edge through it (any straight edge between
    regions wider than ~1.5 px passes a centre on each side within that neighbourhood) and
    takes EDGE_SAMPLES^2 stratified, jittered samples instead. Pixels with a corner off the
    plane read 0."""
    c = corners.reshape(height + 1, width + 1, 2)
    ok = valid.reshape(height + 1, width + 1)
    pixel_ok = (ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]).ravel()
    c00 = c[:-1, :-1].reshape(-1, 2)
    du = c[:-1, 1:].reshape(-1, 2) - c00
    dv = c[1:, :-1].reshape(-1, 2) - c00
    duv = c[1:, 1:].reshape(-1, 2) - c00 - du - dv
    out = np.zeros(width * height)
    px = np.flatnonzero(pixel_ok)
    out[px] = value_at(c00[px] + 0.5 * du[px] + 0.5 * dv[px] + 0.25 * duv[px])
    centre = out.reshape(height, width)
    edge = np.zeros((height, width), bool)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = centre[dy:, max(dx, 0):width + min(dx, 0)]
        b = centre[:height - dy, max(-dx, 0):width - max(dx, 0)]
        differ = a != b
        edge[dy:, max(dx, 0):width + min(dx, 0)] |= differ
        edge[:height - dy, max(-dx, 0):width - max(dx, 0)] |= differ
    edge = np.flatnonzero(edge.ravel() & pixel_ok)
    if edge.size:
        e = EDGE_SAMPLES
        base = (np.arange(e) / e).astype(np.float32)
        bu, bv = np.meshgrid(base, base)
        # float32 is plenty inside a pixel (a few 1e-5 px at 100 mm) and halves the traffic
        u = bu.ravel()[None] + rng.random((edge.size, e * e), dtype=np.float32) / e
        v = bv.ravel()[None] + rng.random((edge.size, e * e), dtype=np.float32) / e
        uv = u * v
        f32 = [a[edge].astype(np.float32) for a in (c00, du, dv, duv)]
        pts = np.stack([f32[0][:, k, None] + u * f32[1][:, k, None] + v * f32[2][:, k, None] + uv * f32[3][:, k, None]
                        for k in (0, 1)], axis=-1)
        out[edge] = value_at(pts.reshape(-1, 2)).reshape(edge.size, -1).mean(axis=1)
    return out


@dataclass
class StepGeometry:
    holder_R: np.ndarray
    holder_t: np.ndarray  # m
    sample_R2: np.ndarray  # 2 x 2, sample -> holder in-plane rotation
    sample_shift: np.ndarray  # mm

    def sample_frame_rotation(self) -> np.ndarray:
        """Sample -> world rotation (3 x 3)."""
        c, s = self.sample_R2[0, 0], self.sample_R2[1, 0]
        return self.holder_R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    def sample_centre_world(self) -> np.ndarray:
        return self.holder_R @ (np.append(self.sample_shift, 0.0) / 1000.0) + self.holder_t

    def to_sample_dir(self, world_point: np.ndarray) -> np.ndarray:
        """Unit direction from the sample centre to a world point, in the sample's tangent frame."""
        d = self.sample_frame_rotation().T @ (np.asarray(world_point) - self.sample_centre_world())
        return d / np.linalg.norm(d)


def step_geometry(truth: Truth, step: int) -> StepGeometry:
    a = np.radians(truth.sample_angle_deg[step])
    return StepGeometry(np.array(truth.holder_R[step]), np.array(truth.holder_t_m[step]),
                        np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]),
                        np.array(truth.sample_shift_mm[step]))


def flash_beam(to_flash: np.ndarray, distance: np.ndarray, axis, exponent: float) -> np.ndarray:
    """(N,) a flash's output toward points, relative to its axis: cos^exponent of the angle
    between its axis (a unit vector) and the direction to each point, from the vectors (N, 3)
    from the points to the flash and their lengths (N,)."""
    return np.clip(-(to_flash @ np.asarray(axis)) / distance, 0.0, 1.0) ** exponent


class CameraView:
    """What one camera sees of the holder at one step: per-pixel holder points, albedo, and the
    sparse map from the sample's texel image to the (supersample-averaged) pixels."""

    def __init__(self, footage: Footage, truth: Truth, cam: int, geo: StepGeometry, scene: HolderScene,
                 resolution: int, supersample: int, rng: np.random.Generator):
        ct = truth.cameras[cam]
        self.K, self.dist = np.array(ct.K), np.array(ct.dist)
        self.R, self.t = np.array(ct.R), np.array(ct.t)
        w, h = footage.sensor.width, footage.sensor.height
        s = supersample
        sub = _supersample_grid(w, h, s)
        origin, dirs = pixel_rays(sub, self.R, self.t, self.K, self.dist)
        normal = geo.holder_R[:, 2]
        points, hit = intersect_plane(origin, dirs, geo.holder_t, normal)
        holder_mm = ((points - geo.holder_t) @ geo.holder_R)[:, :2] * 1000.0
        holder_mm[~hit] = 1e6
        _, window = scene.albedo(holder_mm)
        n_pix = w * h
        group = s * s
        # the holder's albedo integrated over each pixel's area (its edges are sharp)
        c_origin, c_dirs = pixel_rays(pixel_corner_grid(w, h), self.R, self.t, self.K, self.dist)
        c_points, c_hit = intersect_plane(c_origin, c_dirs, geo.holder_t, normal)
        corners_mm = ((c_points - geo.holder_t) @ geo.holder_R)[:, :2] * 1000.0
        self.albedo = integrate_pixels(np.nan_to_num(corners_mm, nan=1e6), c_hit, lambda p: scene.albedo(p)[0],
                                       w, h, rng)
        # Geometric light factors are smooth: evaluate them at pixel centres.
        centres = points.reshape(n_pix, group, 3).mean(axis=1)
        self.points = centres
        self.normal = normal
        self.origin = origin
        # Texel coordinates of supersamples in the window (sample frame, wrapping material).
        rows_sub = np.flatnonzero(window & hit)
        q = (holder_mm[rows_sub] - geo.sample_shift) @ geo.sample_R2  # holder -> sample (R^T applied)
        size = footage.holder.sample_mm[0]
        texel = size / resolution
        col = (q[:, 0] + size / 2) / texel - 0.5
        row = (size / 2 - q[:, 1]) / texel - 0.5
        c0, r0 = np.floor(col).astype(np.int64), np.floor(row).astype(np.int64)
        fc, fr = col - c0, row - r0
        idx, wts = [], []
        for dr, dc, wt in ((0, 0, (1 - fc) * (1 - fr)), (0, 1, fc * (1 - fr)), (1, 0, (1 - fc) * fr), (1, 1, fc * fr)):
            idx.append(((r0 + dr) % resolution) * resolution + (c0 + dc) % resolution)
            wts.append(wt / group)
        pix = np.tile(rows_sub // group, 4)
        self.sample_map = sp.csr_matrix((np.concatenate(wts), (pix, np.concatenate(idx))),
                                        shape=(n_pix, resolution * resolution))
        self.shape = (h, w)

    def radiance(self, flash_pos: np.ndarray, texel_image: np.ndarray, axis=None, beam_exponent: float = 0.0) -> np.ndarray:
        """(H, W, 3) relative radiance (before flash tint/power and camera gain) under one flash.

        Units: a white Lambertian facing the flash at the dome radius reads 1, on the flash's
        axis. Off that axis (a world direction) the flash's output falls as cos^beam_exponent."""
        to_flash = flash_pos[None, :] - self.points
        d2 = np.einsum("ij,ij->i", to_flash, to_flash)
        falloff = (0.65 ** 2) / d2
        if axis is not None and beam_exponent > 0:
            falloff = falloff * flash_beam(to_flash, np.sqrt(d2), axis, beam_exponent)
        cos_l = np.clip(to_flash @ self.normal / np.sqrt(d2), 0.0, None)
        lambert = (self.albedo * cos_l * falloff)[:, None]
        btf = self.sample_map @ texel_image.reshape(-1, 3)
        return ((lambert + btf * falloff[:, None]).reshape(*self.shape, 3)).astype(np.float64)


def printed_holder(holder: Holder, truth: Truth) -> HolderScene:
    """The holder as made, not as modelled: its targets at their true albedos, its markers
    printed at the truth's contrast and blur."""
    made = replace(holder, targets=[replace(t, albedo=a) for t, a in zip(holder.targets, truth.target_albedo)]
                   if truth.target_albedo else holder.targets)
    if truth.print_contrast != 1.0:
        mid, half = (made.marker_white + made.marker_black) / 2, (made.marker_white - made.marker_black) / 2
        made = replace(made, marker_white=float(np.clip(mid + truth.print_contrast * half, 0, 1)),
                       marker_black=float(np.clip(mid - truth.print_contrast * half, 0, 1)))
    return PrintedHolderScene(made, truth.print_blur_mm) if truth.print_blur_mm > 0 else HolderScene(made)


class PrintedHolderScene(HolderScene):
    """A holder whose markers are printed with blurred edges (a Gaussian of sigma blur_mm):
    each marker with a margin around it is drawn on a fine raster, blurred and read bilinearly;
    the rest of the holder keeps its sharp edges (the frame's and the window's are cut, not printed)."""

    RASTER_MM = 0.02

    def __init__(self, holder: Holder, blur_mm: float):
        super().__init__(holder)
        self.margin = 4 * blur_mm
        half = holder.marker_size_mm / 2 + self.margin
        self.axis = np.arange(-half, half + self.RASTER_MM / 2, self.RASTER_MM)
        self.rasters = {}
        for m in holder.markers:
            # each raster cell is read at its centre, so the drawn edge sits where the model's does
            cells = self.axis + self.RASTER_MM / 2
            sharp, _ = HolderScene.albedo_grid(self, m.centre_mm[0] + cells, m.centre_mm[1] + cells)
            sigma = blur_mm / self.RASTER_MM
            self.rasters[m.id] = cv2.GaussianBlur(sharp.astype(np.float32), (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)

    def albedo(self, xy_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        albedo, window = super().albedo(xy_mm)
        half = self.holder.marker_size_mm / 2 + self.margin
        for m in self.holder.markers:
            u = xy_mm[:, 0] - m.centre_mm[0]
            v = xy_mm[:, 1] - m.centre_mm[1]
            near = np.flatnonzero((np.abs(u) < half) & (np.abs(v) < half))
            if near.size:
                # raster row i is y = centre + axis[i] + RASTER_MM / 2 (albedo_grid's ys), columns likewise in x
                albedo[near] = map_coordinates(self.rasters[m.id], [(v[near] + half) / self.RASTER_MM - 0.5,
                                                                    (u[near] + half) / self.RASTER_MM - 0.5],
                                               order=1, mode="nearest")
        return albedo, window


def mosaic_rgb(rgb: np.ndarray, pattern: str = "RGGB") -> np.ndarray:
    """(H, W, 3) -> (H, W) Bayer mosaic of `pattern` (the top-left 2 x 2 colours row by row)."""
    out = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    for k, colour in enumerate(pattern):
        i, j = k // 2, k % 2
        out[i::2, j::2] = rgb[i::2, j::2, "RGB".index(colour)]
    return out


def expose(electrons_mean: np.ndarray, iso: float, sensor: Sensor, rng: np.random.Generator | None) -> np.ndarray:
    """Sensor: shot noise, read noise, ISO gain, black level, clipping -> uint16 digital numbers."""
    e = np.clip(electrons_mean, 0.0, 4 * FULL_WELL).astype(np.float32)
    gain = np.float32((sensor.white_level - sensor.black_level) / FULL_WELL * (iso / 100.0))
    # Shot noise (Poisson, as a Gaussian of variance e), read noise before the ISO gain and ADC
    # noise after it are independent: one Gaussian with the summed variance.
    dn = sensor.black_level + e * gain
    if rng is not None:  # None: noise-free, for error budgets
        sigma = np.sqrt((e + READ_NOISE_E ** 2) * gain ** 2 + ADC_NOISE_DN ** 2)
        dn = dn + rng.standard_normal(e.shape, dtype=np.float32) * sigma
    return np.clip(np.rint(dn), 0, sensor.white_level).astype(np.uint16)


# ----------------------------------------------------------------------------- workers


LIGHT_CHUNK = 8  # flashes whose reflectance a worker computes at once


class _Worker:
    """Per-process state: the dome, the material, and per-step caches."""

    def __init__(self, config: SimConfig, out: Path):
        self.config = config
        self.out = out
        self.footage, self.truth = build_dome(config)
        self.footage.root = out
        self.scene = printed_holder(self.footage.holder, self.truth)
        ages = [s.age for s in self.footage.steps]
        self.material = make_material(config.material, config.resolution, seed=config.seed, ages=ages,
                                      lobes=config.lobes)
        self._step = None

    def _prepare_step(self, step: int):
        if self._step == step:
            return
        self._step = step
        self.geo = step_geometry(self.truth, step)
        self.state = self.material.state(self.footage.steps[step].age)
        self.light_dirs = np.stack([self.geo.to_sample_dir(f) for f in self.truth.flash_position_m])
        # float32: the cache of a step holds one map per flash (at the full dome, 151 x R^2)
        self.shadows = np.stack([shadow_map(self.state, l) for l in self.light_dirs]).astype(np.float32)

    def step_camera(self, step: int, cam: int) -> int:
        """Render every light and exposure for one camera at one step; write shots and truth."""
        self._prepare_step(step)
        f, t, cfg = self.footage, self.truth, self.config
        view = CameraView(f, t, cam, self.geo, self.scene, cfg.resolution, cfg.supersample,
                          np.random.default_rng([cfg.seed, 41, step, cam]))
        view_dir = self.geo.to_sample_dir(camera_centre(view.R, view.t))
        truth_path = self.out / TRUTH_DIR / f"btf_S{step:02d}.npy"
        gt = np.load(truth_path, mmap_mode="r+")
        gain = np.array(t.cameras[cam].gain_rgb)
        factors = np.empty((len(f.flashes), len(f.exposures)), dtype=np.float64)
        reference = f.reference_level()
        written = 0
        for light in range(len(f.flashes)):
            if light % LIGHT_CHUNK == 0:
                # a few flashes at a time: reflectance's temporaries grow with the lights it is
                # given, and a whole dome's worth at once grew a worker by ~10 x R^2 x flashes bytes
                chunk = slice(light, min(len(f.flashes), light + LIGHT_CHUNK))
                images = reflectance(self.state, view_dir, self.light_dirs[chunk], self.shadows[chunk])
                gt[cam, chunk] = images
            flash = np.array(t.flash_position_m[light])
            rel = view.radiance(flash, images[light - chunk.start], t.flash_axis[light] if t.flash_axis else None,
                                t.beam_exponent)
            rel *= np.array(t.flash_tint_rgb[light]) * t.flash_power[light] * gain
            mosaic = mosaic_rgb(rel, f.sensor.cfa)
            for e, exp in enumerate(f.exposures):
                rng = np.random.default_rng([cfg.seed, 23, step, light, cam, e])
                # the reference level's output is the flash's calibrated power; the others vary
                jitter = 1.0 if e == reference else 1.0 + rng.normal(0, t.exposure_jitter_sigma)
                factors[light, e] = exp.nominal_factor * jitter
                dn = expose(mosaic * ELECTRONS_WHITE * exp.flash_power * jitter, exp.iso, f.sensor,
                            None if cfg.noise_free else rng)
                path = f.shot_path(step, light, cam, e)
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.partial")
                write_raw(tmp, dn, f.sensor, f.raw_format)
                os.replace(tmp, path)
                written += 1
        gt.flush()
        del gt
        exposure = np.load(self.out / TRUTH_DIR / f"exposure_S{step:02d}.npy", mmap_mode="r+")
        exposure[cam] = factors
        exposure.flush()
        del exposure
        return written

    def calibration_camera(self, cam: int) -> int:
        """LED-target shots of one camera at every zoom step and pose."""
        f, t, cfg = self.footage, self.truth, self.config
        ct = t.cameras[cam]
        R, tv = np.array(ct.R), np.array(ct.t)
        w, h = f.sensor.width, f.sensor.height
        corners = pixel_corner_grid(w, h)
        led = f.led_target

        def led_on(q):
            """1 where board points (mm) lie on an LED disc, else 0."""
            c = np.clip(np.rint(q[:, 0] / led.pitch_mm + (led.cols - 1) / 2), 0, led.cols - 1)
            r = np.clip(np.rint((led.rows - 1) / 2 - q[:, 1] / led.pitch_mm), 0, led.rows - 1)
            cx = (c - (led.cols - 1) / 2) * led.pitch_mm
            cy = ((led.rows - 1) / 2 - r) * led.pitch_mm
            return ((q[:, 0] - cx) ** 2 + (q[:, 1] - cy) ** 2 <= led.led_radius_mm ** 2).astype(np.float64)

        written = 0
        for z in range(len(f.zoom_steps)):
            K, dist = np.array(ct.zoom_K[z]), np.array(ct.zoom_dist[z])
            origin, dirs = pixel_rays(corners, R, tv, K, dist)
            for p in range(cfg.calibration_poses):
                BR, Bt = np.array(t.board_R[cam][z][p]), np.array(t.board_t_m[cam][z][p])
                # Rays in board coordinates (mm): origin o_b + s * d_b meets the board where z_b = 0.
                o_b = (origin - Bt) @ BR * 1000.0
                d_b = dirs @ BR
                s_hit = -o_b[2] / d_b[:, 2]
                hit = s_hit > 0
                xy = np.stack([o_b[0] + s_hit * d_b[:, 0], o_b[1] + s_hit * d_b[:, 1]], 1)
                lit = integrate_pixels(np.where(hit[:, None], xy, 1e6), hit, led_on, w, h,
                                       np.random.default_rng([cfg.seed, 43, cam, z, p])).reshape(h, w)
                rng = np.random.default_rng([cfg.seed, 31, cam, z, p])
                electrons = (lit * LED_ELECTRONS + 15.0)[:, :, None] * np.array(ct.gain_rgb)
                dn = expose(mosaic_rgb(electrons, f.sensor.cfa), 100.0, f.sensor, None if cfg.noise_free else rng)
                path = f.root / f.calibration_name(cam, p, z)
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.name}.partial")
                write_raw(tmp, dn, f.sensor, f.raw_format)
                os.replace(tmp, path)
                written += 1
        return written


_WORKER: _Worker | None = None


def _init_worker(config: SimConfig, out: str) -> None:
    global _WORKER
    _WORKER = _Worker(config, Path(out))


def _run_task(task: tuple) -> tuple:
    kind, *args = task
    done = Path(_WORKER.out) / PROGRESS_DIR / _task_name(task)
    if kind == "calibration":
        n = _WORKER.calibration_camera(*args)
    else:
        n = _WORKER.step_camera(*args)
    write_text_atomic(done, str(n))
    return task, n


def _task_name(task: tuple) -> str:
    return "_".join(str(a) for a in task) + ".done"


# ----------------------------------------------------------------------------- driver


def simulate(out: str | os.PathLike, config: SimConfig, progress=None, overwrite: bool = False,
             scheduler=None) -> Footage:
    """Write footage (and ground truth) for `config` into the folder `out`.

    scheduler: a dask.distributed address or Client; its workers write the shots straight into
    `out`, which must be on a filesystem they share (the ground truth's arrays are written in
    place, each task its own camera's slice).

    Resumable: finished (step, camera) tasks are recorded under `.simulation/` and skipped on
    a rerun with the same configuration; `footage.json` is written last, so a folder without
    it is an unfinished simulation. `progress(done, total)` is called as tasks finish."""
    out = Path(out)
    footage, truth = build_dome(config)
    footage.root = out
    marker = out / PROGRESS_DIR / "config.json"
    config_text = json.dumps(asdict(config), sort_keys=True)
    if out.exists() and not out.is_dir():
        raise TvbtfError(out, "exists and is not a folder")
    if (out / FOOTAGE_NAME).exists():
        if not overwrite:
            raise TvbtfError(out, "already holds finished footage (use --overwrite to simulate again)")
        shutil.rmtree(out)
    if out.exists() and not marker.exists() and any(out.iterdir()):
        raise TvbtfError(out, "exists and is not an unfinished simulation; choose an empty or new folder")
    if marker.exists() and marker.read_text() != config_text:
        raise TvbtfError(out, "holds an unfinished simulation with other options; remove it or use the same options")
    if not out.parent.is_dir():
        raise TvbtfError(out.parent, "output folder does not exist")
    (out / PROGRESS_DIR).mkdir(parents=True, exist_ok=True)
    (out / TRUTH_DIR).mkdir(exist_ok=True)
    write_text_atomic(marker, config_text)
    n_views = len(footage.cameras)
    r = config.resolution
    for s in range(len(footage.steps)):
        for name, dtype, shape in ((f"btf_S{s:02d}.npy", np.float32, (n_views, len(footage.flashes), r, r, 3)),
                                   (f"exposure_S{s:02d}.npy", np.float64,
                                    (n_views, len(footage.flashes), len(footage.exposures)))):
            path = out / TRUTH_DIR / name
            if not path.exists():
                tmp = path.with_name(path.name + ".partial.npy")
                arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape)
                arr.flush()
                del arr
                os.replace(tmp, path)
    tasks = [("calibration", c) for c in range(n_views)]
    tasks += [("step", s, c) for s in range(len(footage.steps)) for c in range(n_views)]
    todo = [t for t in tasks if not (out / PROGRESS_DIR / _task_name(t)).exists()]
    done = len(tasks) - len(todo)
    if progress:
        progress(done, len(tasks))
    for _ in run_tasks(_run_task, todo, worker_count(config.workers), _init_worker, (config, str(out.resolve())),
                       scheduler=scheduler):
        done += 1
        if progress:
            progress(done, len(tasks))
    _write_truth(out, footage, truth, config)
    fsync_tree(out / TRUTH_DIR)
    footage.save(out)
    shutil.rmtree(out / PROGRESS_DIR, ignore_errors=True)
    return footage


def _write_truth(out: Path, footage: Footage, truth: Truth, config: SimConfig) -> None:
    doc = {
        "format": "tvbtf-ground-truth", "format_version": 1, "config": asdict(config),
        "exposure": {"files": [f"exposure_S{s:02d}.npy" for s in range(len(footage.steps))],
                     "shape": "(cameras, flashes, exposure levels) float64: true exposure factor of each shot "
                              "(nominal factor times the flash's shot-to-shot jitter; exact at the reference level, the one "
                              "of nominal factor 1)"},
        "btf": {"files": [f"btf_S{s:02d}.npy" for s in range(len(footage.steps))],
                "shape": "(cameras = views, flashes = lights, rows, columns, RGB) float32 reflectance factor",
                "frame": "the sample frame of step 0; texel row 0 at the top; value at the true (view, light) "
                         "directions of that step, from the sample centre"},
        "electrons_white": ELECTRONS_WHITE, "full_well": FULL_WELL,
        **asdict(truth),
        "true_directions": [
            {"views": [step_geometry(truth, s).to_sample_dir(camera_centre(np.array(c.R), np.array(c.t))).tolist()
                       for c in truth.cameras],
             "lights": [step_geometry(truth, s).to_sample_dir(np.array(p)).tolist() for p in truth.flash_position_m]}
            for s in range(len(footage.steps))],
    }
    with atomic_file(out / TRUTH_DIR / "truth.json", overwrite=True) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")


@dataclass
class GroundTruth:
    """What `ground_truth/` holds, loaded: the true dome (Truth), BTF and exposure arrays (memory-mapped)."""

    truth: Truth
    btf: list  # per step: (V, L, R, R, 3) float32
    exposure: list  # per step: (C, L, E) float64
    doc: dict

    def geometry(self, step: int) -> StepGeometry:
        return step_geometry(self.truth, step)


def load_ground_truth(footage_dir: str | os.PathLike) -> GroundTruth:
    folder = Path(footage_dir) / TRUTH_DIR
    path = folder / "truth.json"
    if not path.is_file():
        raise TvbtfError(path, "is missing: this footage has no ground truth (only simulated footage does)")
    doc = json.loads(path.read_text())
    # footage simulated before a field existed leaves it out: it takes the field's default (no effect)
    fields = {k: doc[k] for k in Truth.__dataclass_fields__ if k != "cameras" and k in doc}
    truth = Truth(cameras=[CameraTruth(**c) for c in doc["cameras"]], **fields)
    btf = [np.load(folder / name, mmap_mode="r") for name in doc["btf"]["files"]]
    exposure = [np.load(folder / name, mmap_mode="r") for name in doc["exposure"]["files"]]
    return GroundTruth(truth, btf, exposure, doc)
