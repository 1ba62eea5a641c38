"""The dome simulator against its own ground truth, OpenCV and LibRaw."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tvbtf.acquisition.footage import Sensor, demosaic, load_footage, read_raw, write_raw
from tvbtf.acquisition.geometry import camera_centre, intersect_plane, pixel_rays, project
from tvbtf.simulation.simulate import ADC_NOISE_DN, ELECTRONS_WHITE, FULL_WELL, READ_NOISE_E, SimConfig, load_ground_truth, simulate


@pytest.fixture(scope="module")
def fg(sim_footage):
    return load_footage(sim_footage), load_ground_truth(sim_footage)


def test_layout_matches_the_description(sim_footage, fg):
    f, gt = fg
    # 4 levels from full flash power up, and the default dark level below them
    assert len(f.cameras) == 25 and len(f.flashes) == 25 and len(f.steps) == 3 and len(f.exposures) == 5
    assert [s.age for s in f.steps] == [0.0, 35.0, 70.0] and f.time_unit == "min"
    for s in range(3):
        for l in (0, 13, 24):
            for c in (0, 7, 24):
                for e in range(5):
                    assert f.shot_path(s, l, c, e).is_file()
    assert len(list((sim_footage / "steps" / "S01").rglob("*.dng"))) == f.shots_per_step() == 3125
    assert all((sim_footage / shot.file).is_file() for shot in f.calibration)
    assert gt.btf[0].shape == (25, 25, 16, 16, 3) and np.isfinite(gt.btf[2]).all()
    assert not (sim_footage / ".simulation").exists()
    assert not list(sim_footage.rglob("*.partial*"))


def test_exposure_factors_follow_the_bracket(fg):
    f, gt = fg
    nominal = np.array([e.nominal_factor for e in f.exposures])
    assert nominal.tolist() == [0.25, 1.0, 4.0, 16.0, 64.0] and f.reference_level() == 1
    ratio = gt.exposure[1] / nominal
    # the reference level (full flash power) is exact; the others vary shot to shot
    assert (ratio[:, :, 1] == 1).all()
    others = ratio[:, :, [0, 2, 3, 4]]
    assert 0.005 < others.std() < 0.04 and abs(others.mean() - 1) < 0.01


def test_dng_round_trip_through_libraw():
    import rawpy

    sensor = Sensor(64, 48)
    rng = np.random.default_rng(0)
    mosaic = rng.integers(0, sensor.white_level + 1, (48, 64)).astype(np.uint16)
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("dng", "png", "tiff", "exr"):
            path = Path(tmp) / f"shot.{fmt}"
            write_raw(path, mosaic, sensor, fmt)
            np.testing.assert_array_equal(read_raw(path, sensor), mosaic.astype(np.float32))
        with rawpy.imread(str(Path(tmp) / "shot.dng")) as raw:
            assert raw.white_level == sensor.white_level
            assert list(raw.black_level_per_channel) == [sensor.black_level] * 4
            assert raw.color_desc.decode() == "RGBG" and raw.raw_pattern.tolist() == [[0, 1], [3, 2]]


def _relative_radiance_image(f, gt, step, light, cam, exposure):
    """Demosaiced shot in the simulator's relative units (a white Lambertian facing the flash at the
    dome radius reads 1), undoing the true gain, tint, power and exposure."""
    mosaic = read_raw(f.shot_path(step, light, cam, exposure), f.sensor)
    rgb = demosaic(mosaic, f.sensor)
    return rgb / _dn_per_unit(f, gt, step, light, cam, exposure), mosaic


def _dn_per_unit(f, gt, step, light, cam, exposure):
    """(3,) digital numbers above black per unit of relative radiance, per colour channel."""
    t = gt.truth
    ex = f.exposures[exposure]
    dn_per_electron = (f.sensor.white_level - f.sensor.black_level) / FULL_WELL * ex.iso / 100
    jitter = gt.exposure[step][cam, light, exposure] / ex.nominal_factor
    return (ELECTRONS_WHITE * ex.flash_power * jitter * np.array(t.cameras[cam].gain_rgb)
            * np.array(t.flash_tint_rgb[light]) * t.flash_power[light] * dn_per_electron)


def _sample_coordinates(f, gt, step, cam):
    """Per mosaic pixel centre: world point on the holder, texel (column, row) in the sample, and
    whether the pixel and its neighbours see the sample window (true calibration)."""
    ct = gt.truth.cameras[cam]
    geo = gt.geometry(step)
    h, w = f.sensor.height, f.sensor.width
    ys, xs = np.mgrid[0:h, 0:w]
    origin, dirs = pixel_rays(np.stack([xs.ravel(), ys.ravel()], 1).astype(float), np.array(ct.R), np.array(ct.t),
                              np.array(ct.K), np.array(ct.dist))
    world, hit = intersect_plane(origin, dirs, geo.holder_t, geo.holder_R[:, 2])
    holder = ((world - geo.holder_t) @ geo.holder_R)[:, :2] * 1000.0
    size = f.holder.sample_mm[0]
    inside = (np.abs(holder) <= size / 2).all(axis=1) & hit
    inside = cv2.erode(inside.reshape(h, w).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool).ravel()
    q = (holder - geo.sample_shift) @ geo.sample_R2
    r = gt.btf[step].shape[2]
    col = (q[:, 0] + size / 2) / (size / r) - 0.5
    row = (size / 2 - q[:, 1]) / (size / r) - 0.5
    return world, col, row, inside


@pytest.mark.parametrize("step,light,cam", [(0, 0, 0), (0, 5, 2), (1, 12, 3), (2, 3, 9), (2, 20, 14), (1, 7, 22)])
def test_shot_equals_ground_truth_within_noise(fg, step, light, cam):
    """Every raw pixel that sees the sample, predicted from the ground-truth BTF through the true
    calibration (its texel position, bilinear, flash falloff, gains, exposure), differs from the
    simulated value by the sensor noise alone: unbiased, with the noise's spread."""
    from tvbtf.simulation.materials import _sample_periodic

    f, gt = fg
    world, col, row, inside = _sample_coordinates(f, gt, step, cam)
    image = gt.btf[step][cam, light]
    btf = np.stack([_sample_periodic(image[:, :, c], col, row) for c in range(3)], axis=1)
    # A pixel integrates its footprint; the prediction is a point sample. Where the BTF changes
    # within the footprint (next to a sharp texel) the two differ: measure that spread.
    h, w = f.sensor.height, f.sensor.width
    c2, r2 = col.reshape(h, w), row.reshape(h, w)
    spread = np.zeros(h * w)
    for dy, dx in ((0, 1), (1, 0)):
        nc = np.roll(c2, -1 if dx else 0, axis=1 if dx else 0)
        nr = np.roll(r2, -1 if dy else 0, axis=0 if dy else 1)
        mid = np.stack([_sample_periodic(image[:, :, c], ((c2 + nc) / 2).ravel(), ((r2 + nr) / 2).ravel())
                        for c in range(3)], axis=1)
        spread = np.maximum(spread, np.abs(mid - btf).max(axis=1))
    flash = np.array(gt.truth.flash_position_m[light])
    falloff = 0.65 ** 2 / np.sum((flash - world) ** 2, axis=1)
    if gt.truth.beam_exponent > 0:  # the flash's output falls off its axis as cos^n
        to_flash = flash - world
        cos_axis = -(to_flash @ np.array(gt.truth.flash_axis[light])) / np.linalg.norm(to_flash, axis=1)
        falloff *= np.clip(cos_axis, 0, 1) ** gt.truth.beam_exponent
    bayer = np.zeros((f.sensor.height, f.sensor.width), int)
    bayer[0::2, 1::2] = bayer[1::2, 0::2] = 1
    bayer[1::2, 1::2] = 2
    channel = bayer.ravel()
    levels = 0
    for e, ex in enumerate(f.exposures):
        mosaic = read_raw(f.shot_path(step, light, cam, e), f.sensor).ravel()
        dn_unit = _dn_per_unit(f, gt, step, light, cam, e)[channel]
        expected = btf[np.arange(len(channel)), channel] * falloff * dn_unit
        dn_per_electron = (f.sensor.white_level - f.sensor.black_level) / FULL_WELL * ex.iso / 100
        electrons = expected / dn_per_electron
        sigma = np.sqrt((electrons + READ_NOISE_E ** 2) * dn_per_electron ** 2 + ADC_NOISE_DN ** 2)
        flat = spread * falloff * dn_unit < 0.5 * sigma
        ok = inside & flat & (mosaic < f.sensor.white_level) & (expected + 4 * sigma < f.sensor.white_level - f.sensor.black_level)
        if ok.sum() < 500:  # this level is mostly clipped, or the texture too sharp for its noise
            continue
        levels += 1
        z = (mosaic[ok] - f.sensor.black_level - expected[ok]) / sigma[ok]
        assert abs(z.mean()) < 0.1, (e, z.mean())
        assert 0.85 < z.std() < 1.25, (e, z.std())
    assert levels >= 1


@pytest.mark.parametrize("step,light,cam", [(0, 0, 0), (1, 12, 3), (2, 20, 14)])
def test_holder_pixels_equal_their_albedo_model_within_noise(fg, step, light, cam):
    """Frame, markers and reflectance targets: albedo * cos(theta_light) * falloff (times the
    flash's beam), through the true calibration, away from edges (where a pixel straddles two
    albedos). The holder is the one made (true target albedos, printed markers), which
    test_printed_holder checks against the model."""
    from tvbtf.simulation.simulate import printed_holder

    f, gt = fg
    ct = gt.truth.cameras[cam]
    geo = gt.geometry(step)
    scene = printed_holder(f.holder, gt.truth)
    h, w = f.sensor.height, f.sensor.width
    ys, xs = np.mgrid[0:h, 0:w]
    centres = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    albedos = []
    for dx, dy in ((0, 0), (-0.5, -0.5), (0.5, -0.5), (-0.5, 0.5), (0.5, 0.5)):
        origin, dirs = pixel_rays(centres + [dx, dy], np.array(ct.R), np.array(ct.t), np.array(ct.K), np.array(ct.dist))
        world, hit = intersect_plane(origin, dirs, geo.holder_t, geo.holder_R[:, 2])
        holder = ((world - geo.holder_t) @ geo.holder_R)[:, :2] * 1000.0
        albedo, window = scene.albedo(holder)
        albedos.append(np.where(window, -1.0, albedo))
        if dx == 0:
            centre_world = world
    albedos = np.array(albedos)
    uniform = (albedos == albedos[0]).all(axis=0) & (albedos[0] > 0)
    flash = np.array(gt.truth.flash_position_m[light])
    to_flash = flash - centre_world
    d2 = np.sum(to_flash ** 2, axis=1)
    cos_l = to_flash @ geo.holder_R[:, 2] / np.sqrt(d2)
    relative = albedos[0] * cos_l * 0.65 ** 2 / d2
    if gt.truth.beam_exponent > 0:
        cos_axis = -(to_flash @ np.array(gt.truth.flash_axis[light])) / np.sqrt(d2)
        relative *= np.clip(cos_axis, 0, 1) ** gt.truth.beam_exponent
    bayer = np.zeros((h, w), int)
    bayer[0::2, 1::2] = bayer[1::2, 0::2] = 1
    bayer[1::2, 1::2] = 2
    channel = bayer.ravel()
    for e, ex in enumerate(f.exposures[:3]):
        mosaic = read_raw(f.shot_path(step, light, cam, e), f.sensor).ravel()
        expected = relative * _dn_per_unit(f, gt, step, light, cam, e)[channel]
        dn_per_electron = (f.sensor.white_level - f.sensor.black_level) / FULL_WELL * ex.iso / 100
        electrons = np.maximum(expected, 0) / dn_per_electron
        sigma = np.sqrt((electrons + READ_NOISE_E ** 2) * dn_per_electron ** 2 + ADC_NOISE_DN ** 2)
        ok = uniform & (mosaic < f.sensor.white_level)
        assert ok.sum() > 1000
        z = (mosaic[ok] - f.sensor.black_level - expected[ok]) / sigma[ok]
        assert abs(z.mean()) < 0.1 and 0.85 < z.std() < 1.2, (e, z.mean(), z.std())


def test_markers_are_found_by_opencv_where_visible(fg):
    from tvbtf.acquisition.detect import aruco_detector, detect_markers

    f, gt = fg
    detector = aruco_detector(f.holder.marker_dictionary)
    geo = gt.geometry(0)
    checked = 0
    for cam in range(len(f.cameras)):
        ct = gt.truth.cameras[cam]
        R, tv, K, dist = (np.array(x) for x in (ct.R, ct.t, ct.K, ct.dist))
        image, _ = _relative_radiance_image(f, gt, 0, cam, cam, 2)
        grey = np.clip(image.mean(axis=2) * 255 / 1.2, 0, 255).astype(np.uint8)
        found = detect_markers(grey, detector)
        for m in f.holder.markers:
            mm = f.holder.marker_corners_mm(m)
            world = np.concatenate([mm / 1000.0, np.zeros((4, 1))], 1) @ geo.holder_R.T + geo.holder_t
            px = project(world, R, tv, K, dist)
            module = np.min(np.linalg.norm(np.roll(px, 1, 0) - px, axis=1)) / 6  # 4x4 markers: 6 modules
            if module < 4.0:  # too small or too oblique to read: not "seen"
                continue
            checked += 1
            assert m.id in found, f"camera {cam}: marker {m.id} (module {module:.1f} px) not detected"
            # ArUco's own corner refinement is good to about a pixel on markers this small; rectify
            # refines them further against a model of the marker.
            assert np.abs(found[m.id] - px).max() < 1.5, (cam, m.id, found[m.id] - px)
    assert checked >= 25


def test_led_grid_is_found_in_every_calibration_shot(fg):
    from tvbtf.acquisition.detect import detect_led_grid, facing_board_hint

    f, gt = fg
    led = f.led_target
    for shot in f.calibration:
        hint = facing_board_hint(f.cameras[shot.camera], led, f.zoom_steps[shot.zoom])
        grey = demosaic(read_raw(f.root / shot.file, f.sensor), f.sensor).mean(axis=2)
        got = detect_led_grid(grey, led.rows, led.cols, hint)
        assert got is not None, f"LED grid not found in {shot.file}"
        ct = gt.truth.cameras[shot.camera]
        BR = np.array(gt.truth.board_R[shot.camera][shot.zoom][shot.pose])
        Bt = np.array(gt.truth.board_t_m[shot.camera][shot.zoom][shot.pose])
        world = led.points_mm() / 1000.0 @ BR.T + Bt
        px = project(world, np.array(ct.R), np.array(ct.t), np.array(ct.zoom_K[shot.zoom]), np.array(ct.zoom_dist[shot.zoom]))
        d = np.linalg.norm(got - px, axis=1)  # in board order: the symmetric grid's order was resolved
        assert np.median(d) < 0.1 and d.max() < 0.4, (shot.file, np.median(d), d.max())


def _digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_the_same_bytes_whatever_the_workers(tmp_path):
    config = dict(material="carpaint", dome="tiny", steps=2, resolution=8, exposures=2, calibration_poses=3,
                  image_width=160, image_height=120, seed=4)
    a = simulate(tmp_path / "a", SimConfig(workers=1, **config))
    b = simulate(tmp_path / "b", SimConfig(workers=2, **config))
    da, db = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    da.pop("ground_truth/truth.json"), db.pop("ground_truth/truth.json")  # records the worker count
    assert da == db and len(da) > 300
    c = simulate(tmp_path / "c", SimConfig(workers=2, **{**config, "seed": 5}))
    assert _digest(tmp_path / "c")["steps/S01/L003/C004_E1.dng"] != da["steps/S01/L003/C004_E1.dng"]


def test_an_interrupted_simulation_resumes_to_the_same_bytes(tmp_path):
    config = SimConfig(material="lambert", dome="tiny", steps=1, resolution=8, exposures=1, calibration_poses=3,
                       image_width=160, image_height=120, seed=2, workers=1)
    whole = tmp_path / "whole"
    simulate(whole, config)

    class Stop(Exception):
        pass

    def stop_after(done, total):
        if done >= 12:
            raise Stop

    part = tmp_path / "part"
    with pytest.raises(Stop):
        simulate(part, config, progress=stop_after)
    assert not (part / "footage.json").exists()
    simulate(part, config)
    a, b = _digest(whole), _digest(part)
    assert a == b


def test_pixels_integrate_sharp_edges_over_their_area():
    """A pixel reads the share of its area on each side of an edge, wherever the edge lies in it:
    a disc's centroid (an LED) and an edge aligned with the pixel rows (a marker seen square on)
    land where they are, not on the sample grid (2 x 2 point samples moved them by up to 0.25 px)."""
    from tvbtf.simulation.simulate import integrate_pixels, pixel_corner_grid

    w = h = 24
    corners = pixel_corner_grid(w, h)
    valid = np.ones(len(corners), bool)
    rng = np.random.default_rng(0)
    ys, xs = np.mgrid[0:h, 0:w]
    for x0 in (10.0, 10.13, 10.26, 10.41):
        # the half plane x < x0: column 10 (spanning 9.5 .. 10.5) is covered by x0 - 9.5
        img = integrate_pixels(corners, valid, lambda p: (p[:, 0] < x0).astype(float), w, h, rng).reshape(h, w)
        assert np.allclose(img[:, :10], 1) and np.allclose(img[:, 11:], 0)
        assert abs(img[:, 10].mean() - (x0 - 9.5)) < 0.01
        assert np.abs(img[:, 10] - (x0 - 9.5)).max() < 0.05
    for cx, cy in ((11.0, 12.0), (11.2, 12.37), (11.45, 11.9)):
        disc = lambda p: ((p[:, 0] - cx) ** 2 + (p[:, 1] - cy) ** 2 <= 3.1 ** 2).astype(float)
        img = integrate_pixels(corners, valid, disc, w, h, rng).reshape(h, w)
        assert abs(img.sum() - np.pi * 3.1 ** 2) < 0.15
        centroid = np.array([(img * xs).sum(), (img * ys).sum()]) / img.sum()
        assert np.abs(centroid - [cx, cy]).max() < 0.02, centroid  # jittered samples: ~0.01 px of noise


def test_printed_holder_differs_from_the_model_as_configured():
    """The holder the simulator renders is the one made, not the pipeline's model: each target's
    albedo off its datasheet's within +-target_albedo_error (and not all on it), the markers'
    contrast scaled about their mid grey, their printed edges a Gaussian blur of sigma
    print_blur_mm (the albedo half-way at the edge, 84 % of the way one sigma in); the frame's
    cut edges stay sharp. With every effect off the renderer is the model itself."""
    from scipy.stats import norm

    from tvbtf.acquisition.holder import HolderScene
    from tvbtf.simulation.simulate import SimConfig, build_dome, printed_holder

    config = SimConfig(seed=3)
    footage, truth = build_dome(config)
    nominal = np.array([t.albedo for t in footage.holder.targets])
    ratio = np.array(truth.target_albedo) / nominal
    assert (np.abs(ratio - 1) <= config.target_albedo_error).all() and (np.abs(ratio - 1) > 1e-4).any()
    holder = footage.holder
    scene = printed_holder(holder, truth)
    marker = holder.markers[0]
    # along y through the marker's centre row, across its left edge (frame -> the black border)
    edge_x = marker.centre_mm[0] - holder.marker_size_mm / 2
    sigma = config.print_blur_mm
    xs = edge_x + np.array([-6, -1, 0, 1, 6]) * sigma
    albedo, _ = scene.albedo(np.stack([xs, np.full(5, marker.centre_mm[1])], 1))
    mid, half = (holder.marker_white + holder.marker_black) / 2, (holder.marker_white - holder.marker_black) / 2
    black = mid - config.print_contrast * half
    expected = holder.frame_albedo + (black - holder.frame_albedo) * norm.cdf((xs - edge_x) / sigma)
    np.testing.assert_allclose(albedo, expected, atol=2e-3)
    assert albedo[-1] == pytest.approx(black, abs=1e-6) and albedo[0] == pytest.approx(holder.frame_albedo, abs=1e-6)
    # the frame's outer edge is cut, not printed: sharp
    outer = holder.extent_mm / 2
    a, _ = scene.albedo(np.array([[outer - 0.01, 0.0], [outer + 0.01, 0.0]]))
    assert a[0] == holder.frame_albedo and a[1] == 0.0
    # every effect off: the model's own albedos, flashes at their cameras, OpenCV's 5 terms
    off_footage, off_truth = build_dome(config.without_effects())
    assert type(printed_holder(holder, off_truth)) is HolderScene
    assert off_truth.target_albedo == list(nominal) and off_truth.beam_exponent == 0
    assert all(c.flash_offset_m is None and len(ct.dist) == 5 for c, ct in zip(off_footage.cameras, off_truth.cameras))
    assert all(np.allclose(f.position_m, c.position_m) for f, c in zip(off_footage.flashes, off_footage.cameras))


def test_effects_are_set_by_name_and_refused_when_unknown():
    from tvbtf.format.errors import TvbtfError
    from tvbtf.simulation.simulate import EFFECTS_OFF, SimConfig, apply_effects

    config = apply_effects(SimConfig(), ["beam_exponent=5", "k3_sigma=0"])
    assert config.beam_exponent == 5 and config.k3_sigma == 0 and config.flash_offset_mm == 40
    config = apply_effects(SimConfig(), ["flash_offset_mm=25"], none=True)
    assert config.flash_offset_mm == 25 and all(getattr(config, k) == v for k, v in EFFECTS_OFF.items()
                                                  if k != "flash_offset_mm")
    for bad in ("beam=3", "beam_exponent", "beam_exponent=x", "beam_exponent=-1"):
        with pytest.raises(TvbtfError, match="--effect"):
            apply_effects(SimConfig(), [bad])


def test_ground_truth_written_before_the_effects_reads_as_without_them(sim_footage, tmp_path):
    """truth.json from before the effects lacks their fields: it loads with each effect off
    (even flashes, the model's holder), and the evaluation's true beams are all ones."""
    import json
    import shutil

    from tvbtf.quality.evaluate import true_beams

    copy = tmp_path / "footage"
    shutil.copytree(sim_footage / "ground_truth", copy / "ground_truth")
    doc = json.loads((copy / "ground_truth" / "truth.json").read_text())
    for key in ("flash_axis", "beam_exponent", "target_albedo", "print_contrast", "print_blur_mm"):
        doc.pop(key)
    (copy / "ground_truth" / "truth.json").write_text(json.dumps(doc))
    truth = load_ground_truth(copy).truth
    assert truth.flash_axis == [] and truth.beam_exponent == 0 and truth.print_blur_mm == 0
    assert (true_beams(truth, load_ground_truth(copy).geometry(0), np.zeros((3, 2))) == 1).all()
