"""The separable radiometric model (camera gain x flash output) and its place in calibration.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tvbtf.acquisition.calibrate import (Calibration, CameraCalibration, load_calibration, separable_factors,
                             separable_residual)
from tvbtf.format.errors import TvbtfError


def _table(rng, cameras=25, flashes=25, noise=0.004):
    gain = rng.uniform(0.85, 1.15, (cameras, 1, 3)) * rng.uniform(0.9, 1.1, (cameras, 1, 3))
    output = rng.uniform(2000, 3000, (1, flashes, 3))
    truth = gain * output
    return truth, truth * (1 + rng.normal(0, noise, truth.shape))


def test_separable_fit_averages_the_readings_noise():
    rng = np.random.default_rng(1)
    truth, measured = _table(rng)
    fitted = separable_factors(measured)
    raw_err = np.abs(measured / truth - 1).max()
    fit_err = np.abs(fitted / truth - 1).max()
    # each fitted factor rests on 25 + 25 - 1 readings instead of one: ~sqrt(12) less noise
    assert fit_err < raw_err / 2.5, (fit_err, raw_err)
    r = separable_residual(measured, fitted)
    assert abs(r["measured_vs_factors_rel_rms"] - 0.004) < 0.001


def test_separable_fit_ignores_a_bad_shot_and_keeps_refused_cameras_out():
    rng = np.random.default_rng(2)
    truth, measured = _table(rng, noise=0.002)
    measured[7, 3] *= 1.3  # a glint on a target in one shot
    measured[11] = 0.0  # a refused camera
    fitted = separable_factors(measured)
    assert (fitted[11] == 0).all()
    ok = np.ones(len(truth), bool)
    ok[11] = False
    # the bad shot neither leaks into its camera's or flash's other factors nor survives itself
    assert np.abs(fitted[ok] / truth[ok] - 1).max() < 0.004
    worst = separable_residual(measured, fitted)["measured_vs_factors_worst"]
    assert worst == {"camera": 7, "flash": 3}


def test_separable_fit_needs_two_cameras():
    measured = np.full((3, 4, 3), 2.0)
    measured[1:] = 0.0
    assert np.array_equal(separable_factors(measured), measured)


def _calibration(measured, factors, model):
    cam = CameraCalibration(id=0, K=np.eye(3).tolist(), dist=[0.0] * 5, rms_px=0.1, poses_used=10,
                            R=np.eye(3).tolist(), t_m=[0.0, 0.0, 0.65])
    return Calibration([cam], factors, np.array([[0.0, 0.0, 0.65], [0.1, 0.0, 0.6]]), 0.65, "test",
                       measured, model)


def test_calibration_json_keeps_both_tables(tmp_path):
    measured = np.array([[[2.0, 2.1, 2.2], [3.0, 3.1, 3.2]]])
    factors = measured * 1.01
    path = tmp_path / "calibration.json"
    _calibration(measured, factors, "separable").save(path)
    back = load_calibration(path)
    assert back.model == "separable"
    assert np.array_equal(back.radiometric, factors) and np.array_equal(back.measured, measured)
    doc = json.loads(path.read_text())
    assert doc["radiometric"]["measured_vs_factors_rel_max"] == pytest.approx(1 - 1 / 1.01, abs=1e-12)


def test_calibration_json_refuses_a_bad_measured_table(tmp_path):
    measured = np.array([[[2.0, 2.1, 2.2], [3.0, 3.1, 3.2]]])
    path = tmp_path / "calibration.json"
    _calibration(measured, measured, "separable").save(path)
    doc = json.loads(path.read_text())
    doc["radiometric"]["measured_factors"] = [[[1.0, 2.0]]]
    path.write_text(json.dumps(doc))
    with pytest.raises(TvbtfError, match="measured_factors"):
        load_calibration(path)


def test_exposure_factors_are_chained_from_the_reference_level():
    """A ladder with a dark level below full flash power (factor 0.25): factors are measured
    both ways from the level of nominal factor 1, which keeps it, so HDR values stay in DN at
    factor 1 whatever levels are added below; the dark level alone holds the highlight."""
    from tvbtf.acquisition.footage import Sensor, reference_level
    from tvbtf.acquisition.hdr import clip_threshold, measure_exposure_factors, merge_bracket

    sensor = Sensor(64, 48)
    nominal = np.array([0.25, 1.0, 4.0, 16.0])
    true = np.array([0.2575, 1.0, 3.92, 16.32])  # each level off its nominal factor, as flashes are
    assert reference_level(nominal) == 1 and reference_level([1.0, 4.0]) == 0 and reference_level([2.0, 8.0]) == 0
    signal = np.full((48, 64), 150.0)  # DN at factor 1
    signal[:8, :8] = 30000.0  # a highlight: clipped at factor 1 and above, not at 0.25
    region = np.zeros((48, 64), bool)
    region[20:40, 20:40] = True
    span = sensor.white_level - sensor.black_level
    levels = [np.minimum(signal * f, span).astype(np.float64) for f in true]
    factors = measure_exposure_factors(levels, sensor, [region], nominal)
    np.testing.assert_allclose(factors, true, rtol=1e-12)
    assert factors[1] == 1.0
    merged = merge_bracket(levels, sensor, factors)
    assert merged.usable.all()
    np.testing.assert_allclose(merged.mosaic, signal, rtol=1e-6)
    assert (levels[1][:8, :8] >= clip_threshold(sensor)).all()


def test_beam_fit_recovers_a_flash_beam_from_the_bare_frame():
    """A flash's cos^n beam, aimed 3 degrees off the sample centre, seen on the bare frame's 48
    tiles (with their cos * falloff and 0.1 % noise, about what a tile's ~200 pixels average
    to): fit_beam's exp(a r^2 + bx x + by y) reproduces it over the whole sample (where the
    beam spans over 1 %), and the median over five cameras (flash_beams) keeps one whose frame
    reads 20 % off on one side from pulling it. Over 200 noise draws the worst error was
    0.18 % for one camera's fit (median 0.06 %) and 0.10 % pooled (median 0.03 %); the bounds
    add half that again. Without noise the model is exact to 0.01 %."""
    from tvbtf.acquisition.calibrate import beam_pattern, fit_beam, flash_beams, shading_function
    from tvbtf.acquisition.footage import Footage, Holder

    holder = Holder()
    tiles = np.array([((x0 + x1) / 2, (y0 + y1) / 2) for x0, y0, x1, y1 in holder.frame_tiles_mm()])
    flash = np.array([0.05, -0.03, 0.63])
    aim = np.radians(3.0)
    axis = -flash / np.linalg.norm(flash)
    axis = axis + np.array([np.sin(aim), 0.0, 0.0])
    axis /= np.linalg.norm(axis)

    def beam(points_mm):
        to_flash = flash - np.concatenate([points_mm / 1000.0, np.zeros((len(points_mm), 1))], 1)
        return (-(to_flash @ axis) / np.linalg.norm(to_flash, axis=1)) ** 3.0

    footage = Footage.__new__(Footage)
    footage.holder, footage.dome_radius_m, footage.flashes = holder, 0.65, [None]
    shade = shading_function(flash, np.eye(3), np.zeros(3), 0.65)(tiles[:, 0], tiles[:, 1])
    rng = np.random.default_rng(4)
    readings = {}
    for cam in range(5):
        lum = 0.35 * 2400 * shade * beam(tiles) * (1 + rng.normal(0, 0.001, len(tiles)))
        if cam == 3:
            lum = lum * np.where(tiles[:, 0] > 0, 1.2, 1.0)  # a camera that misreads one side
        readings[cam] = np.repeat(lum[None, :, None], 3, axis=2)
    gx, gy = np.meshgrid(np.linspace(-25, 25, 11), np.linspace(-25, 25, 11))
    sample = np.stack([gx.ravel(), gy.ravel()], 1)
    truth = beam(sample) / beam(np.zeros((1, 2)))
    assert truth.max() / truth.min() - 1 > 0.01  # the beam is worth calibrating
    one = beam_pattern(fit_beam(readings[0][0], tiles, shade), sample)
    assert np.abs(one / truth - 1).max() < 2.5e-3
    pooled = beam_pattern(flash_beams(footage, readings, flash[None])[0], sample)
    assert np.abs(pooled / truth - 1).max() < 1.5e-3
    assert np.isnan(fit_beam(readings[0][0][:5], tiles[:5], shade[:5])).all()  # too few tiles: no fit


def test_calibration_json_keeps_the_beam_and_reads_files_without_one(tmp_path):
    measured = np.array([[[2.0, 2.1, 2.2], [3.0, 3.1, 3.2]]])
    cal = _calibration(measured, measured, "separable")
    path = tmp_path / "calibration.json"
    cal.save(path)
    assert "flash_beam" not in json.loads(path.read_text())
    assert (load_calibration(path).beam_at(1, np.zeros((4, 2))) == 1).all()  # before the beam: even flashes
    cal.flash_beam = np.array([[-3e-6, 2e-5, 1e-4], [0.0, 0.0, 0.0]])
    cal.save(path)
    back = load_calibration(path)
    np.testing.assert_array_equal(back.flash_beam, cal.flash_beam)
    assert back.beam_at(0, np.array([[10.0, 0.0]])) == pytest.approx(np.exp(-3e-4 + 2e-4))
    doc = json.loads(path.read_text())
    doc["flash_beam"]["coefficients"] = [[0.0, 0.0]]
    path.write_text(json.dumps(doc))
    with pytest.raises(TvbtfError, match="flash_beam"):
        load_calibration(path)


def test_a_flash_beside_its_lens_rides_on_the_calibrated_pose():
    """footage.json's flash_offset_m is in the camera's frame: the flash sits at the calibrated
    centre plus the calibrated rotation's image of it; without an offset a flash at its camera's
    nominal position takes the calibrated centre, and any other flash keeps its nominal place."""
    from tvbtf.acquisition.calibrate import mounted_flash_position
    from tvbtf.acquisition.footage import Camera, Flash, Footage
    from tvbtf.acquisition.geometry import look_at, rotation_about

    pos = np.array([0.3, 0.1, 0.55])
    R_nom = look_at(pos)
    R_cal = rotation_about((0.2, 1, 0), np.radians(2)) @ R_nom
    centre = pos + [0.002, -0.001, 0.003]
    cal = CameraCalibration(id=0, K=np.eye(3).tolist(), dist=[0.0] * 5, rms_px=0.1, poses_used=10,
                            R=R_cal.tolist(), t_m=(-R_cal @ centre).tolist())
    offset = (0.0, -0.04, 0.0)
    footage = Footage.__new__(Footage)
    footage.cameras = [Camera(0, (0, 0), tuple(pos), R_nom.tolist(), 1000.0, (160, 120), 0, offset)]
    footage.flashes = [Flash(0, tuple(pos + R_nom.T @ offset))]
    nominal = np.array([f.position_m for f in footage.flashes])
    placed = mounted_flash_position(footage, cal, nominal)
    np.testing.assert_allclose(placed, centre + R_cal.T @ np.array(offset), atol=1e-12)
    assert 35 < 1000 * np.linalg.norm(placed - centre) < 45
    footage.cameras[0].flash_offset_m = None
    np.testing.assert_allclose(mounted_flash_position(footage, cal, nominal), nominal[0])  # not on this camera
    footage.flashes[0] = Flash(0, tuple(pos))
    np.testing.assert_allclose(mounted_flash_position(footage, cal, np.array([pos])), centre, atol=1e-12)
