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

from ..acquisition.footage import load_footage
from ..acquisition.geometry import project
from ..common.images import read_rgba
from ..format.errors import TvbtfError


def _rotation(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def registration_error_texels(footage_dir, steps: list[dict], resolution: int) -> float:
    """Max over steps and texel centres of |estimated - true| sample position, in texels."""
    from ..acquisition.rectify import texel_holder_points
    from ..simulation.simulate import load_ground_truth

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
    from ..simulation.simulate import load_ground_truth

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


def area_average_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) weights: the mean over each of n_out equal cells of [0, 1) of the periodic
    piecewise-linear function through n_in values at the centres (i + 0.5) / n_in. With
    n_out == n_in each row is [1/8, 3/4, 1/8] about its texel (texel_area_average)."""
    h = 1.0 / n_in
    centres = (np.arange(n_in) + 0.5) * h

    def hat_integral(t):  # integral of the unit hat max(0, 1 - |x| / h) from -inf to t, over h
        t = np.clip(t, -h, h)
        return np.where(t < 0, (t + h) ** 2, 2 * h * h - (h - t) ** 2) / (2 * h * h)

    lo = np.arange(n_out)[:, None] / n_out
    hi = lo + 1.0 / n_out
    w = np.zeros((n_out, n_in))
    for shift in (-1.0, 0.0, 1.0):  # the material tiles: the hats wrap around
        c = centres[None, :] + shift
        w += hat_integral(hi - c) - hat_integral(lo - c)
    return w * h * n_out


def texel_area_average_at(texel_values: np.ndarray, height: int, width: int) -> np.ndarray:
    """texel_area_average on another texel grid over the same sample: (R, R, ...) centre values
    of the bilinear appearance -> (height, width, ...) area averages (a package processed at
    another resolution than the simulation's)."""
    wy = area_average_weights(texel_values.shape[0], height)
    wx = area_average_weights(texel_values.shape[1], width)
    out = np.einsum("yi,ij...,xj->yx...", wy, np.asarray(texel_values, np.float64), wx)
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
    from ..acquisition.rectify import image_name, load_rectified
    from ..simulation.simulate import load_ground_truth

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
    from ..acquisition.calibrate import Calibration, CameraCalibration
    from ..acquisition.geometry import camera_centre
    from ..simulation.simulate import ELECTRONS_WHITE, FULL_WELL, load_ground_truth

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
    beams = None
    if t.flash_axis and t.beam_exponent > 0:
        # the true beam in the calibration's model, fitted over the holder: the factor is the
        # output toward the sample centre, the coefficients the shape around it
        half = footage.holder.extent_mm / 2
        gx, gy = np.meshgrid(np.linspace(-half, half, 15), np.linspace(-half, half, 15))
        grid = np.stack([gx.ravel(), gy.ravel()], 1)
        true = true_beams(t, geo, np.vstack([[0.0, 0.0], grid]))
        rad = rad * true[None, :, :1]
        A = np.stack([grid[:, 0] ** 2 + grid[:, 1] ** 2, grid[:, 0], grid[:, 1]], 1)
        beams = np.linalg.lstsq(A, np.log(true[:, 1:] / true[:, :1]).T, rcond=None)[0].T
    return Calibration(cams, rad, np.array(flashes), footage.dome_radius_m, "ground truth", flash_beam=beams)


# ----------------------------------------------------------------------------- packages


def true_beams(t, geo, points_mm: np.ndarray) -> np.ndarray:
    """(flashes, N) the true flashes' relative output toward dome-frame holder points (N, 2) mm
    (cos^n off each flash's axis; ones where the simulator had no beam pattern)."""
    from ..simulation.simulate import flash_beam

    true_flash = (np.asarray(t.flash_position_m) - np.asarray(geo.holder_t)) @ np.asarray(geo.holder_R)
    out = np.ones((len(true_flash), len(points_mm)))
    if t.flash_axis and t.beam_exponent > 0:
        points = np.concatenate([points_mm / 1000.0, np.zeros((len(points_mm), 1))], 1)
        for light, (p, axis) in enumerate(zip(true_flash, np.asarray(t.flash_axis) @ np.asarray(geo.holder_R))):
            to_flash = p - points
            out[light] = flash_beam(to_flash, np.linalg.norm(to_flash, axis=1), axis, t.beam_exponent)
    return out


def calibration_vs_truth(cal: "Calibration", footage_dir) -> dict:
    """Calibration against the simulator's truth.

    radiometric_rel_err_*: what the factors promise, a Lambertian of albedo a on the sample
    reading a, checked: factor x cos x falloff from the calibrated flash position against the
    true flash's output x cos x falloff, over a 5 x 5 grid of the sample window, per camera,
    flash and channel. radiometric_factor_rel_err_*: the bare factor against the true gain x
    output toward the sample centre; it also carries the flash's distance error (2 x the focal
    length's, and the mount's), which the falloff term takes back on the sample. The true
    reading includes the flash's beam pattern where the simulator has one.
    flash_position_err_mm_max: calibrated against true flash positions (the dome frame)."""
    from ..acquisition.calibrate import shading_function
    from ..acquisition.geometry import camera_centre
    from ..simulation.simulate import ELECTRONS_WHITE, FULL_WELL, load_ground_truth

    footage = load_footage(footage_dir)
    gt = load_ground_truth(footage_dir)
    t = gt.truth
    geo = gt.geometry(0)
    f_err, pp_err, rot_err, pos_err, rad_err, read_err = [], [], [], [], [], []
    dn_per_e = (footage.sensor.white_level - footage.sensor.black_level) / FULL_WELL
    # true flash positions in the dome frame (the holder's at step 0)
    true_flash = (np.asarray(t.flash_position_m) - np.asarray(geo.holder_t)) @ np.asarray(geo.holder_R)
    half = np.asarray(footage.holder.sample_mm) / 2
    gx, gy = np.meshgrid(np.linspace(-half[0], half[0], 5), np.linspace(-half[1], half[1], 5))
    eye = np.eye(3), np.zeros(3)
    shade = np.array([[shading_function(p, *eye, cal.reference_distance_m)(gx.ravel(), gy.ravel())
                       for p in positions] for positions in (cal.flash_positions_m, true_flash)])
    grid = np.stack([gx.ravel(), gy.ravel()], 1)
    shade[0] *= np.array([cal.beam_at(light, grid) for light in range(len(true_flash))])
    beams = true_beams(t, geo, np.vstack([[0.0, 0.0], grid]))  # the sample centre first
    centre_beam = beams[:, :1]
    shade[1] *= beams[:, 1:] / centre_beam
    flash_err = np.linalg.norm(np.asarray(cal.flash_positions_m) - true_flash, axis=1) * 1000
    for c in cal.cameras:
        if c.refused:
            continue
        ct = t.cameras[c.id]
        K, Kt = np.array(c.K), np.array(ct.K)
        f_err.append(abs(K[0, 0] / Kt[0, 0] - 1))
        pp_err.append(float(np.abs(K[:2, 2] - Kt[:2, 2]).max()))
        # true pose relative to the holder at step 0
        Rt = np.array(ct.R) @ geo.holder_R
        tt = np.array(ct.R) @ geo.holder_t + np.array(ct.t)
        R = np.array(c.R)
        rot_err.append(float(np.degrees(np.arccos(np.clip((np.trace(R.T @ Rt) - 1) / 2, -1, 1)))))
        pos_err.append(float(np.linalg.norm(camera_centre(R, c.t_m) - camera_centre(Rt, tt)) * 1000))
        # the true output toward the sample centre, which is what a factor is (calibration.json)
        true_f = (ELECTRONS_WHITE * np.array(ct.gain_rgb)[None, :] * np.array(t.flash_tint_rgb)
                  * np.array(t.flash_power)[:, None] * dn_per_e) * centre_beam
        rad_err.extend(np.abs(cal.radiometric[c.id] / true_f - 1).ravel().tolist())
        ratio = (cal.radiometric[c.id][:, None, :] * shade[0][:, :, None]) / (true_f[:, None, :] * shade[1][:, :, None])
        read_err.extend(np.abs(ratio - 1).max(axis=1).ravel().tolist())
    return {"focal_rel_err_max": max(f_err), "principal_point_err_px_max": max(pp_err),
            "rotation_err_deg_max": max(rot_err), "position_err_mm_max": max(pos_err),
            "flash_position_err_mm_max": float(flash_err.max()),
            "radiometric_rel_err_max": max(read_err), "radiometric_rel_err_median": float(np.median(read_err)),
            "radiometric_factor_rel_err_max": max(rad_err),
            "radiometric_factor_rel_err_median": float(np.median(rad_err))}


def _reference(reference_dir, manifest, option: str = "--reference"):
    """A callable (step, view) -> ((L, H, W, 3) values, (L, H, W) validity) over all lights at
    the package's texel grid, the kind of reference, and the footage folder (for the raw byte
    count). A reference of other steps or directions than the package's is refused; ground truth
    at another resolution is area-averaged onto the package's texels, a rectified dataset at
    another resolution is refused (its texels are measurements, not a model to resample)."""
    from ..acquisition.rectify import RECTIFIED_NAME, image_name, load_rectified
    from ..simulation.simulate import load_ground_truth

    ref = Path(reference_dir)
    W, H = manifest.width, manifest.height
    shape = len(manifest.steps), len(manifest.views), len(manifest.lights)
    if (ref / "ground_truth" / "truth.json").is_file():
        gt = load_ground_truth(ref)
        _check_reference(option, ref, (len(gt.btf), *gt.btf[0].shape[:2]), shape)
        R = gt.btf[0].shape[2:4]
        if tuple(R) == (H, W):
            resample = texel_area_average
        else:
            def resample(values):
                return texel_area_average_at(values, H, W)

        def get(step, view):
            imgs = np.stack([resample(np.asarray(gt.btf[step][view, l])) for l in range(gt.btf[step].shape[1])])
            return imgs, np.ones(imgs.shape[:3], np.float32)
        return get, "ground truth", ref
    if (ref / RECTIFIED_NAME).is_file():
        index = load_rectified(ref)
        _check_reference(option, ref, (len(index["time"]["steps"]), len(index["views"]), len(index["lights"])), shape)
        rw, rh = index["resolution"]
        if (rw, rh) != (W, H):
            raise TvbtfError(option, f"{ref} is rectified at {rw} x {rh} texels, the package at {W} x {H}: "
                                     f"compare with a rectified dataset of the package's resolution")

        def get(step, view):
            imgs = [read_rgba((ref / image_name(step, view, l)).read_bytes(), str(ref / image_name(step, view, l)))
                    for l in range(len(index["lights"]))]
            imgs = np.stack(imgs)
            return imgs[..., :3], imgs[..., 3]
        return get, "rectified", Path(index["footage"]) if index.get("footage") else None
    raise TvbtfError(ref, "is neither simulated footage with ground_truth/ nor a rectified dataset")


def _check_reference(option: str, ref: Path, have: tuple, want: tuple) -> None:
    """A reference must hold the package's aging steps, views and lights, in that order."""
    for what, a, b in zip(("aging steps", "views", "lights"), have, want):
        if a != b:
            raise TvbtfError(option, f"{ref} has {a} {what}, the package {b}: it is not the package's footage")


def raw_footage_bytes(footage_dir) -> int:
    f = load_footage(footage_dir)
    return sum(os.path.getsize(f.shot_path(s, l, c, e)) for s in range(len(f.steps)) for l in range(len(f.flashes))
               for c in range(len(f.cameras)) for e in range(len(f.exposures)) if f.shot_path(s, l, c, e).exists())


def evaluate_package(package_path, reference_dir, plots_dir=None, error_components=None, unclipped_in=None) -> dict:
    """The figures of `tvbtf eval`: per step and channel PSNR and relative RMSE of the package's
    reconstruction at the measured directions and texel centres against the reference, the
    error as a function of c, and compression ratios. `unclipped_in`: a rectified dataset of
    the same footage; only the texels it did not find clipped at every exposure level count
    (ground truth then says how well what the capture could measure was kept)."""
    from ..package.io import open_package

    with open_package(package_path) as pkg:
        m = pkg.manifest
        get, kind, footage_dir = _reference(reference_dir, m)
        if unclipped_in is not None:
            get_truth = get
            get_capture, capture_kind, _ = _reference(unclipped_in, m, "--unclipped-in")
            if capture_kind != "rectified":
                raise TvbtfError(unclipped_in, "is not a rectified dataset (the --unclipped-in mask comes from one)")

            def get(step, view, get_truth=get_truth, get_capture=get_capture):
                values, valid = get_truth(step, view)
                return values, valid * (get_capture(step, view)[1] > 0.5)
        n_steps, n_v, n_l = len(m.steps), len(m.views), len(m.lights)
        cmax = m.max_components()
        cs = sorted({c for c in (error_components or [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]) if c <= cmax} | {cmax})
        steps, maps = [], []
        for s in range(n_steps):
            f = [pkg.factors(s, ch) for ch in range(3)]
            sq_err = np.zeros((3, len(cs)))
            sq_ref = np.zeros(3)
            peak = np.zeros(3)
            err_map = np.zeros((m.height, m.width))
            count_map = np.zeros((m.height, m.width))
            for v in range(n_v):
                ref, valid = get(s, v)  # (L, R, R, 3), (L, R, R)
                ok = (valid > 0.5)[..., None]
                layer = np.zeros((n_l, m.height, m.width, 3))
                if pkg.has_analytic:  # the factors are the residual: the appearance is the layer plus them
                    from ..shading.layer import layer_at_columns

                    layer = layer_at_columns(pkg.analytic(s), m.views.vectors, m.lights.vectors,
                                             v * n_l + np.arange(n_l), pkg.analytic_model).transpose(2, 0, 1, 3)
                for ch in range(3):
                    fc = f[ch]
                    r_ch = ref[..., ch]
                    peak[ch] = max(peak[ch], float(r_ch[ok[..., 0]].max()) if ok.any() else 0.0)
                    sq_ref[ch] += float(np.sum((r_ch * ok[..., 0]) ** 2))
                    spatial = fc.spatial.astype(np.float64) * fc.singular_values  # (R, R, c)
                    for i, c in enumerate(cs):
                        decoded = (fc.mean[v][:, None, None] + layer[..., ch]
                                   + np.einsum("yxk,lk->lyx", spatial[:, :, :c], fc.angular[v, :, :c]))
                        diff = (decoded - r_ch) * ok[..., 0]
                        sq_err[ch, i] += float(np.sum(diff ** 2))
                        if c == cmax:
                            err_map += np.sum(diff ** 2, axis=0)
                count_map += ok[..., 0].sum(axis=0) * 3
            n_valid = count_map.sum()
            channels = {}
            for ch, name in enumerate(m.channels):
                mse = sq_err[ch, -1] / max(n_valid / 3, 1)
                channels[name] = {
                    "psnr_db": float(10 * np.log10(peak[ch] ** 2 / mse)) if mse > 0 else float("inf"),
                    "rel_rmse": float(np.sqrt(sq_err[ch, -1] / sq_ref[ch])) if sq_ref[ch] > 0 else 0.0,
                    "rel_rmse_by_components": {str(c): float(np.sqrt(sq_err[ch, i] / sq_ref[ch])) for i, c in enumerate(cs)},
                }
            steps.append({"step": s, "age": m.steps[s].age, "label": m.steps[s].label, **channels,
                          "psnr_db": {k: v["psnr_db"] for k, v in channels.items()},
                          "rel_rmse": {k: v["rel_rmse"] for k, v in channels.items()}})
            maps.append(np.sqrt(err_map / np.maximum(count_map, 1)))
        result = {
            "package": str(package_path), "reference": str(reference_dir), "reference_kind": kind,
            "unclipped_in": str(unclipped_in) if unclipped_in is not None else None,
            "components": cmax, "bytes": pkg.bytes_on_disk(), "compression_ratio_hdr": pkg.compression_ratio_hdr(),
            "steps": steps,
        }
        if footage_dir is not None and Path(footage_dir).is_dir():
            raw = raw_footage_bytes(footage_dir)
            result["raw_footage_bytes"] = raw
            result["compression_ratio_raw"] = raw / pkg.bytes_on_disk()
        else:
            result["compression_ratio_raw"] = None
        if plots_dir:
            result["plots"] = _plots(pkg, steps, maps, cs, Path(plots_dir))
    return result


def _plots(pkg, steps, maps, cs, folder: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    m = pkg.manifest
    written = []
    fig, ax = plt.subplots(figsize=(6, 4))
    for s in range(len(m.steps)):
        for ch, colour in zip(range(3), ("tab:red", "tab:green", "tab:blue")):
            sv = pkg.factors(s, ch).singular_values
            ax.semilogy(np.arange(1, len(sv) + 1), sv, color=colour, alpha=0.4 + 0.6 * s / max(1, len(m.steps) - 1),
                        label=f"{m.channels[ch]} age {m.steps[s].age:g}" if s in (0, len(m.steps) - 1) else None)
    ax.set_xlabel("component")
    ax.set_ylabel("singular value")
    ax.set_title(f"{m.material_name}: singular value spectrum")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = folder / "spectrum.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(str(path))
    fig, ax = plt.subplots(figsize=(6, 4))
    for st in steps:
        for ch, colour in zip(m.channels, ("tab:red", "tab:green", "tab:blue")):
            curve = st[ch]["rel_rmse_by_components"]
            ax.loglog([int(c) for c in curve], list(curve.values()), marker="o", color=colour, alpha=0.5,
                      label=f"{ch} age {st['age']:g}")
    ax.set_xlabel("components c")
    ax.set_ylabel("relative RMSE vs reference")
    ax.set_title("error as a function of c")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    path = folder / "error_vs_components.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(str(path))
    fig, axes = plt.subplots(1, len(maps), figsize=(3 * len(maps), 3), squeeze=False)
    vmax = max(float(mp.max()) for mp in maps) or 1.0
    for ax, mp, st in zip(axes[0], maps, steps):
        im = ax.imshow(mp, vmin=0, vmax=vmax, cmap="magma")
        ax.set_title(f"age {st['age']:g}: RMS error per texel", fontsize=8)
        ax.axis("off")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8)
    path = folder / "error_maps.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(str(path))
    return written
