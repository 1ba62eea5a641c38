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
