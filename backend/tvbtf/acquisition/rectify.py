"""`tvbtf rectify` (and `tvbtf register`): raw shots to HDR images of the sample, in its frame
and in reflectance units: the input of compression (docs/rectified-format.md).

Per (step, camera):
- the holder is located in the step's shot under the flash nearest the zenith (ECC against
  the holder model, from where the calibration predicts it), which fixes the homography from
  the holder plane to the undistorted image for every shot of that camera and step (the
  holder does not move between flashes);
- per flash: the exposure bracket is measured on the reflectance targets and merged to HDR
  in the Bayer domain, demosaiced (gradient-corrected), and sampled (bilinear) at 4 x 4 points
  per texel, averaged, through
  texel -> (registration) -> holder mm -> homography -> lens distortion -> raw pixel, in one
  resampling; values are divided by the calibration's radiometric factor and the flash's
  falloff at each texel: a reflectance factor, as packages store.

Registration (`register`): after aging the sample lies slightly differently in the holder.
Frontal views of each step, rectified in the holder frame, are aligned to step 0 by ECC
(rotation + translation); the transform is folded into the texel sampling above, so every
step is in step 0's sample frame and interpolating between ages does not ghost.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np

from .. import __version__
from ..common.atomic import atomic_file, fsync_dir, read_dataset_index, write_text_atomic
from .calibrate import (
    CALIBRATION_NAME, Calibration, CameraUnusable, check_refused_share, distort_pixels, exposure_regions, load_calibration, load_calibration_of, locate_holder,
    read_bracket, target_mask,
)
from .footage import Footage, load_footage
from ..format.errors import TvbtfError
from .hdr import demosaic_float, measure_exposure_factors, merge_bracket
from .holder import holder_homography
from ..common.parallel import run_tasks, worker_count

RECTIFIED_NAME = "rectified.json"
REGISTRATION_NAME = "registration.json"
PROGRESS_DIR = ".rectify"
MIN_USABLE_FRACTION = 0.02  # below this, a shot's sample is clipped at every level nearly everywhere
TEXEL_SUPERSAMPLE = 4  # sub-samples per texel side: a texel value is the area average
# Image alignment between steps is trusted only where the two steps still look alike: when
# aging has re-textured the sample (bare steel to rust) ECC can lock onto a spurious shift,
# and the markers, which already put both steps in the holder's frame, are all there is.
MIN_REGISTRATION_CORRELATION = 0.6


# ----------------------------------------------------------------------------- geometry


def texel_holder_points(footage: Footage, resolution: int, transform: dict | None = None,
                        supersample: int = 1) -> np.ndarray:
    """(R * s, R * s, 2) holder-mm positions of texel (sub)sample points of step 0's sample frame.

    `transform` ({angle_deg, shift_mm}) maps step 0's sample frame into this step's holder frame
    (the registration); texel row 0 is the top (+y)."""
    size = footage.holder.sample_mm[0]
    n = resolution * supersample
    u = (np.arange(n) + 0.5) / n
    xs = -size / 2 + u * size
    ys = size / 2 - u * size
    X, Y = np.meshgrid(xs, ys)
    q = np.stack([X, Y], -1)
    if transform:
        a = np.radians(transform["angle_deg"])
        R2 = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        q = q @ R2.T + np.asarray(transform["shift_mm"])
    return q


def raw_pixel_map(points_mm: np.ndarray, H: np.ndarray, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps (x, y) float32 of raw pixel positions for holder-mm points (..., 2)."""
    shape = points_mm.shape[:-1]
    und = cv2.perspectiveTransform(points_mm.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    raw = distort_pixels(und, K, dist)
    return raw[:, 0].reshape(shape).astype(np.float32), raw[:, 1].reshape(shape).astype(np.float32)


def falloff_at(points_mm: np.ndarray, flash_pos: np.ndarray, reference_m: float) -> np.ndarray:
    """(...) reference_m^2 / |P - flash|^2 for holder-mm points, taking the holder frame as the
    dome frame (the holder moves by at most about a millimetre between steps: < 0.3 % here)."""
    P = np.concatenate([points_mm / 1000.0, np.zeros(points_mm.shape[:-1] + (1,))], -1)
    d2 = np.sum((P - flash_pos) ** 2, axis=-1)
    return reference_m ** 2 / d2


# ----------------------------------------------------------------------------- per shot


@dataclass
class StepCamera:
    """What rectifying one camera at one step needs, shared by its shots."""

    footage: Footage
    calibration: Calibration
    step: int
    cam: int
    H: np.ndarray  # holder mm -> undistorted pixels at this step
    rho: float
    # raw-pixel maps of the point sets asked for: every flash of this (step, camera) shares them
    _pixel_maps: dict = field(default_factory=dict, repr=False)

    @classmethod
    def locate(cls, footage: Footage, calibration: Calibration, step: int, cam: int) -> "StepCamera":
        c = calibration.cameras[cam]
        if c.refused:
            raise CameraUnusable(footage.root / CALIBRATION_NAME, f"camera {cam} was not calibrated: {c.refused}")
        K, dist, R, t = c.matrices()
        from .calibrate import locating_flash

        light = locating_flash(footage)
        H, rho = locate_holder(footage, read_bracket(footage, step, light, cam), K, dist, holder_homography(K, R, t),
                               calibration.flash_positions_m[light], where=str(footage.shot_path(step, light, cam, 0)))
        return cls(footage, calibration, step, cam, H, rho)

    @cached_property
    def target_masks(self) -> list[np.ndarray]:
        return target_mask(self.footage, self.H, self.K, self.dist)

    @cached_property
    def exposure_pixels(self) -> list[np.ndarray]:
        """The targets and the bare frame's tiles (flat raw-pixel indices), where the exposure
        levels are compared."""
        return exposure_regions(self.footage, self.H, self.K, self.dist)

    @property
    def K(self):
        return np.array(self.calibration.cameras[self.cam].K)

    @property
    def dist(self):
        return np.array(self.calibration.cameras[self.cam].dist)

    def marker_corners_px(self) -> np.ndarray:
        """(16, 2) raw-pixel positions of the four markers' corners (ArUco order, marker by marker)."""
        mm = np.concatenate([self.footage.holder.marker_corners_mm(m) for m in self.footage.holder.markers])
        und = cv2.perspectiveTransform(mm.reshape(-1, 1, 2), self.H).reshape(-1, 2)
        return distort_pixels(und, self.K, self.dist)

    def _targets_clipped(self, levels, masks) -> bool:
        from .hdr import clip_threshold

        clip = clip_threshold(self.footage.sensor)
        region = np.any(masks, axis=0)
        return bool(region.any() and (levels[0][region] >= clip).mean() > 0.5)

    def rectify(self, light: int, points_mm: np.ndarray, skip_bad: bool = False, supersample: int = 1):
        """(R, R, 3) reflectance factor, (R, R) validity and exposure factors for one flash, or
        None (with the reason) when skip_bad and the shot is unusable. `points_mm` are the texel
        (sub)sample positions; with `supersample` s > 1 they are s x s per texel, averaged."""
        f = self.footage
        levels = read_bracket(f, self.step, light, self.cam)
        masks = self.target_masks
        nominal = np.array([e.nominal_factor for e in f.exposures])
        factors = measure_exposure_factors(levels, f.sensor, self.exposure_pixels, nominal)
        merged = merge_bracket(levels, f.sensor, factors, f.isos())
        rgb, valid = merged.demosaic(sharp=True)
        if (merged.usable < 1).any():
            # where every level clipped, the darkest level's value (what the sensor saturated
            # at) is a lower bound: the A = 0 texels carry it, not the usable neighbours' mean
            bound, _ = demosaic_float(merged.mosaic, None, merged.pattern)
            rgb = np.where(valid < 1, np.maximum(rgb, bound), rgb)
        key = (points_mm.shape, points_mm.tobytes())
        if key not in self._pixel_maps:
            self._pixel_maps[key] = raw_pixel_map(points_mm, self.H, self.K, self.dist)
        mx, my = self._pixel_maps[key]
        sampled = np.stack([cv2.remap(rgb[:, :, c], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                            for c in range(3)], -1)
        ok = np.stack([cv2.remap(valid[:, :, c], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                       for c in range(3)], -1).min(axis=-1)
        falloff = falloff_at(points_mm, self.calibration.flash_positions_m[light], self.calibration.reference_distance_m)
        falloff = falloff * self.calibration.beam_at(light, points_mm)
        sampled = sampled / falloff[..., None]
        if supersample > 1:
            # a texel is the average of the surface it covers: box-filter the sub-texel samples
            r = sampled.shape[0] // supersample
            sampled = sampled.reshape(r, supersample, r, supersample, 3).mean(axis=(1, 3))
            ok = ok.reshape(r, supersample, r, supersample).min(axis=(1, 3))
            points_mm = points_mm.reshape(r, supersample, r, supersample, 2).mean(axis=(1, 3))
        usable = ok > 0.999
        if usable.mean() < MIN_USABLE_FRACTION and self._targets_clipped(levels, masks):
            # The whole picture is white: a faulty shot. (A glossy sample alone can saturate every
            # level in a mirror geometry; its texels are then kept, marked as saturated.)
            problem = (f"is clipped at every exposure level over {100 * (1 - usable.mean()):.0f} % of the sample "
                       "and on the reflectance targets")
            if skip_bad:
                return None, problem
            raise TvbtfError(f.shot_path(self.step, light, self.cam, 0), problem)
        F = self.calibration.radiometric[self.cam, light]
        if not (F > 0).all():
            raise TvbtfError(f.root / CALIBRATION_NAME, f"camera {self.cam}, flash {light}: no radiometric factor")
        value = sampled / F
        return (value.astype(np.float32), usable.astype(np.float32), factors), ""


# ----------------------------------------------------------------------------- registration


def frontal_camera(footage: Footage) -> int:
    return int(np.argmin([c.direction_deg[0] for c in footage.cameras]))


def frontal_views(footage: Footage, calibration: Calibration, step: int, resolution: int) -> np.ndarray:
    """(flashes, 2R, 2R) log luminance of the frontal camera's view of the sample window under
    every flash, in the holder frame (no registration), at twice the texel resolution."""
    cam = frontal_camera(footage)
    sc = StepCamera.locate(footage, calibration, step, cam)
    points = texel_holder_points(footage, resolution * 2)
    out = []
    for light in range(len(footage.flashes)):
        (value, _, _), _ = sc.rectify(light, points)
        out.append(np.log(np.maximum(value.mean(axis=2), 1e-4)))
    return np.array(out, dtype=np.float32)


def _highpass(img: np.ndarray) -> np.ndarray:
    return (img - cv2.GaussianBlur(img, (0, 0), 3.0)).astype(np.float32)


def _combined_reference(a: np.ndarray, b: np.ndarray, mask: np.ndarray, count: int = 6):
    """Choose the flashes under which two steps look most alike (the sample's lasting texture,
    not its aging, dominates) and combine their high-passed, normalised views."""
    scores = []
    for k in range(len(a)):
        x, y = _highpass(a[k])[mask > 0], _highpass(b[k])[mask > 0]
        scores.append(float(np.corrcoef(x, y)[0, 1]) if x.std() > 0 and y.std() > 0 else -1.0)
    best = np.argsort(scores)[::-1][:count]

    def combine(stack):
        acc = np.zeros(stack.shape[1:], np.float32)
        for k in best:
            h = _highpass(stack[k])
            acc += h / max(float(h[mask > 0].std()), 1e-9)
        return acc

    return combine(a), combine(b), [int(k) for k in best], [scores[k] for k in best]


def _correlation(ref: np.ndarray, img: np.ndarray, W: np.ndarray, mask: np.ndarray) -> float:
    warped = cv2.warpAffine(img, W, ref.shape[::-1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    return float(np.corrcoef(ref[mask > 0], warped[mask > 0])[0, 1])


def _ecc_euclidean(ref: np.ndarray, img: np.ndarray, mask: np.ndarray):
    """ECC translation, then rotation + translation (pixel units); then once more without the
    pixels that changed with aging (new rust, a new scratch), kept if it explains the images
    better. Returns (correlation over `mask` after the warp, warp)."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 300, 1e-7)
    W = np.eye(2, 3, dtype=np.float32)
    _, W = cv2.findTransformECC(ref, img, W, cv2.MOTION_TRANSLATION, criteria, mask, 3)
    _, W = cv2.findTransformECC(ref, img, W, cv2.MOTION_EUCLIDEAN, criteria, mask, 3)
    rho = _correlation(ref, img, W, mask)
    warped = cv2.warpAffine(img, W, ref.shape[::-1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    a = (ref - ref[mask > 0].mean()) / max(ref[mask > 0].std(), 1e-9)
    b = (warped - warped[mask > 0].mean()) / max(warped[mask > 0].std(), 1e-9)
    resid = np.abs(a - b)
    keep = (mask > 0) & (resid < np.percentile(resid[mask > 0], 80))
    try:
        _, W2 = cv2.findTransformECC(ref, img, W.copy(), cv2.MOTION_EUCLIDEAN, criteria, keep.astype(np.uint8), 3)
        rho2 = _correlation(ref, img, W2, mask)
        if rho2 > rho:
            rho, W = rho2, W2
    except cv2.error:
        pass
    return rho, W


_FRONTAL: dict = {}


def _frontal_init(footage_dir: str, calibration_path: str, resolution: int) -> None:
    footage = load_footage(footage_dir)
    _FRONTAL.update(footage=footage, calibration=load_calibration_of(footage, calibration_path), resolution=resolution)


def _frontal_task(step: int) -> np.ndarray:
    return frontal_views(_FRONTAL["footage"], _FRONTAL["calibration"], step, _FRONTAL["resolution"])


def register_steps(footage_dir: str | os.PathLike, calibration_path=None, resolution: int = 64,
                   out: str | os.PathLike | None = None, workers: int = 0, scheduler=None) -> dict:
    """Align every step's sample to step 0 (rotation + shift in the holder plane); writes registration.json.

    Neighbouring steps look most alike, so each step is aligned to the one before and the
    transforms are chained back to step 0. The frontal views (the frontal camera's shots under
    every flash, the costly part) are made one step per task, in `workers` processes or on the
    dask.distributed `scheduler`; the alignment itself runs here."""
    footage = load_footage(footage_dir)
    calibration_path = Path(calibration_path or footage.root / CALIBRATION_NAME)
    load_calibration_of(footage, calibration_path)  # a bad file is named before any task starts
    size = footage.holder.sample_mm[0]
    per_step = run_tasks(_frontal_task, range(len(footage.steps)), min(worker_count(workers), len(footage.steps)),
                         _frontal_init, (str(footage.root.resolve()), str(calibration_path.resolve()), resolution),
                         scheduler=scheduler)
    views = [next(per_step)]
    n = views[0].shape[1]
    mm_per_px = size / n
    # pixel (x, y) <-> holder mm (x * d + m0x, -y * d + m0y): the pixel-to-mm map M, m0
    M = np.diag([mm_per_px, -mm_per_px])
    m0 = np.array([-size / 2 + 0.5 * mm_per_px, size / 2 - 0.5 * mm_per_px])
    mask = np.zeros((n, n), np.uint8)
    border = max(2, n // 16)
    mask[border:-border, border:-border] = 1  # near the window's edge the frame shows through
    steps = [{"step": 0, "angle_deg": 0.0, "shift_mm": [0.0, 0.0], "ecc": 1.0}]
    chain = np.eye(3)  # step-0 pixels -> step-s pixels
    for s in range(1, len(footage.steps)):
        views.append(next(per_step))
        ref, img, lights, scores = _combined_reference(views[s - 1], views[s], mask)
        identity = float(np.corrcoef(ref[mask > 0], img[mask > 0])[0, 1])
        try:
            rho, W = _ecc_euclidean(ref, img, mask)
            angle_px = float(np.degrees(np.arctan2(W[1, 0], W[0, 0])))
            moved = float(np.hypot(W[0, 2], W[1, 2])) * mm_per_px
            accepted = (rho >= MIN_REGISTRATION_CORRELATION and rho >= identity
                        and abs(angle_px) <= 2.0 and moved <= 2.0)
        except cv2.error:
            rho, accepted = identity, False
        if not accepted:
            # The appearance changed too much to tell a small move from aging (or nothing moved):
            # trust the markers, which already put both steps in the holder's frame.
            W = np.eye(2, 3, dtype=np.float32)
        chain = np.vstack([W, [0, 0, 1]]) @ chain
        A, b = chain[:2, :2], chain[:2, 2]
        # holder-mm transform p = R q + shift equivalent to the pixel transform x' = A x + b
        R = M @ A @ np.linalg.inv(M)
        shift = m0 - R @ m0 + M @ b
        angle = float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
        steps.append({"step": s, "angle_deg": angle, "shift_mm": shift.tolist(), "ecc": rho,
                      "ecc_at_identity": identity, "image_alignment_used": bool(accepted),
                      "lights": lights, "light_agreement": scores})
    per_step.close()  # ends the worker pool (every step's views are in)
    doc = {"format": "tvbtf-registration", "format_version": 1, "generator": f"tvbtf {__version__} register",
           "reference": "step 0", "frontal_camera": frontal_camera(footage),
           "meaning": "per step: holder-mm position of a step-0 sample point = rotate(point, angle_deg) + shift_mm",
           "steps": steps}
    out = Path(out) if out else footage.root / REGISTRATION_NAME
    with atomic_file(out, overwrite=True) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def load_registration(path: Path, steps: int) -> list[dict]:
    if not path.is_file():
        raise TvbtfError(path, "is missing: run `tvbtf register` first (or pass --no-register)")
    doc = json.loads(path.read_text())
    if doc.get("format") != "tvbtf-registration" or len(doc.get("steps", [])) != steps:
        raise TvbtfError(path, f"is not a registration of this footage's {steps} steps")
    return doc["steps"]


# ----------------------------------------------------------------------------- driver


_STATE: dict = {}


def _init(footage_dir: str, calibration_path: str, registration: list | None, out: str, resolution: int,
          skip_bad: bool) -> None:
    _STATE.update(footage=load_footage(footage_dir), calibration=load_calibration(calibration_path),
                  registration=registration, out=Path(out), resolution=resolution, skip_bad=skip_bad)


def image_name(step: int, cam: int, light: int) -> str:
    return f"S{step:02d}/V{cam:03d}/L{light:03d}.exr"


def _task(task: tuple) -> dict:
    step, cam = task
    f: Footage = _STATE["footage"]
    out: Path = _STATE["out"]
    skip_bad = _STATE["skip_bad"]
    record = {"step": step, "camera": cam, "skipped": [], "done": 0}
    try:
        sc = StepCamera.locate(f, _STATE["calibration"], step, cam)
    except TvbtfError as e:
        if not isinstance(e, CameraUnusable):  # a bad file: the run stops, or the shots are skipped
            if not skip_bad:
                raise
            record["skipped"] = [{"light": l, "reason": str(e)} for l in range(len(f.flashes))]
            return record
        # a camera that cannot be placed is refused on its own (its views are interpolated
        # from the other cameras' in assemble); the run fails only past MAX_REFUSED_SHARE
        record["refused"] = str(e)
        return _save_record(out, record)
    reg = _STATE["registration"][step] if _STATE["registration"] else None
    points = texel_holder_points(f, _STATE["resolution"], reg, supersample=TEXEL_SUPERSAMPLE)
    record.update(ecc=sc.rho, marker_corners_px=sc.marker_corners_px().tolist(), factors={})
    from ..common.images import write_rgba

    for light in range(len(f.flashes)):
        try:
            result, problem = sc.rectify(light, points, skip_bad, supersample=TEXEL_SUPERSAMPLE)
        except TvbtfError as e:
            if not skip_bad:
                raise
            result, problem = None, str(e)
        if result is None:
            record["skipped"].append({"light": light, "reason": problem})
            continue
        value, usable, factors = result
        path = out / image_name(step, cam, light)
        path.parent.mkdir(parents=True, exist_ok=True)
        # a unique temporary name: a worker orphaned by a killed run may still write this shot
        with atomic_file(path, overwrite=True, sync_dir=False) as tmp:
            write_rgba(tmp, np.concatenate([value, usable[..., None]], -1))
        record["factors"][light] = factors.tolist()
        record.setdefault("clipped", {})[light] = int((usable < 0.5).sum())  # texels clipped at every level
        record["done"] += 1
    # the images' renames are made durable together (one folder per step and camera), before
    # the record that tells a resumed run they are done
    fsync_dir((out / image_name(step, cam, 0)).parent)
    return _save_record(out, record)


def _save_record(out: Path, record: dict) -> dict:
    """A (step, camera) task's record, written once its images are in place (resume reads it)."""
    done = out / PROGRESS_DIR / f"S{record['step']:02d}_C{record['camera']:03d}.json"
    with atomic_file(done, overwrite=True) as tmp:
        tmp.write_text(json.dumps(record))
    return record


def rectify(footage_dir: str | os.PathLike, out: str | os.PathLike, resolution: int = 64,
            calibration_path=None, registration_path=None, register: bool = True, workers: int = 0,
            skip_bad: bool = False, progress=None, scheduler=None) -> dict:
    """Rectify every shot of the footage into `out` (resumable); returns the index written to rectified.json."""
    footage = load_footage(footage_dir)
    out = Path(out)
    calibration_path = Path(calibration_path or footage.root / CALIBRATION_NAME)
    calibration = load_calibration_of(footage, calibration_path)
    n_cams = len(footage.cameras)
    check_refused_share([(c.id, c.refused) for c in calibration.cameras if c.refused], n_cams, calibration_path,
                        "were refused in calibration", skip_bad)
    registration = None
    if register:
        registration = load_registration(Path(registration_path or footage.root / REGISTRATION_NAME), len(footage.steps))
    if (out / RECTIFIED_NAME).exists():
        raise TvbtfError(out, "already holds a finished rectification; remove it or choose another folder")
    if out.exists() and any(out.iterdir()) and not (out / PROGRESS_DIR).is_dir():
        raise TvbtfError(out, "exists and is not an unfinished rectification; choose an empty or new folder")
    if not skip_bad:
        _check_shots_present(footage)
    (out / PROGRESS_DIR).mkdir(parents=True, exist_ok=True)
    settings = {"resolution": resolution, "register": register, "footage": str(Path(footage_dir).resolve())}
    marker = out / PROGRESS_DIR / "settings.json"
    if marker.exists() and json.loads(marker.read_text()) != settings:
        raise TvbtfError(out, "holds an unfinished rectification with other settings; remove it or use the same settings")
    write_text_atomic(marker, json.dumps(settings))
    tasks = [(s, c) for s in range(len(footage.steps)) for c in range(n_cams)]
    records = {}
    todo = []
    for t in tasks:
        done = out / PROGRESS_DIR / f"S{t[0]:02d}_C{t[1]:03d}.json"
        if done.exists():
            records[t] = json.loads(done.read_text())
        else:
            todo.append(t)
    if progress:
        progress(len(records), len(tasks))
    for rec in run_tasks(_task, todo, worker_count(workers), _init,
                         (str(footage.root.resolve()), str(calibration_path.resolve()), registration, str(out.resolve()),
                          resolution, skip_bad),
                         scheduler=scheduler):
        records[(rec["step"], rec["camera"])] = rec
        if progress:
            progress(len(records), len(tasks))
    index = _index(footage, resolution, registration, [records[t] for t in tasks])
    index["footage"] = str(footage.root.resolve())
    check_refused_share([(r["camera"], r["reason"]) for r in index["refused_cameras"]], n_cams, out,
                        "could not be used", skip_bad)
    with atomic_file(out / RECTIFIED_NAME, overwrite=True) as tmp:
        tmp.write_text(json.dumps(index, indent=1) + "\n")
    return index


def _check_shots_present(footage: Footage) -> None:
    """Refuse footage with a missing or empty shot before any work (a stat per shot, about a
    second for a whole 151-camera step), not hours into a run when that shot's turn comes."""
    for s in range(len(footage.steps)):
        for light in range(len(footage.flashes)):
            for cam in range(len(footage.cameras)):
                for e in range(len(footage.exposures)):
                    path = footage.shot_path(s, light, cam, e)
                    try:
                        size = path.stat().st_size
                    except FileNotFoundError:
                        raise TvbtfError(path, "is missing (pass --skip-bad to rectify the other shots and "
                                               "record it in the report)") from None
                    if size == 0:
                        raise TvbtfError(path, "is empty (0 bytes)")


def _index(footage: Footage, resolution: int, registration, records: list[dict]) -> dict:
    from ..common.directions import spherical_to_vectors

    views = np.array([c.direction_deg for c in footage.cameras])
    lights = []
    for fl in footage.flashes:
        p = np.asarray(fl.position_m)
        lights.append([float(np.degrees(np.arccos(p[2] / np.linalg.norm(p)))), float(np.degrees(np.arctan2(p[1], p[0])) % 360)])
    lights = np.array(lights)
    refused = {}
    for r in records:  # a camera refused at any step is left out of every step (one view set per package)
        if r.get("refused"):
            refused.setdefault(r["camera"], {"camera": r["camera"], "steps": [], "reason": r["refused"]})
            refused[r["camera"]]["steps"].append(r["step"])
    skipped = [{"step": r["step"], "camera": r["camera"], **s} for r in records for s in r["skipped"]
               if r["camera"] not in refused]
    return {
        "format": "tvbtf-rectified", "format_version": 1, "generator": f"tvbtf {__version__} rectify",
        "resolution": [resolution, resolution], "size_mm": list(footage.holder.sample_mm),
        "value": "reflectance factor (cosine of the light's polar angle included), linear camera RGB after white balance",
        "image_pattern": "S{step:02d}/V{view:03d}/L{light:03d}.exr",
        "channels": "R, G, B reflectance factor; A = 1 where every exposure level was not clipped, else 0",
        "views_deg": views.tolist(), "views": spherical_to_vectors(views[:, 0], views[:, 1]).tolist(),
        "lights_deg": lights.tolist(), "lights": spherical_to_vectors(lights[:, 0], lights[:, 1]).tolist(),
        "time": {"unit": footage.time_unit, "steps": [{"age": s.age, "label": s.label} for s in footage.steps]},
        "registration": registration or [],
        "shots": {"total": len(footage.steps) * len(footage.cameras) * len(footage.flashes),
                  "done": sum(r["done"] for r in records), "skipped": len(skipped)},
        "skipped": skipped,
        "refused_cameras": [refused[c] for c in sorted(refused)],
        "clipped": _clipped_summary(records, resolution * resolution),
        "step_cameras": [{k: r.get(k) for k in ("step", "camera", "ecc", "marker_corners_px")} for r in records],
        "exposure_factors": {f"{r['step']},{r['camera']}": r.get("factors", {}) for r in records},
    }


def _clipped_summary(records: list[dict], texels: int, worst: int = 5) -> dict:
    """The share of (texel, view, light) samples clipped at every exposure level (their
    images' A = 0: not measurements), and the shots where the most texels are."""
    shots = [(r["step"], r["camera"], int(light), n) for r in records for light, n in r.get("clipped", {}).items()]
    total = sum(n for *_, n in shots)
    top = sorted((s for s in shots if s[3] > 0), key=lambda s: (-s[3], s[:3]))[:worst]
    return {"share": total / max(1, len(shots) * texels), "samples": total,
            "shots_with_clipping": sum(1 for s in shots if s[3] > 0),
            "worst": [{"step": s, "view": c, "light": l, "share": n / texels} for s, c, l, n in top]}


def load_rectified(folder: str | os.PathLike) -> dict:
    return read_dataset_index(folder, RECTIFIED_NAME, "rectified", "rectified dataset",
                              "not a rectified dataset, or its rectification did not finish")
