"""The footage contract: footage.json validation and raw-shot reading refuse bad input clearly."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tvbtf.acquisition.footage import FOOTAGE_NAME, load_footage, read_raw
from tvbtf.format.errors import TvbtfError


@pytest.fixture()
def footage_json(sim_footage, tmp_path):
    """A copy of the simulated footage description in an otherwise empty folder."""
    folder = tmp_path / "f"
    folder.mkdir()
    shutil.copy(sim_footage / FOOTAGE_NAME, folder / FOOTAGE_NAME)
    return folder


def _edit(folder: Path, edit):
    path = folder / FOOTAGE_NAME
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


CASES = {
    "newer version": (lambda d: d.update(format_version=7), "format_version: footage format 7 is newer"),
    "unknown raw": (lambda d: d.update(raw_format="jpeg"), "raw_format: 'jpeg' is not one of"),
    "odd width": (lambda d: d["sensor"].update(width=321), "sensor.width: 321 must be even"),
    "black above white": (lambda d: d["sensor"].update(black_level=20000), "sensor.white_level: black 20000"),
    "cfa": (lambda d: d["sensor"].update(cfa="RGBG"), "sensor.cfa: 'RGBG' is not supported"),
    "camera order": (lambda d: d["dome"]["cameras"][3].update(id=9), "dome.cameras[3].id: must be 3"),
    "missing flash": (lambda d: d["dome"]["cameras"][2].update(flash=99), "dome.cameras[2].flash: flash 99 does not exist"),
    "not a rotation": (lambda d: d["dome"]["cameras"][1].update(rotation=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
                       "dome.cameras[1].rotation: is not a rotation matrix"),
    "nan focal": (lambda d: d["dome"]["cameras"][0].update(focal_px="NaN"), "dome.cameras[0].focal_px"),
    "three markers": (lambda d: d["holder"]["markers"].pop(), "holder.markers: has 3 markers"),
    "albedo above 1": (lambda d: d["holder"]["targets"][0].update(albedo=1.5), "holder.targets[0].albedo: 1.5 is above 1"),
    "exposures not increasing": (lambda d: d["exposures"].reverse(), "exposures: nominal exposure factors"),
    "ages not increasing": (lambda d: d["time"]["steps"].reverse(), "time.steps[1].age: ages must increase"),
    "negative age": (lambda d: d["time"]["steps"][0].update(age=-1), "time.steps[0].age: must not be negative"),
    "calibration file escapes": (lambda d: d["calibration"]["shots"][0].update(file="../x.dng"),
                                 "calibration.shots[0].file: '../x.dng' must be a plain relative path"),
    "missing dome": (lambda d: d.pop("dome"), "dome: missing"),
    # the simulator states a 40 mm mount above the lens: one in millimetres puts the flash metres off
    "flash offset in mm": (lambda d: d["dome"]["cameras"][4].update(flash_offset_m=[0, -40, 0]),
                           "dome.cameras[4].flash_offset_m: puts flash 4"),
    "flash offset of 2": (lambda d: d["dome"]["cameras"][4].update(flash_offset_m=[0, -0.04]),
                          "dome.cameras[4].flash_offset_m: must be a list of 3 numbers"),
}


def test_a_dome_without_flash_offsets_loads_as_before(footage_json):
    """footage.json written before the flash offset existed (or a dome whose flashes sit at their
    cameras) leaves it out: the cameras then carry none."""
    def drop(d):
        for cam in d["dome"]["cameras"]:
            cam.pop("flash_offset_m")
    _edit(footage_json, drop)
    assert all(c.flash_offset_m is None for c in load_footage(footage_json).cameras)


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_footage_json(footage_json, case):
    edit, needle = CASES[case]
    _edit(footage_json, edit)
    with pytest.raises(TvbtfError) as info:
        load_footage(footage_json)
    assert needle in str(info.value) and "footage.json" in str(info.value)


def test_missing_and_broken_footage_json(tmp_path):
    with pytest.raises(TvbtfError, match="not a footage folder"):
        load_footage(tmp_path / "nothing")
    (tmp_path / "f").mkdir()
    with pytest.raises(TvbtfError, match="footage.json: is missing"):
        load_footage(tmp_path / "f")
    (tmp_path / "f" / FOOTAGE_NAME).write_text("{broken")
    with pytest.raises(TvbtfError, match="not valid JSON"):
        load_footage(tmp_path / "f")


def test_bad_raw_shots(sim_footage, tmp_path):
    f = load_footage(sim_footage)
    good = f.shot_path(0, 1, 2, 0)
    data = good.read_bytes()
    cases = {"truncated.dng": data[: len(data) // 3], "empty.dng": b"", "garbage.dng": b"II*\0" + b"x" * 500}
    for name, blob in cases.items():
        path = tmp_path / name
        path.write_bytes(blob)
        with pytest.raises(TvbtfError) as info:
            read_raw(path, f.sensor)
        assert name in str(info.value)
    import cv2
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 12), np.uint16))
    with pytest.raises(TvbtfError, match="is 12 x 10 pixels, footage.json says 320 x 240"):
        read_raw(small, f.sensor)
    eight = tmp_path / "eight.png"
    cv2.imwrite(str(eight), np.zeros((240, 320), np.uint8))
    with pytest.raises(TvbtfError, match="16-bit single-channel"):
        read_raw(eight, f.sensor)
    with pytest.raises(TvbtfError, match="is missing"):
        read_raw(tmp_path / "nope.dng", f.sensor)
