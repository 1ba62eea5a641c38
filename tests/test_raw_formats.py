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
from tvbtf.acquisition.hdr import bayer_masks, demosaic_float, demosaic_gradient_corrected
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
    # the sites each pattern puts each colour on, and every demosaicing gives back the patches
    masks = bayer_masks(32, 48, pattern)
    assert np.array_equal(masks.sum(axis=0), np.ones((32, 48)))
    assert [masks[c][:2, :2].sum() for c in range(3)] == [1, 2, 1]
    assert "RGB"[int(np.argmax(masks[:, 0, 0]))] == pattern[0]
    want = rgb * 0.8 * span
    for got in (demosaic(back, sensor), demosaic_float(back - sensor.black_level, pattern=pattern)[0],
                demosaic_gradient_corrected(back - sensor.black_level, pattern=pattern)[0]):
        for k in range(4):  # quadrant interiors (each demosaicing mixes only within 2 px of an edge)
            y0, x0 = (k // 2) * 16 + 3, (k % 2) * 24 + 3
            assert np.allclose(got[y0:y0 + 10, x0:x0 + 18], want[y0:y0 + 10, x0:x0 + 18], rtol=0, atol=1.0), (pattern, k)


def _grey_detail(fx, fy, h=64, w=64):
    """A fine sinusoidal pattern, the same in every channel up to gain and offset: the
    correlated detail (a highlight, a scratch) that gradient correction is for."""
    y, x = np.mgrid[0:h, 0:w]
    base = np.sin(x / fx) * np.cos(y / fy) + 2
    return np.stack([0.8 * base, base, 1.2 * base + 0.1], -1).astype(np.float32)


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_gradient_corrected_demosaicing_is_sharper_than_bilinear(pattern):
    # measured RMS error ratio 0.56-0.64 over five frequencies (1.5-6 px periods / 2 pi) and the
    # four patterns, borders included; 0.75 leaves the margin
    for fx, fy in ((1.5, 2.5), (2.0, 3.0), (4.0, 6.0)):
        img = _grey_detail(fx, fy)
        mosaic = (img * np.moveaxis(bayer_masks(64, 64, pattern), 0, -1)).sum(-1).astype(np.float32)
        bilinear = demosaic_float(mosaic, pattern=pattern)[0]
        sharp = demosaic_gradient_corrected(mosaic, pattern=pattern)[0]
        ratio = np.sqrt(np.mean((sharp - img) ** 2) / np.mean((bilinear - img) ** 2))
        assert ratio < 0.75, (pattern, fx, fy, ratio)


# Malvar, He & Cutler (2004), Fig. 2, as (dy, dx): weight (x 1/8) offsets about the site: the
# value of `want` at a site that recorded `have`. "row" is a green site whose row holds `want`.
_MHC_TAPS = {
    "G at R/B": {(0, 0): 4, (0, 1): 2, (0, -1): 2, (1, 0): 2, (-1, 0): 2, (0, 2): -1, (0, -2): -1, (2, 0): -1, (-2, 0): -1},
    "R/B at G, row": {(0, 0): 5, (0, 1): 4, (0, -1): 4, (0, 2): -1, (0, -2): -1, (1, 1): -1, (1, -1): -1, (-1, 1): -1,
                      (-1, -1): -1, (2, 0): 0.5, (-2, 0): 0.5},
    "R/B at B/R": {(0, 0): 6, (1, 1): 2, (1, -1): 2, (-1, 1): 2, (-1, -1): 2, (0, 2): -1.5, (0, -2): -1.5, (2, 0): -1.5,
                   (-2, 0): -1.5},
}


def _mhc_by_hand(mosaic, pattern):
    """The published filters applied pixel by pixel (interior only: 2 px borders are left 0)."""
    h, w = mosaic.shape
    colour_at = lambda y, x: pattern[(y % 2) * 2 + x % 2]  # noqa: E731
    out = np.zeros((h, w, 3))
    for y in range(2, h - 2):
        for x in range(2, w - 2):
            have = colour_at(y, x)
            for c, want in enumerate("RGB"):
                if want == have:
                    out[y, x, c] = mosaic[y, x]
                    continue
                if want == "G":
                    taps = _MHC_TAPS["G at R/B"]
                elif have != "G":
                    taps = _MHC_TAPS["R/B at B/R"]
                else:
                    taps = dict(_MHC_TAPS["R/B at G, row"])
                    if colour_at(y, x + 1) != want:  # `want` lies above and below: the column filter
                        taps = {(dx, dy): v for (dy, dx), v in taps.items()}
                out[y, x, c] = sum(v * mosaic[y + dy, x + dx] for (dy, dx), v in taps.items()) / 8
    return out


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_gradient_corrected_demosaicing_applies_the_published_filters(pattern):
    mosaic = np.random.default_rng(3).random((12, 14)).astype(np.float32)
    got, valid = demosaic_gradient_corrected(mosaic, pattern=pattern)
    assert np.allclose(got[2:-2, 2:-2], _mhc_by_hand(mosaic, pattern)[2:-2, 2:-2], rtol=0, atol=1e-5)
    assert (valid == 1).all()


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_gradient_corrected_demosaicing_keeps_clipped_pixels_out(pattern):
    # an unusable (clipped) pixel holding a huge value: within its 5 x 5 neighbourhood the
    # result is the weighted bilinear one, which never reads it; farther away it is untouched
    img = _grey_detail(2.0, 3.0, 32, 32)
    mosaic = (img * np.moveaxis(bayer_masks(32, 32, pattern), 0, -1)).sum(-1).astype(np.float32)
    clean, _ = demosaic_gradient_corrected(mosaic.copy(), np.ones((32, 32), np.float32), pattern)
    for y, x in ((16, 15), (0, 0), (31, 1)):  # inside, and at the borders
        hot = mosaic.copy()
        hot[y, x] = 1e6
        weights = np.ones((32, 32), np.float32)
        weights[y, x] = 0
        got, valid = demosaic_gradient_corrected(hot, weights, pattern)
        bilinear, bilinear_valid = demosaic_float(hot, weights, pattern)
        assert np.array_equal(valid, bilinear_valid)
        assert got.max() < 10
        near = np.zeros((32, 32), bool)
        near[max(y - 2, 0):y + 3, max(x - 2, 0):x + 3] = True
        assert np.array_equal(got[near], bilinear[near])
        assert np.array_equal(got[~near], clean[~near])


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
    # GGX steel as in conftest's processed footage, whose bounds these are (its docstring says why)
    simulate(out, SimConfig(material="rust", lobes="ggx", dome="tiny", steps=1, resolution=16, exposures=4, seed=0,
                            cfa="BGGR", sample_shift_mm=0.0, sample_rotation_deg=0.0))
    assert load_footage(out).sensor.cfa == "BGGR"
    cal = calibrate(out)
    import acquisition_bounds as bounds

    truth = calibration_vs_truth(cal, out)
    assert not bounds.calibration_outside(truth), truth
    rectify(out, tmp_path / "rect", resolution=16, register=False)
    r = rectified_vs_truth(tmp_path / "rect", out)
    assert not bounds.rectified_outside(r), r
