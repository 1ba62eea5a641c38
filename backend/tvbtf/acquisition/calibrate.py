"""`tvbtf calibrate`: geometric and radiometric calibration of the dome from its footage.

Per camera:
1. Intrinsics and distortion by Zhang's method (OpenCV calibrateCamera) on the LED-target
   shots. With several zoom steps the widest is calibrated in full (its wide-angle view of a
   close board pins down the principal point), then the intrinsics are carried zoom step by
   zoom step to the measurement zoom: each step starts from the previous one (focal length
   scaled by the nominal ratio) and re-estimates focal length and distortion with the
   principal point carried.
2. Extrinsics in the dome frame, defined as the holder's frame at step 0: the holder's
   rendered albedo is aligned (ECC) to the undistorted step-0 shot under the flash nearest the
   zenith (brightest, even light), starting from the nominal pose; the pose follows from it.
3. Radiometric factors per camera and flash: every step-0 shot is HDR-merged and the four
   reflectance targets' readings are fitted by albedo * cos(theta_light) * falloff, so that
   a Lambertian surface of albedo a reads a (in relative units: a white Lambertian facing the
   flash at the dome radius reads 1). A factor is a camera's gain times a flash's output, per
   channel, so the (camera, flash) table is fitted by that product (robustly, in logs): each
   factor then rests on every shot of its camera and of its flash, not on one shot's targets.

The result is `calibration.json` (docs/calibration-format.md).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import __version__
from ..common.atomic import atomic_file
from .detect import detect_led_grid, facing_board_hint
from .footage import Footage, load_footage, read_raw
from ..format.errors import TvbtfError
from .geometry import camera_centre, distort_pixels, undistort_pixels
from .hdr import demosaic_float, measure_exposure_factors, merge_bracket
from .holder import MarkerModel, align_holder, holder_homography, pose_from_homography
from ..common.parallel import run_tasks, worker_count

CALIBRATION_NAME = "calibration.json"
MAX_RMS_PX = 0.5
MIN_POSES = 4
MIN_ECC = 0.8
# A (camera, flash) factor this far (log) from the separable fit, in robust standard deviations,
# is a bad reading (a glint on a target, a shadow) and is left out of the fit.
SEPARABLE_OUTLIER_SIGMAS = 4.0


@dataclass
class CameraCalibration:
    id: int
    K: list
    dist: list
    rms_px: float | None
    poses_used: int
    R: list = field(default_factory=list)  # dome (holder at step 0) -> camera
    t_m: list = field(default_factory=list)
    holder_ecc: float = 0.0
    zoom_chain: list = field(default_factory=list)
    refused: str = ""

    def matrices(self):
        return np.array(self.K), np.array(self.dist), np.array(self.R), np.array(self.t_m)

    def centre(self) -> np.ndarray:
        return camera_centre(np.array(self.R), np.array(self.t_m))


@dataclass
class Calibration:
    cameras: list[CameraCalibration]
    radiometric: np.ndarray  # (cameras, flashes, 3): reference DN above black per unit relative radiance
    flash_positions_m: np.ndarray  # (flashes, 3) in the dome frame
    reference_distance_m: float
    generator: str = ""
    measured: np.ndarray | None = None  # per-pair factors from each shot's targets alone
    model: str = "per-pair"  # "separable" (camera gain x flash output) or "per-pair"
    # (flashes, 3) beam pattern (a, bx, by) per flash, see beam_at; None: every flash even
    flash_beam: np.ndarray | None = None

    def beam_at(self, light: int, points_mm: np.ndarray) -> np.ndarray:
        """(...) the flash's relative output toward dome-frame points (..., 2) mm, 1 at the sample centre."""
        if self.flash_beam is None:
            return np.ones(points_mm.shape[:-1])
        return beam_pattern(self.flash_beam[light], points_mm)

    def to_dict(self) -> dict:
        return {
            "format": "tvbtf-calibration", "format_version": 1, "generator": self.generator,
            "dome_frame": "the sample holder's frame at aging step 0 (metres; z = holder normal)",
            "reference_distance_m": self.reference_distance_m,
            "cameras": [c.__dict__ for c in self.cameras],
            "flash_positions_m": self.flash_positions_m.tolist(),
            "radiometric": {
                "meaning": "per camera, flash and RGB channel: raw digital numbers above black, at nominal exposure factor 1 (the reference level), "
                           "that a white Lambertian facing the flash at reference_distance_m would give",
                "model": self.model,
                "factors": self.radiometric.tolist(),
                **({"measured_factors": self.measured.tolist(), **separable_residual(self.measured, self.radiometric)}
                   if self.measured is not None else {}),
            },
            **({"flash_beam": {"meaning": BEAM_MEANING, "coefficients": self.flash_beam.tolist()}}
               if self.flash_beam is not None else {}),
        }

    def save(self, path: Path) -> None:
        text = json.dumps(self.to_dict(), indent=1, allow_nan=False) + "\n"
        with atomic_file(path, overwrite=True) as tmp:
            tmp.write_text(text, encoding="utf-8")


def load_calibration(path: str | os.PathLike) -> Calibration:
    path = Path(path)
    if not path.is_file():
        raise TvbtfError(path, "is missing: run `tvbtf calibrate` first")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TvbtfError(path, f"is not valid JSON ({e})") from None
    if d.get("format") != "tvbtf-calibration":
        raise TvbtfError(path, "is not a tvbtf calibration file")
    if d.get("format_version", 0) > 1:
        raise TvbtfError(path, f"calibration format {d['format_version']} is newer than this reader (1)")
    cams = [CameraCalibration(**c) for c in d["cameras"]]
    radiometric = np.asarray(d["radiometric"]["factors"], dtype=np.float64)
    if radiometric.shape != (len(cams), len(d["flash_positions_m"]), 3) or not np.isfinite(radiometric).all():
        raise TvbtfError(path, "radiometric.factors has the wrong shape or non-finite values")
    measured = d["radiometric"].get("measured_factors")
    measured = None if measured is None else np.asarray(measured, dtype=np.float64)
    if measured is not None and (measured.shape != radiometric.shape or not np.isfinite(measured).all()):
        raise TvbtfError(path, "radiometric.measured_factors has the wrong shape or non-finite values")
    beam = d.get("flash_beam")  # calibrations before the beam pattern have none: every flash even
    if beam is not None:
        try:
            beam = np.asarray(beam["coefficients"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise TvbtfError(path, "flash_beam has no numeric coefficients") from None
        if beam.shape != (len(d["flash_positions_m"]), 3) or not np.isfinite(beam).all():
            raise TvbtfError(path, f"flash_beam.coefficients must be (flashes, 3) finite numbers, not {beam.shape}")
    return Calibration(cams, radiometric, np.asarray(d["flash_positions_m"], dtype=np.float64),
                       float(d["reference_distance_m"]), d.get("generator", ""), measured,
                       d["radiometric"].get("model", "per-pair"), beam)


def load_calibration_of(footage: Footage, path: str | os.PathLike) -> Calibration:
    """load_calibration, refusing a calibration of another dome (other camera or flash counts),
    which would otherwise fail later as markers that cannot be located."""
    cal = load_calibration(path)
    if len(cal.cameras) != len(footage.cameras) or len(cal.flash_positions_m) != len(footage.flashes):
        raise TvbtfError(path, f"calibrates {len(cal.cameras)} cameras and {len(cal.flash_positions_m)} flashes, "
                               f"the footage {footage.root} has {len(footage.cameras)} and {len(footage.flashes)}: "
                               f"it is another dome's calibration")
    return cal


# ----------------------------------------------------------------------------- intrinsics


def _grey(mosaic: np.ndarray, footage: Footage) -> np.ndarray:
    rgb, _ = demosaic_float(mosaic - footage.sensor.black_level)
    return rgb.mean(axis=2)


def calibrate_intrinsics(footage: Footage, cam: int) -> dict:
    """Zhang's method over the zoom chain for one camera; raises TvbtfError if it cannot."""
    led = footage.led_target
    obj = (led.points_mm() / 1000.0).astype(np.float32)
    size = (footage.sensor.width, footage.sensor.height)
    camera = footage.cameras[cam]
    chain = []
    K_prev = dist_prev = None
    zoom_prev = None
    for z, zoom in enumerate(footage.zoom_steps):
        shots = [s for s in footage.calibration if s.camera == cam and s.zoom == z]
        points, missing = [], []
        for shot in shots:
            grey = _grey(read_raw(footage.root / shot.file, footage.sensor), footage)
            found = detect_led_grid(grey, led.rows, led.cols, facing_board_hint(camera, led, zoom))
            if found is None:
                missing.append(shot.file)
            else:
                points.append(found.astype(np.float32).reshape(-1, 1, 2))
        if len(points) < MIN_POSES:
            raise TvbtfError(footage.root / (missing[0] if missing else f"calibration/Z{z}"),
                             f"camera {cam}: the LED target was found in {len(points)} of {len(shots)} shots at "
                             f"zoom step {z}; at least {MIN_POSES} are needed")
        flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_ASPECT_RATIO
        if K_prev is None:
            K0 = np.array([[camera.focal_px * zoom, 0, camera.principal_px[0]],
                           [0, camera.focal_px * zoom, camera.principal_px[1]], [0, 0, 1.0]])
            d0 = np.zeros(5)
        else:
            # carry: start from the previous zoom step, principal point held
            K0 = K_prev.copy()
            K0[0, 0] *= zoom / zoom_prev
            K0[1, 1] *= zoom / zoom_prev
            d0 = dist_prev.copy()
            flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
        rms, K, dist, _, _ = cv2.calibrateCamera([obj] * len(points), points, size, K0, d0, flags=flags)
        dist = np.ravel(dist)[:5]
        chain.append({"zoom": zoom, "K": K.tolist(), "dist": dist.tolist(), "rms_px": float(rms),
                      "poses_used": len(points), "poses_missing": missing})
        K_prev, dist_prev, zoom_prev = K, dist, zoom
    final = chain[footage.measurement_zoom]
    if final["rms_px"] > MAX_RMS_PX:
        raise TvbtfError(footage.root / "calibration", f"camera {cam}: reprojection RMS {final['rms_px']:.3f} px "
                                                        f"exceeds {MAX_RMS_PX} px (target detection or optics problem)")
    return {"K": final["K"], "dist": final["dist"], "rms_px": final["rms_px"], "poses_used": final["poses_used"],
            "zoom_chain": chain}


# ----------------------------------------------------------------------------- shots


def read_bracket(footage: Footage, step: int, light: int, cam: int) -> list[np.ndarray]:
    """The exposure bracket of one shot as mosaics in DN above black, darkest first."""
    levels = []
    for e in range(len(footage.exposures)):
        levels.append(read_raw(footage.shot_path(step, light, cam, e), footage.sensor) - footage.sensor.black_level)
    return levels


def target_mask(footage: Footage, H: np.ndarray, K: np.ndarray, dist: np.ndarray, margin_mm: float = 1.5):
    """Raw-pixel masks (targets, H x W bool) of each reflectance target, shrunk by a margin."""
    half = footage.holder.target_size_mm / 2 - margin_mm
    return _rect_masks(footage, H, K, dist, [(t.centre_mm[0] - half, t.centre_mm[1] - half,
                                              t.centre_mm[0] + half, t.centre_mm[1] + half)
                                             for t in footage.holder.targets])


def exposure_regions(footage: Footage, H: np.ndarray, K: np.ndarray, dist: np.ndarray) -> list[np.ndarray]:
    """Flat raw-pixel indices of the uniform regions the exposure levels are compared on: the
    targets and tiles of bare frame. The frame has about 20 times the targets' area, which halves
    the error of the measured exposure factors (median 0.25 -> 0.09 %, worst 1.6 -> 0.66 %).
    Indices, not masks: 52 full-frame masks would cost 15 x the reading of a shot's values."""
    masks = target_mask(footage, H, K, dist) + _rect_masks(footage, H, K, dist, footage.holder.frame_tiles_mm())
    return [np.flatnonzero(m) for m in masks]


def _rect_masks(footage: Footage, H, K, dist, rects) -> list[np.ndarray]:
    """Raw-pixel masks of holder-frame rectangles (x0, y0, x1, y1) in mm: the pixels whose whole
    footprint (all four corners, through the lens distortion and H) lies inside. At a 75 degree
    view a pixel spans 1.6 mm of the holder; a mask by pixel centre took in pixels that were
    partly the frame, which read a bright target 2 % low."""
    h, w = footage.sensor.height, footage.sensor.width
    Hinv = np.linalg.inv(H)
    masks = []
    for x0, y0, x1, y1 in rects:
        corners = np.array([[x0, y1], [x1, y1], [x1, y0], [x0, y0]], dtype=np.float64)
        px = distort_pixels(cv2.perspectiveTransform(corners.reshape(-1, 1, 2), H).reshape(-1, 2), K, dist)
        m = np.zeros((h, w), bool)
        # the pixels around the rectangle's raw-pixel box (its edges bow a little with distortion)
        bx0, by0 = np.maximum(np.floor(px.min(axis=0)).astype(int) - 2, 0)
        bx1, by1 = np.minimum(np.ceil(px.max(axis=0)).astype(int) + 2, [w - 1, h - 1])
        if bx1 >= bx0 and by1 >= by0:
            gy, gx = np.mgrid[by0:by1 + 2, bx0:bx1 + 2]  # pixel corners: (x - 0.5, y - 0.5)
            pts = np.stack([gx.ravel() - 0.5, gy.ravel() - 0.5], 1).astype(np.float64)
            und = undistort_pixels(pts, K, dist)
            mm = cv2.perspectiveTransform(und.reshape(-1, 1, 2), Hinv).reshape(gy.shape + (2,))
            inside = (mm[..., 0] >= x0) & (mm[..., 0] <= x1) & (mm[..., 1] >= y0) & (mm[..., 1] <= y1)
            m[by0:by1 + 1, bx0:bx1 + 1] = inside[:-1, :-1] & inside[1:, :-1] & inside[:-1, 1:] & inside[1:, 1:]
        masks.append(m)
    return masks


def shading_function(flash_pos: np.ndarray, holder_R: np.ndarray, holder_t: np.ndarray, reference_m: float):
    """(X, Y) holder mm -> cos(theta_light) * falloff at those points (relative irradiance)."""
    def shade(X, Y):
        P = np.stack([X / 1000.0, Y / 1000.0, np.zeros_like(X)], 1) @ holder_R.T + holder_t
        v = flash_pos - P
        d2 = np.sum(v * v, axis=1)
        return np.clip(v @ holder_R[:, 2] / np.sqrt(d2), 0, None) * reference_m ** 2 / d2
    return shade


def locate_holder(footage: Footage, levels: list[np.ndarray], K: np.ndarray, dist: np.ndarray, H_guess: np.ndarray,
                  flash_pos: np.ndarray, holder_R=np.eye(3), holder_t=np.zeros(3), where: str = "") -> tuple:
    """Locate the holder in one shot's exposure bracket: (H holder mm -> undistorted px, ECC rho).

    The holder model is first aligned (ECC) to the undistorted HDR luminance; then the markers
    are fitted in the raw HDR mosaic itself (holder.MarkerModel), which takes out the pull that
    resampling the image puts on the alignment."""
    image = hdr_luminance(footage, levels)
    und = cv2.undistort(image.astype(np.float32), K, np.asarray(dist, float))
    shade = shading_function(flash_pos, holder_R, holder_t, footage.dome_radius_m)
    H, rho = align_holder(und, H_guess, footage.holder, shading=shade)
    if rho < MIN_ECC:
        raise CameraUnusable(where or footage.root, f"the holder's markers could not be located (image/model correlation "
                                                f"{rho:.2f} < {MIN_ECC}): holder out of view, or far from where "
                                                "the calibration predicts it")
    nominal = np.array([e.nominal_factor for e in footage.exposures])
    factors = measure_exposure_factors(levels, footage.sensor, exposure_regions(footage, H, K, dist), nominal)
    merged = merge_bracket(levels, footage.sensor, factors, footage.isos())
    H, _ = MarkerModel(merged.mosaic, merged.usable, H, K, dist, footage.holder, shading=shade,
                       pattern=footage.sensor.cfa).fit()
    return H, rho


def hdr_luminance(footage: Footage, levels: list[np.ndarray]) -> np.ndarray:
    nominal = np.array([e.nominal_factor for e in footage.exposures])
    merged = merge_bracket(levels, footage.sensor, nominal, footage.isos())
    rgb, _ = merged.demosaic()
    return rgb.mean(axis=2)


def locating_flash(footage: Footage) -> int:
    """The flash that lights the holder best (nearest the zenith): every camera locates the
    holder in its shot under that flash, where the frame and markers are brightest and evenly lit."""
    return int(np.argmax([np.asarray(f.position_m)[2] / np.linalg.norm(f.position_m) for f in footage.flashes]))


def calibrate_extrinsics(footage: Footage, cam: int, K: np.ndarray, dist: np.ndarray) -> dict:
    """Camera pose in the dome frame (holder at step 0), from its step-0 shot under the locating flash."""
    camera = footage.cameras[cam]
    light = locating_flash(footage)
    levels = read_bracket(footage, 0, light, cam)
    R_nom = np.array(camera.rotation)
    t_nom = -R_nom @ np.array(camera.position_m)
    where = str(footage.shot_path(0, light, cam, 0))
    H, rho = locate_holder(footage, levels, K, dist, holder_homography(K, R_nom, t_nom),
                           np.array(footage.flashes[light].position_m), where=where)
    R, t = pose_from_homography(H, K)
    return {"R": R.tolist(), "t_m": t.tolist(), "holder_ecc": rho}


# ----------------------------------------------------------------------------- radiometry


def target_readings(footage: Footage, levels: list[np.ndarray], regions: list[np.ndarray]):
    """Per region (N, 3) mean reference DN of the HDR-merged shot over its usable pixels of each
    colour (NaN where it has none), and the exposure factors used; `regions` are flat pixel
    indices (exposure_regions), where the exposure levels are also compared."""
    nominal = np.array([e.nominal_factor for e in footage.exposures])
    factors = measure_exposure_factors(levels, footage.sensor, regions, nominal)
    merged = merge_bracket(levels, footage.sensor, factors, footage.isos())
    h, w = merged.mosaic.shape
    from .hdr import bayer_masks
    colour = np.argmax(bayer_masks(h, w, footage.sensor.cfa), axis=0).ravel()
    values, usable = merged.mosaic.ravel(), merged.usable.ravel() > 0
    out = np.full((len(regions), 3), np.nan)
    for i, idx in enumerate(regions):
        # gathered once per region, split by colour (52 regions x 3 colours of whole-image
        # masks cost more than merging the shot)
        keep = idx[usable[idx]]
        counts = np.bincount(colour[keep], minlength=3)
        sums = np.bincount(colour[keep], weights=values[keep].astype(np.float64), minlength=3)
        out[i] = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return out, factors


BEAM_MEANING = ("per flash (a, bx, by): its output toward a dome-frame point (x, y) mm of the holder plane, "
                "relative to its output toward the sample centre, is exp(a (x^2 + y^2) + bx x + by y); fitted on the bare "
                "frame of every camera's step-0 shots (median over cameras)")
MIN_BEAM_TILES = 8  # frame tiles a shot needs for its own fit of the beam


def beam_pattern(coefficients, points_mm: np.ndarray) -> np.ndarray:
    """(...) exp(a (x^2 + y^2) + bx x + by y) at points (..., 2) mm: a flash's output off its
    axis (cos^n of the angle from an axis that meets the holder near the sample centre is this,
    to second order in the angle), 1 at the sample centre."""
    a, bx, by = coefficients
    x, y = points_mm[..., 0], points_mm[..., 1]
    return np.exp(a * (x * x + y * y) + bx * x + by * y)


def fit_beam(readings: np.ndarray, centres_mm: np.ndarray, shade: np.ndarray) -> np.ndarray:
    """(a, bx, by) of one shot's beam from the bare frame's tiles: (N, 3) reference DN, (N, 2)
    tile centres, (N,) cos * falloff there (the frame's albedo is even, so what is left of the
    luminance is the beam). NaN where too few tiles are readable."""
    lum = readings.mean(axis=1)
    ok = np.isfinite(lum) & (lum > 0) & (shade > 0)
    if ok.sum() < MIN_BEAM_TILES:
        return np.full(3, np.nan)
    x, y = centres_mm[ok, 0], centres_mm[ok, 1]
    A = np.stack([np.ones_like(x), x * x + y * y, x, y], 1)
    coef, *_ = np.linalg.lstsq(A, np.log(lum[ok] / shade[ok]), rcond=None)
    return coef[1:]


def radiometric_readings(footage: Footage, cam: int, cal: CameraCalibration, step: int = 0):
    """One camera's step-0 readings under every flash: (flashes, targets, 3) and (flashes,
    tiles, 3) mean reference DN of the reflectance targets and of the bare frame's tiles."""
    K, dist, R, t = cal.matrices()
    H = holder_homography(K, R, t)
    masks = target_mask(footage, H, K, dist)
    tiles = _rect_masks(footage, H, K, dist, footage.holder.frame_tiles_mm())
    regions = [np.flatnonzero(m) for m in masks + tiles]
    targets = np.zeros((len(footage.flashes), len(masks), 3))
    frame = np.zeros((len(footage.flashes), len(tiles), 3))
    for light in range(len(footage.flashes)):
        readings, _ = target_readings(footage, read_bracket(footage, step, light, cam), regions)
        targets[light], frame[light] = readings[:len(masks)], readings[len(masks):]
        if np.isfinite(targets[light]).all(axis=1).sum() < 2:
            raise TvbtfError(footage.shot_path(step, light, cam, 0), "fewer than two reflectance targets are readable")
    return targets, frame


def _dome_shading(footage: Footage, flash_pos: np.ndarray):
    """shading_function over the holder at step 0, which defines the dome frame."""
    return shading_function(flash_pos, np.eye(3), np.zeros(3), footage.dome_radius_m)


def flash_beams(footage: Footage, frame: dict, flash_positions: np.ndarray) -> np.ndarray:
    """(flashes, 3) beam pattern per flash: each camera's shot fitted on its own (fit_beam),
    then the median over cameras (a flash's beam is the same from every camera; the median
    keeps a camera that saw the frame badly from pulling it)."""
    tiles = np.array([((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in footage.holder.frame_tiles_mm()])
    if not len(tiles):
        return np.zeros((len(footage.flashes), 3))
    beams = np.zeros((len(footage.flashes), 3))
    for light in range(len(footage.flashes)):
        shade = _dome_shading(footage, flash_positions[light])(tiles[:, 0], tiles[:, 1])
        fits = np.array([fit_beam(readings[light], tiles, shade) for readings in frame.values()])
        fits = fits[np.isfinite(fits).all(axis=1)]
        beams[light] = np.median(fits, axis=0) if len(fits) else 0.0
    return beams


def radiometric_factors(footage: Footage, targets: np.ndarray, flash_positions: np.ndarray,
                        beams: np.ndarray | None = None) -> np.ndarray:
    """(flashes, 3) factors F so that a Lambertian of albedo a at the sample centre reads
    F * a * cos * falloff (times the flash's beam elsewhere), from one camera's target readings."""
    albedo = np.array([tg.albedo for tg in footage.holder.targets])
    centres = np.array([tg.centre_mm for tg in footage.holder.targets], dtype=np.float64)
    out = np.zeros((len(footage.flashes), 3))
    for light in range(len(footage.flashes)):
        g = albedo * _dome_shading(footage, flash_positions[light])(centres[:, 0], centres[:, 1])
        if beams is not None:
            g = g * beam_pattern(beams[light], centres)
        readings = targets[light]
        ok = np.isfinite(readings).all(axis=1)
        out[light] = (readings[ok] * g[ok, None]).sum(axis=0) / (g[ok] ** 2).sum()
    return out


def separable_factors(measured: np.ndarray) -> np.ndarray:
    """Fit the (cameras, flashes, 3) factor table by gain[camera] * output[flash] per channel.

    In logs the product is a two-way additive table: a median polish first (robust to a bad
    shot), then the pairs within SEPARABLE_OUTLIER_SIGMAS of it are refitted in least squares
    (row and column means, which average the readings' noise over 25-151 shots). Zero rows
    (refused cameras) stay zero; fewer than two cameras or flashes keep the table as measured."""
    good = (measured > 0).all(axis=(1, 2))
    if good.sum() < 2 or measured.shape[1] < 2:
        return measured.copy()
    L = np.log(measured[good])  # (cameras, flashes, 3)
    keep = np.ones(L.shape, bool)
    for robust in (True, False):
        a = np.zeros((L.shape[0], 1, 3))
        b = np.zeros((1, L.shape[1], 3))
        centre = np.nanmedian if robust else np.nanmean
        for _ in range(30):
            a = centre(np.where(keep, L - b, np.nan), axis=1)[:, None, :]
            b_prev, b = b, centre(np.where(keep, L - a, np.nan), axis=0)[None, :, :]
            if np.abs(b - b_prev).max() < 1e-10:
                break
        if robust:
            res = L - a - b
            scale = 1.4826 * np.median(np.abs(res), axis=(0, 1), keepdims=True)
            keep = np.abs(res) <= SEPARABLE_OUTLIER_SIGMAS * np.maximum(scale, 1e-6)
    out = np.zeros_like(measured)
    out[good] = np.exp(a + b)
    return out


def separable_residual(measured: np.ndarray, fitted: np.ndarray) -> dict:
    """How far the measured factors lie from the fitted ones (relative): the separable model's check."""
    good = (measured > 0).all(axis=(1, 2)) & (fitted > 0).all(axis=(1, 2))
    if not good.any():
        return {}
    r = measured[good] / fitted[good] - 1
    worst = np.unravel_index(np.argmax(np.abs(r)), r.shape)
    return {"measured_vs_factors_rel_rms": float(np.sqrt(np.mean(r ** 2))),
            "measured_vs_factors_rel_max": float(np.abs(r).max()),
            "measured_vs_factors_worst": {"camera": int(np.flatnonzero(good)[worst[0]]), "flash": int(worst[1])}}


# ----------------------------------------------------------------------------- driver


_FOOTAGE: Footage | None = None


def _init(root: str) -> None:
    global _FOOTAGE
    _FOOTAGE = load_footage(root)


def _geometric_task(cam: int):
    try:
        intr = calibrate_intrinsics(_FOOTAGE, cam)
        extr = calibrate_extrinsics(_FOOTAGE, cam, np.array(intr["K"]), np.array(intr["dist"]))
        return CameraCalibration(id=cam, **intr, **extr)
    except TvbtfError as e:
        return CameraCalibration(id=cam, K=[], dist=[], rms_px=None, poses_used=0, refused=str(e))


def _radiometric_task(args):
    cam, cal_dict = args
    return cam, radiometric_readings(_FOOTAGE, cam, CameraCalibration(**cal_dict))


def _map(fn, items, workers: int, root: str, progress=None, scheduler=None):
    results = []
    for r in run_tasks(fn, items, workers, _init, (root,), scheduler=scheduler):
        results.append(r)
        if progress:
            progress()
    return results


class CameraUnusable(TvbtfError):
    """A camera that cannot be used at a step although its files are sound (its holder not
    located, the camera not calibrated): it is refused on its own, unlike a bad file, which
    stops the run (or, with --skip-bad, is a skipped shot)."""


MAX_REFUSED_SHARE = 0.10  # a dataset survives this share of refused cameras (their views are interpolated)


def check_refused_share(refused: list[tuple[int, str]], cameras: int, where, what: str, no_limit: bool = False):
    """Refuse the dataset when more than MAX_REFUSED_SHARE of its cameras are refused (each
    one on its own is recorded, not fatal); the message names each camera and its reason."""
    if no_limit or len(refused) <= MAX_REFUSED_SHARE * cameras:
        return
    listed = "; ".join(f"camera {cam}: {reason}" for cam, reason in refused[:5])
    more = f"; and {len(refused) - 5} more" if len(refused) > 5 else ""
    raise TvbtfError(where, f"{len(refused)} of {cameras} cameras {what}, more than the "
                            f"{100 * MAX_REFUSED_SHARE:.0f} % a dataset may lose ({listed}{more}); "
                            "pass --skip-bad to go on without them")


def calibrate(footage_dir: str | os.PathLike, out: str | os.PathLike | None = None, workers: int = 0,
              skip_bad: bool = False, progress=None, per_pair: bool = False, scheduler=None) -> Calibration:
    """Calibrate the dome from its footage and write calibration.json (default: into the footage folder).

    per_pair keeps each (camera, flash) factor as its shot's targets give it, for a dome whose
    flashes differ in spectrum so much that gain x output does not describe it (the separable
    fit's residual, in calibration.json, says whether it does). scheduler: a dask.distributed
    address or Client whose workers see the footage at the same path."""
    footage = load_footage(footage_dir)
    root = str(footage.root.resolve())
    out = Path(out) if out else footage.root / CALIBRATION_NAME
    workers = worker_count(workers)
    n = len(footage.cameras)
    step = (lambda: progress(1)) if progress else None
    cams = _map(_geometric_task, list(range(n)), workers, root, step, scheduler)
    check_refused_share([(c.id, c.refused) for c in cams if c.refused], n, footage.root / "footage.json",
                        "could not be calibrated", skip_bad)
    flash_positions = np.array([f.position_m for f in footage.flashes], dtype=np.float64)
    for cam in cams:
        if not cam.refused:
            flash_positions[footage.cameras[cam.id].flash] = mounted_flash_position(footage, cam, flash_positions)
    radiometric = np.full((n, len(footage.flashes), 3), np.nan)
    good = [c for c in cams if not c.refused]
    readings = dict(_map(_radiometric_task, [(c.id, c.__dict__) for c in good], workers, root, step, scheduler))
    beams = flash_beams(footage, {cam: frame for cam, (_, frame) in readings.items()}, flash_positions)
    for cam, (targets, _) in readings.items():
        radiometric[cam] = radiometric_factors(footage, targets, flash_positions, beams)
    measured = np.nan_to_num(radiometric, nan=0.0)
    model = "per-pair" if per_pair else "separable"
    factors = measured if per_pair else separable_factors(measured)
    cal = Calibration(cams, factors, flash_positions, footage.dome_radius_m, f"tvbtf {__version__} calibrate",
                      measured, model, beams)
    cal.save(out)
    return cal


def mounted_flash_position(footage: Footage, cam: CameraCalibration, nominal: np.ndarray) -> np.ndarray:
    """Where the flash mounted with a calibrated camera sits: the calibrated pose carries the
    mount's stated offset (footage.json's flash_offset_m, in the camera's frame), a flash at the
    camera's own nominal position sits at the calibrated camera centre, and any other keeps its
    nominal position (it is not on this camera)."""
    nominal_cam = footage.cameras[cam.id]
    flash = nominal_cam.flash
    if nominal_cam.flash_offset_m is not None:
        return cam.centre() + np.array(cam.R).T @ np.asarray(nominal_cam.flash_offset_m)
    if np.allclose(footage.flashes[flash].position_m, nominal_cam.position_m, atol=1e-6):
        return cam.centre()
    return np.asarray(nominal[flash], dtype=np.float64)


def calibration_summary(cal: Calibration) -> dict:
    """The figures `tvbtf calibrate --json` prints (tvbtf.quality.evaluate.calibration_vs_truth adds
    the comparison with ground truth when the footage has it)."""
    good = [c for c in cal.cameras if not c.refused]
    summary = {
        "cameras": len(cal.cameras), "calibrated": len(good),
        "refused": [{"camera": c.id, "reason": c.refused} for c in cal.cameras if c.refused],
        "reprojection_rms_px_mean": float(np.mean([c.rms_px for c in good])) if good else None,
        "reprojection_rms_px_max": float(np.max([c.rms_px for c in good])) if good else None,
        "holder_ecc_min": float(np.min([c.holder_ecc for c in good])) if good else None,
        "radiometric_model": cal.model,
        **(separable_residual(cal.measured, cal.radiometric) if cal.measured is not None else {}),
    }
    return summary
