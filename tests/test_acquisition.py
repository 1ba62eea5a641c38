"""Calibrate, register and rectify against the simulator's ground truth, and their bad input."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from conftest import clone_tree
from tvbtf.acquisition.calibrate import calibration_summary, load_calibration
from tvbtf.quality.evaluate import calibration_vs_truth, rectified_vs_truth
from tvbtf.format.errors import TvbtfError
from tvbtf.common.images import read_rgba
from tvbtf.acquisition.rectify import image_name, load_rectified, rectify, register_steps

import acquisition_bounds as bounds


# The bounds (worst of seeds 0-9 plus the spread, with the simulator's effects on) and the
# ranges they come from: tests/acquisition_bounds.py.


def test_geometric_calibration_meets_its_accuracy(processed_footage):
    footage, _ = processed_footage
    cal = load_calibration(footage / "calibration.json")
    s = calibration_summary(cal)
    assert s["calibrated"] == 25 and not s["refused"]
    assert s["reprojection_rms_px_mean"] < 0.3
    g = calibration_vs_truth(cal, footage)
    geometric = ("focal_rel_err_max", "principal_point_err_px_max", "rotation_err_deg_max", "position_err_mm_max")
    assert not {k: v for k, v in bounds.calibration_outside(g).items() if k in geometric}, g


def test_radiometric_calibration(processed_footage):
    """What the factors promise, a Lambertian of albedo a on the sample reading a, and the bare
    factors, within tests/acquisition_bounds.py's bounds (most of the error is the targets'
    albedo errors, which the footage cannot show). Each flash sits 40 mm beside its lens:
    calibrate places it by footage.json's mount on the calibrated pose, within 5.9 mm (3.0-4.4
    mm over the seeds: the camera's own position error and the mount's 1 mm per axis), where
    the camera centre would be 40 mm off."""
    footage, _ = processed_footage
    cal = load_calibration(footage / "calibration.json")
    s = calibration_summary(cal)
    g = calibration_vs_truth(cal, footage)
    assert s["radiometric_model"] == "separable"
    assert not bounds.calibration_outside(g), g
    centres = np.array([c.centre() for c in cal.cameras])
    assert (np.linalg.norm(cal.flash_positions_m - centres, axis=1) * 1000 > 35).all()
    assert cal.flash_beam is not None and np.isfinite(cal.flash_beam).all()
    # the separable model describes the simulated dome: the measured factors scatter about it by noise
    assert s["measured_vs_factors_rel_rms"] < 0.005, s


def test_rectified_hdr_meets_its_accuracy(processed_footage):
    footage, rect = processed_footage
    r = rectified_vs_truth(rect, footage)
    assert r["images_compared"] == 3 * 25 * 25
    # marker corners 0.042-0.067 px over the seeds (0.236 with ECC alone, before the marker fit)
    assert not bounds.rectified_outside(r), r
    assert r["registration_err_px_max"] < 0.25, r
    # the frontal views are the sharpest; grazing ones lose resolution along one axis
    by_theta = r["psnr_db_median_by_view_theta"]
    assert by_theta["0.0"] > by_theta["75.0"]


def test_rectified_dataset_layout(processed_footage):
    _, rect = processed_footage
    index = load_rectified(rect)
    assert index["resolution"] == [16, 16] and index["shots"] == {"total": 1875, "done": 1875, "skipped": 0}
    assert len(index["views"]) == len(index["lights"]) == 25 and len(index["time"]["steps"]) == 3
    img = read_rgba((rect / image_name(2, 7, 11)).read_bytes(), "x")
    assert img.shape == (16, 16, 4) and np.isfinite(img).all() and set(np.unique(img[:, :, 3])) <= {0.0, 1.0}
    assert not list(rect.rglob("*.partial"))


def test_registration_recovers_a_sample_that_moved_in_its_holder(moving_sample_footage):
    from tvbtf.quality.evaluate import registration_error_texels

    doc = register_steps(moving_sample_footage, resolution=16)
    used = [s["image_alignment_used"] for s in doc["steps"][1:]]
    assert all(used), doc["steps"]
    assert registration_error_texels(moving_sample_footage, doc["steps"], 16) < 0.25


def test_registration_does_not_invent_motion(processed_footage):
    """Rust re-textures the plate between steps; where the images no longer correlate the
    registration keeps the markers' alignment (the sample did not move in its holder). Image
    alignment may move a step by up to 2 mm, so a bound on the error alone would not see it
    used wrongly: the record must say it was not used, and the transform must be the identity."""
    footage, _ = processed_footage
    doc = json.loads((footage / "registration.json").read_text())
    from tvbtf.quality.evaluate import registration_error_texels
    for s in doc["steps"][1:]:
        assert not s["image_alignment_used"], s
        assert s["angle_deg"] == 0.0 and s["shift_mm"] == [0.0, 0.0], s
    assert registration_error_texels(footage, doc["steps"], 16) < 0.25


def test_cli_json_summaries(processed_footage, tvbtf_cli):
    footage, _ = processed_footage
    out = json.loads(tvbtf_cli("register", footage, "--resolution", "16", "--json", "--out", footage / "registration-again.json",
                               check=True).stdout)
    recorded = json.loads((footage / "registration.json").read_text())
    # the same transforms as the fixture's registration, and an error against the truth that
    # the markers alone give (the sample did not move): under a quarter texel
    assert len(out["steps"]) == 3 and out["steps"] == recorded["steps"]
    assert 0.0 <= out["registration_err_px_max"] < 0.25, out


# ----------------------------------------------------------------------------- bad input


@pytest.fixture()
def footage_copy(processed_footage, tmp_path):
    footage, _ = processed_footage
    return clone_tree(footage, tmp_path / "footage")


def _replace(path, data: bytes):
    os.unlink(path)
    path.write_bytes(data)


def test_missing_shot_is_named(footage_copy, tmp_path):
    from tvbtf.acquisition.footage import load_footage

    f = load_footage(footage_copy)
    os.unlink(f.shot_path(1, 4, 3, 2))
    with pytest.raises(TvbtfError) as info:
        rectify(footage_copy, tmp_path / "r", resolution=16, workers=1)
    assert "S01/L004/C003_E2.dng" in str(info.value) and "missing" in str(info.value)
    assert not (tmp_path / "r").exists()  # found before any work: nothing written


def test_truncated_dng_is_named_and_skip_bad_records_it(footage_copy, tmp_path):
    from tvbtf.acquisition.footage import load_footage

    f = load_footage(footage_copy)
    bad = f.shot_path(0, 9, 5, 1)
    _replace(bad, bad.read_bytes()[:4000])
    with pytest.raises(TvbtfError) as info:
        rectify(footage_copy, tmp_path / "r1", resolution=16, workers=1)
    assert "S00/L009/C005_E1.dng" in str(info.value)
    index = rectify(footage_copy, tmp_path / "r2", resolution=16, workers=2, skip_bad=True)
    assert index["shots"]["skipped"] == 1 and index["skipped"][0]["light"] == 9
    assert not (tmp_path / "r2" / image_name(0, 5, 9)).exists()  # nothing filled in silently
    assert (tmp_path / "r2" / image_name(0, 5, 8)).exists()


def _black_bracket(f, step, light, cam):
    from tvbtf.acquisition.footage import write_raw

    for e in range(len(f.exposures)):
        path = f.shot_path(step, light, cam, e)
        os.unlink(path)
        write_raw(path, np.full((f.sensor.height, f.sensor.width), f.sensor.black_level, np.uint16), f.sensor, "dng")


def test_a_camera_that_cannot_be_placed_is_refused_alone_and_interpolated(processed_footage, footage_copy, tmp_path):
    """Issue 18, item 2: camera 4's holder shot at step 1 is black, so the holder cannot be
    located there. The dataset goes on without the camera: rectify records it (with its
    reason and step), assemble fills its views with the barycentric blend of the neighbouring
    cameras' images and lists them as unmeasured."""
    from tvbtf.acquisition.calibrate import locating_flash
    from tvbtf.acquisition.footage import load_footage
    from tvbtf.compression.assemble import assemble

    f = load_footage(footage_copy)
    _black_bracket(f, 1, locating_flash(f), 4)
    index = rectify(footage_copy, tmp_path / "r", resolution=16, workers=2)
    refused = index["refused_cameras"]
    assert [(r["camera"], r["steps"]) for r in refused] == [(4, [1])], refused
    assert "markers could not be located" in refused[0]["reason"] and "C004" in refused[0]["reason"]
    assert index["shots"]["skipped"] == 0  # not shot-level problems
    doc = assemble(tmp_path / "r", tmp_path / "m")
    n_l = len(doc["lights"])
    assert doc["refused_cameras"] == refused
    assert set(range(4 * n_l, 5 * n_l)) <= set(doc["unmeasured_columns"])
    blend = doc["interpolated_views"]["4"]
    assert list(doc["interpolated_views"]) == ["4"] and abs(sum(w for _, w in blend) - 1) < 1e-9
    assert 4 not in [v for v, _ in blend] and all(w > 0 for _, w in blend)
    # the interpolated columns are exactly that blend of the neighbours' own images (float32
    # rounding), and the other cameras' columns are their own images
    import zarr

    matrix = zarr.open_array(str(tmp_path / "m" / "S00_R.zarr"), mode="r")

    def image(root, view, light):
        return read_rgba((root / image_name(0, view, light)).read_bytes(), "x")[:, :, 0].ravel()

    _, good = processed_footage
    sq_err = sq_ref = 0.0
    for light in range(n_l):
        got = matrix[:, 4 * n_l + light]
        want = sum(w * image(tmp_path / "r", v, light) for v, w in blend)
        assert np.allclose(got, want, rtol=1e-6, atol=1e-7), light
        assert np.array_equal(matrix[:, 5 * n_l + light], image(tmp_path / "r", 5, light))
        real = image(good, 4, light)  # what camera 4 saw (the intact footage's rectification)
        sq_err += float(((got - real) ** 2).sum())
        sq_ref += float((real ** 2).sum())
    # the cost of a refused camera on this sparse dome (docs/rectified-format.md): its views
    # are only as good as interpolation between cameras 22 degrees apart
    print(f"camera 4 interpolated: relative RMSE {np.sqrt(sq_err / sq_ref):.3f} against its own images")


def test_the_clipped_share_counts_every_sample_clipped_at_every_level(footage_copy, tmp_path):
    """rectified.json's `clipped` agrees with the images' A channel, shot by shot (issue 18,
    item 5). A highlight is burnt into one shot (camera 0, flash 7, step 0): a patch of raw
    pixels at the white level in every exposure."""
    from tvbtf.acquisition.footage import load_footage, read_raw, write_raw

    f = load_footage(footage_copy)
    h, w = f.sensor.height, f.sensor.width
    for e in range(len(f.exposures)):
        path = f.shot_path(0, 7, 0, e)
        mosaic = read_raw(path, f.sensor)
        mosaic[h // 2 - 6:h // 2 + 6, w // 2 - 6:w // 2 + 6] = f.sensor.white_level
        os.unlink(path)
        write_raw(path, mosaic.astype(np.uint16), f.sensor, "dng")
    rect = tmp_path / "r"
    index = rectify(footage_copy, rect, resolution=16, workers=2)
    r = index["resolution"][0]
    counts = {}
    for s in range(len(index["time"]["steps"])):
        for v in range(len(index["views"])):
            for l in range(len(index["lights"])):
                alpha = read_rgba((rect / image_name(s, v, l)).read_bytes(), "x")[:, :, 3]
                counts[(s, v, l)] = int((alpha < 0.5).sum())
    clipped = index["clipped"]
    assert clipped["samples"] == sum(counts.values()) > 0
    assert clipped["share"] == pytest.approx(sum(counts.values()) / (len(counts) * r * r))
    assert clipped["shots_with_clipping"] == sum(1 for n in counts.values() if n)
    top = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:len(clipped["worst"])]
    assert [(w["step"], w["view"], w["light"]) for w in clipped["worst"]] == [k for k, n in top if n]
    assert (clipped["worst"][0]["step"], clipped["worst"][0]["view"], clipped["worst"][0]["light"]) == (0, 0, 7)
    # a clipped texel carries the level its raw pixels saturated at, a lower bound far above
    # what the rust reflects there (not the mean of usable neighbours, of which it has none)
    burnt = read_rgba((rect / image_name(0, 0, 7)).read_bytes(), "x")
    lost = burnt[:, :, 3] < 0.5
    assert burnt[:, :, :3][lost].min() > 10 * burnt[:, :, :3][~lost].max()
    # assemble keeps exactly these samples as its mask, which compress fills (censored EM)
    import zarr

    from tvbtf.compression.assemble import assemble

    doc = assemble(rect, tmp_path / "m")
    assert sum(doc["clipped_samples"]) == clipped["samples"]
    n_l = len(index["lights"])
    for s in range(len(index["time"]["steps"])):
        mask = zarr.open_array(str(tmp_path / "m" / doc["clipped"][s]), mode="r")[:]
        for v in range(len(index["views"])):
            for l in range(n_l):
                assert int(mask[:, v * n_l + l].sum()) == counts[(s, v, l)]
    assert not mask.any()  # the last step: rust, nothing clipped (the burnt shot is in step 0)


def test_too_many_refused_cameras_stop_the_dataset(footage_copy, tmp_path):
    cal = load_calibration(footage_copy / "calibration.json")
    for cam in (3, 7, 11):  # 3 of 25 cameras: more than 10 %
        cal.cameras[cam].refused = f"camera {cam}: a test refusal"
    os.unlink(footage_copy / "calibration.json")
    cal.save(footage_copy / "calibration.json")
    with pytest.raises(TvbtfError) as info:
        rectify(footage_copy, tmp_path / "r", resolution=16, workers=1)
    text = str(info.value)
    assert "3 of 25 cameras" in text and "10 %" in text and "camera 3" in text and "camera 11" in text
    assert not (tmp_path / "r").exists()  # refused before any work


def test_completely_clipped_shot(footage_copy, tmp_path):
    from tvbtf.acquisition.footage import load_footage, write_raw

    f = load_footage(footage_copy)
    for e in range(len(f.exposures)):
        path = f.shot_path(0, 6, 1, e)  # early in rectify's order: the refusal comes within seconds
        os.unlink(path)
        write_raw(path, np.full((f.sensor.height, f.sensor.width), f.sensor.white_level, np.uint16), f.sensor, "dng")
    with pytest.raises(TvbtfError) as info:
        rectify(footage_copy, tmp_path / "r", resolution=16, workers=1)
    assert "S00/L006/C001" in str(info.value) and "clipped" in str(info.value)


def test_rectify_needs_a_calibration(footage_copy, tmp_path):
    os.unlink(footage_copy / "calibration.json")
    with pytest.raises(TvbtfError, match="calibration.json: is missing: run `tvbtf calibrate` first"):
        rectify(footage_copy, tmp_path / "r", resolution=16)


def test_camera_without_led_target_is_refused(footage_copy):
    from tvbtf.acquisition.calibrate import calibrate, calibration_summary
    from tvbtf.acquisition.footage import load_footage, write_raw

    f = load_footage(footage_copy)

    def blacken(camera):
        for shot in f.calibration:
            if shot.camera == camera:
                path = footage_copy / shot.file
                os.unlink(path)
                write_raw(path, np.full((f.sensor.height, f.sensor.width), f.sensor.black_level, np.uint16),
                          f.sensor, "dng")

    blacken(2)  # one camera: refused on its own, the others calibrate
    cal = calibrate(footage_copy, footage_copy / "cal2.json")
    assert cal.cameras[2].refused and not cal.cameras[3].refused
    assert "LED target was found in 0 of" in cal.cameras[2].refused
    summary = calibration_summary(cal)
    assert summary["calibrated"] == 24 and [r["camera"] for r in summary["refused"]] == [2]
    for camera in (5, 9):  # three of 25: more than 10 %, the dataset stops and says why
        blacken(camera)
    with pytest.raises(TvbtfError) as info:
        calibrate(footage_copy, footage_copy / "cal3.json")
    assert "3 of 25 cameras could not be calibrated" in str(info.value) and "camera 9" in str(info.value)
    assert not (footage_copy / "cal3.json").exists()
    cal = calibrate(footage_copy, footage_copy / "cal4.json", skip_bad=True)  # --skip-bad lifts the limit
    assert [c.id for c in cal.cameras if c.refused] == [2, 5, 9]


@pytest.mark.slow
@pytest.mark.parametrize("seed,cameras", [(4, (0, 2)), (7, (19,))])
def test_cameras_that_see_the_holder_are_placed(seed, cameras, tmp_path):
    """Domes on which cameras with the whole holder in view were refused (issue 18): seed 4's
    cameras 0 (straight down, 24 px from where its nominal pose puts the holder) and 2, now
    found from their ArUco markers; seed 7's 75-degree camera 19, whose markers are too oblique
    to read, found by the translation search. The same footage at 8 texels and 2 exposures
    reproduces the refusals of the code before (checked), at a third of the simulation's cost."""
    from tvbtf.acquisition.calibrate import calibrate_extrinsics, calibrate_intrinsics
    from tvbtf.acquisition.footage import load_footage
    from tvbtf.quality.evaluate import calibration_from_truth
    from tvbtf.simulation.simulate import SimConfig, simulate

    out = tmp_path / "footage"
    simulate(out, SimConfig(material="rust", dome="tiny", steps=1, resolution=8, exposures=2, seed=seed))
    footage = load_footage(out)
    truth = calibration_from_truth(out)
    for cam in cameras:
        intrinsics = calibrate_intrinsics(footage, cam)
        pose = calibrate_extrinsics(footage, cam, np.array(intrinsics["K"]), np.array(intrinsics["dist"]))
        assert pose["holder_ecc"] >= 0.9, (seed, cam, pose["holder_ecc"])
        R, R_true = np.array(pose["R"]), np.array(truth.cameras[cam].R)
        angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ R_true) - 1) / 2, -1, 1)))
        assert angle < bounds.CALIBRATION["rotation_err_deg_max"], (seed, cam, angle)  # every calibrated camera meets it
