"""Camera raws of every Bayer pattern (issue 18, item 4): the simulator writes RGGB, BGGR,
GRBG and GBRG DNGs whose CFA tag LibRaw reads back; decoding and both demosaicings put each
colour where it belongs; footage.json may leave the CFA pattern and the black and white
levels to the raw's metadata; and a BGGR dome goes through calibration and rectification
as accurately as the RGGB fixture.

Not tested: a non-DNG raw (CR2, NEF, ARW, ...). read_raw hands every LibRaw format to the
same rawpy path as DNG, but nothing installable here writes one (pidng writes DNG only, and
LibRaw itself only reads), and no sample camera file ships with the project."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tvbtf.acquisition.footage import CFA_PATTERNS, Sensor, demosaic, load_footage, raw_metadata, read_raw, write_raw
from tvbtf.acquisition.hdr import bayer_masks, demosaic_float
from tvbtf.format.errors import TvbtfError
from tvbtf.simulation.simulate import mosaic_rgb

COLOURS = np.array([[0.9, 0.2, 0.1], [0.1, 0.8, 0.3], [0.2, 0.3, 0.95], [0.5, 0.5, 0.5]])


def _patches(h=32, w=48):
    """Four flat colour quadrants (relative 0..1)."""
    rgb = np.empty((h, w, 3))
    for k, colour in enumerate(COLOURS):
        rgb[(k // 2) * h // 2:(k // 2 + 1) * h // 2, (k % 2) * w // 2:(k % 2 + 1) * w // 2] = colour
    return rgb


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_each_bayer_pattern_round_trips_through_a_dng(pattern, tmp_path):
    sensor = Sensor(48, 32, cfa=pattern)
    rgb = _patches()
    span = sensor.white_level - sensor.black_level
    mosaic = np.rint(mosaic_rgb(rgb, pattern) * 0.8 * span + sensor.black_level).astype(np.uint16)
    path = tmp_path / "shot.dng"
    write_raw(path, mosaic, sensor, "dng")
    meta = raw_metadata(path)
    assert meta == {"cfa": pattern, "black_level": sensor.black_level, "white_level": sensor.white_level, "bits": 14}
    back = read_raw(path, sensor)
    assert np.array_equal(back, mosaic.astype(np.float32))
    # a reader expecting another pattern refuses the file instead of swapping colours
    other = next(p for p in CFA_PATTERNS if p != pattern)
    with pytest.raises(TvbtfError, match=f"has CFA pattern {pattern}, expected {other}"):
        read_raw(path, Sensor(48, 32, cfa=other))
    # the sites each pattern puts each colour on, and both demosaicings give back the patches
    masks = bayer_masks(32, 48, pattern)
    assert np.array_equal(masks.sum(axis=0), np.ones((32, 48)))
    assert [masks[c][:2, :2].sum() for c in range(3)] == [1, 2, 1]
    assert "RGB"[int(np.argmax(masks[:, 0, 0]))] == pattern[0]
    want = rgb * 0.8 * span
    for got in (demosaic(back, sensor), demosaic_float(back - sensor.black_level, pattern=pattern)[0]):
        for k in range(4):  # quadrant interiors (bilinear demosaicing mixes only at the edges)
            y0, x0 = (k // 2) * 16 + 3, (k % 2) * 24 + 3
            assert np.allclose(got[y0:y0 + 10, x0:x0 + 18], want[y0:y0 + 10, x0:x0 + 18], rtol=0, atol=1.0), (pattern, k)


def _footage_without(tmp_path, src, keys):
    dst = tmp_path / "footage"
    shutil.copytree(src, dst, copy_function=os.link)
    doc = json.loads((dst / "footage.json").read_text())
    expected = {k: doc["sensor"][k] for k in keys}
    for k in keys:
        del doc["sensor"][k]
    (dst / "footage.json").unlink()
    (dst / "footage.json").write_text(json.dumps(doc))
    return dst, expected


def test_sensor_levels_and_pattern_come_from_the_raw_when_footage_json_leaves_them_out(sim_footage, tmp_path):
    keys = ("cfa", "black_level", "white_level")
    folder, expected = _footage_without(tmp_path, sim_footage, keys)
    f = load_footage(folder)
    assert {k: getattr(f.sensor, k) for k in keys} == expected


def test_png_raws_need_their_sensor_fields(tmp_path):
    from tvbtf.simulation.simulate import SimConfig, build_dome

    footage, _ = build_dome(SimConfig(dome="tiny", resolution=8, exposures=1, raw="png"))
    doc = footage.to_dict()
    del doc["sensor"]["cfa"]
    folder = tmp_path / "f"
    folder.mkdir()
    (folder / "footage.json").write_text(json.dumps(doc))
    with pytest.raises(TvbtfError, match="sensor.cfa: missing"):
        load_footage(folder)


@pytest.mark.slow
def test_a_bggr_dome_calibrates_and_rectifies_like_an_rggb_one(tmp_path):
    """The whole acquisition on BGGR raws (the fixture's configuration, one step): against
    ground truth within the bounds test_acquisition holds the RGGB fixture to."""
    from tvbtf.acquisition.calibrate import calibrate
    from tvbtf.acquisition.rectify import rectify
    from tvbtf.quality.evaluate import calibration_vs_truth, rectified_vs_truth
    from tvbtf.simulation.simulate import SimConfig, simulate

    out = tmp_path / "footage"
    simulate(out, SimConfig(material="rust", dome="tiny", steps=1, resolution=16, exposures=4, seed=0, cfa="BGGR",
                            sample_shift_mm=0.0, sample_rotation_deg=0.0))
    assert load_footage(out).sensor.cfa == "BGGR"
    cal = calibrate(out)
    import acquisition_bounds as bounds

    truth = calibration_vs_truth(cal, out)
    assert not bounds.calibration_outside(truth), truth
    rectify(out, tmp_path / "rect", resolution=16, register=False)
    r = rectified_vs_truth(tmp_path / "rect", out)
    assert not bounds.rectified_outside(r), r
