"""Accuracy against the simulator's ground truth: registration, markers, rectified HDR.

Figures (docs/rectified-format.md, "Accuracy"):
- Truth of a texel: the area average of the simulated appearance over the texel (what a camera
  measures of it), see texel_area_average.
- PSNR of one rectified image: 10 log10(peak^2 / MSE) over its unsaturated texels and RGB,
  peak = the ground-truth image's maximum; the median over images is reported.
- Relative error: |rectified - truth| / truth over unsaturated texel values with truth above
  1 % of the image's peak (below that, the ratio measures noise in the dark, not accuracy).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .footage import load_footage
from .geometry import project
from .images import read_rgba


def _rotation(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def registration_error_texels(footage_dir, steps: list[dict], resolution: int) -> float:
    """Max over steps and texel centres of |estimated - true| sample position, in texels."""
    from .rectify import texel_holder_points
    from .simulate import load_ground_truth

    footage = load_footage(footage_dir)
    t = load_ground_truth(footage_dir).truth
    q = texel_holder_points(footage, resolution).reshape(-1, 2)
    texel = footage.holder.sample_mm[0] / resolution
    worst = 0.0
    for s in steps:
        est = q @ _rotation(s["angle_deg"]).T + np.asarray(s["shift_mm"])
        true = q @ _rotation(t.sample_angle_deg[s["step"]]).T + np.asarray(t.sample_shift_mm[s["step"]])
        worst = max(worst, float(np.linalg.norm(est - true, axis=1).max() / texel))
    return worst


def marker_errors_px(footage_dir, index: dict) -> list[float]:
    """Per (step, camera): max distance of the located marker corners from their true position."""
    from .simulate import load_ground_truth

    footage = load_footage(footage_dir)
    gt = load_ground_truth(footage_dir)
    mm = np.concatenate([footage.holder.marker_corners_mm(m) for m in footage.holder.markers])
    out = []
    for rec in index["step_cameras"]:
        if not rec.get("marker_corners_px"):
            continue
        geo = gt.geometry(rec["step"])
        ct = gt.truth.cameras[rec["camera"]]
        world = np.concatenate([mm / 1000.0, np.zeros((len(mm), 1))], 1) @ geo.holder_R.T + geo.holder_t
        px = project(world, np.array(ct.R), np.array(ct.t), np.array(ct.K), np.array(ct.dist))
        out.append(float(np.linalg.norm(np.asarray(rec["marker_corners_px"]) - px, axis=1).max()))
    return out


def texel_area_average(texel_values: np.ndarray) -> np.ndarray:
    """The area average over each texel of the simulator's appearance, which is bilinear between
    the texel-centre values it stores: separable weights [1/8, 3/4, 1/8] (wrapping, the
    material tiles). A rectified texel measures this area average, not a point value."""
    w = (0.125, 0.75, 0.125)
    out = np.zeros_like(texel_values, dtype=np.float64)
    for dy, wy in zip((-1, 0, 1), w):
        for dx, wx in zip((-1, 0, 1), w):
            out += wy * wx * np.roll(texel_values, (dy, dx), axis=(0, 1))
    return out.astype(np.float32)


def image_errors(estimate: np.ndarray, valid: np.ndarray, truth: np.ndarray) -> tuple[float, np.ndarray]:
    """PSNR (dB) of one image and its relative errors (1-D) over valid texels."""
    peak = float(truth.max())
    ok = valid > 0.5
    if not ok.any() or peak <= 0:
        return float("nan"), np.zeros(0)
    diff = (estimate - truth)[ok]
    mse = float(np.mean(diff ** 2))
    psnr = 10 * np.log10(peak ** 2 / max(mse, 1e-30))
    t = truth[ok]
    bright = t > 0.01 * peak
    return psnr, (np.abs(diff[bright]) / t[bright]).ravel()


def rectified_vs_truth(rectified_dir, footage_dir, max_images: int = 4000, seed: int = 0) -> dict:
    """The rectify summary's `vs_ground_truth` figures (images sampled evenly if there are many)."""
    from .rectify import image_name, load_rectified
    from .simulate import load_ground_truth

    index = load_rectified(rectified_dir)
    gt = load_ground_truth(footage_dir)
    r = index["resolution"][0]
    result = {"marker_err_px_max": max(marker_errors_px(footage_dir, index), default=float("nan"))}
    if index["registration"]:
        result["registration_err_px_max"] = registration_error_texels(footage_dir, index["registration"], r)
    if gt.btf[0].shape[2] != r:
        result["note"] = f"ground truth is {gt.btf[0].shape[2]} texels per side, rectified {r}: images not compared"
        return result
    n_steps, n_views, n_lights = len(gt.btf), gt.btf[0].shape[0], gt.btf[0].shape[1]
    keys = [(s, v, l) for s in range(n_steps) for v in range(n_views) for l in range(n_lights)]
    if len(keys) > max_images:
        rng = np.random.default_rng(seed)
        keys = [keys[i] for i in sorted(rng.choice(len(keys), max_images, replace=False))]
    psnrs, rels, thetas, saturated = [], [], [], []
    root = Path(rectified_dir)
    for s, v, l in keys:
        path = root / image_name(s, v, l)
        if not path.is_file():
            continue
        img = read_rgba(path.read_bytes(), str(path))
        truth = texel_area_average(np.asarray(gt.btf[s][v, l]))
        psnr, rel = image_errors(img[:, :, :3], img[:, :, 3], truth)
        saturated.append(float((img[:, :, 3] < 0.5).mean()))
        if np.isfinite(psnr):
            psnrs.append(psnr)
            rels.append(rel)
            thetas.append(round(index["views_deg"][v][0], 1))
    all_rel = np.concatenate(rels) if rels else np.zeros(0)
    thetas = np.array(thetas)
    psnrs = np.array(psnrs)
    result.update({
        "images_compared": int(len(psnrs)),
        "psnr_db_median": float(np.median(psnrs)) if len(psnrs) else float("nan"),
        "psnr_db_p10": float(np.percentile(psnrs, 10)) if len(psnrs) else float("nan"),
        "rel_err_median": float(np.median(all_rel)) if all_rel.size else float("nan"),
        "rel_err_p90": float(np.percentile(all_rel, 90)) if all_rel.size else float("nan"),
        "saturated_texel_fraction": float(np.mean(saturated)) if saturated else 0.0,
        "psnr_db_median_by_view_theta": {str(t): float(np.median(psnrs[thetas == t])) for t in sorted(set(thetas))},
    })
    return result


def calibration_from_truth(footage_dir) -> "Calibration":
    """The calibration the simulator's ground truth implies (for error budgets): true intrinsics,
    poses relative to the holder at step 0, flash positions and radiometric factors."""
    from .calibrate import Calibration, CameraCalibration
    from .geometry import camera_centre
    from .simulate import ELECTRONS_WHITE, FULL_WELL, load_ground_truth

    footage = load_footage(footage_dir)
    gt = load_ground_truth(footage_dir)
    t = gt.truth
    geo = gt.geometry(0)
    cams, flashes = [], []
    for i, ct in enumerate(t.cameras):
        R = np.array(ct.R) @ geo.holder_R
        tv = np.array(ct.R) @ geo.holder_t + np.array(ct.t)
        cams.append(CameraCalibration(id=i, K=ct.K, dist=ct.dist, rms_px=0.0, poses_used=0, R=R.tolist(),
                                      t_m=tv.tolist(), holder_ecc=1.0))
    for p in t.flash_position_m:
        flashes.append(geo.holder_R.T @ (np.array(p) - geo.holder_t))
    dn = (footage.sensor.white_level - footage.sensor.black_level) / FULL_WELL
    rad = np.array([ELECTRONS_WHITE * np.array(ct.gain_rgb)[None, :] * np.array(t.flash_tint_rgb)
                    * np.array(t.flash_power)[:, None] * dn for ct in t.cameras])
    return Calibration(cams, rad, np.array(flashes), footage.dome_radius_m, "ground truth")
