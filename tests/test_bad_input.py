"""The bad-input catalogue: one case per row, each run through the real command line.

Every case must end with exit status 2, exactly one stderr line `tvbtf: error: <where>:
<problem>` naming the file (or option) and the problem, no traceback, and no output that
looks complete. Cases cover packages, Bonn .btf files, footage, rectified data, matrices and
arguments; more specific behaviour (skip-bad reports, resuming) lives in the stage tests.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from test_validation import _set  # edit one manifest field by its path

ROOT = Path(__file__).resolve().parent.parent


def run(*args, timeout=600):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "backend")}
    return subprocess.run([sys.executable, "-m", "tvbtf.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=env)


def assert_refused(proc, *needles):
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1 and lines[0].startswith("tvbtf: error: "), proc.stderr[-2000:]
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


# ----------------------------------------------------------------------------- packages


@pytest.fixture
def folder_package(random_zip, tmp_path) -> Path:
    out = tmp_path / "pkg"
    assert run("convert", random_zip, out).returncode == 0
    return out


def _edit_manifest(pkg: Path, change):
    path = pkg / "manifest.json"
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest))


MANIFEST_CASES = {
    "newer_format_version": (_set(["format_version"], 99), "format_version"),
    "nan_age": (lambda m: m["time"]["steps"][1].__setitem__("age", math.nan), "age"),
    "negative_resolution": (_set(["sample", "resolution"], [-12, 10]), "resolution"),
    "absurd_resolution": (_set(["sample", "resolution"], [1_000_000, 1_000_000]), "resolution"),
    "non_monotonic_ages": (lambda m: m["time"]["steps"][2].__setitem__("age", 5.0), "age"),
    "duplicate_direction": (lambda m: m["views"]["vectors"].__setitem__(1, m["views"]["vectors"][0]), "views"),
    "non_unit_direction": (lambda m: m["lights"]["vectors"].__setitem__(2, [0.0, 0.0, 2.0]), "lights"),
    "unknown_field": (lambda m: m.__setitem__("script", "import os"), "script"),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_package_manifest_cases(folder_package, case):
    change, needle = MANIFEST_CASES[case]
    _edit_manifest(folder_package, change)
    assert_refused(run("info", folder_package), "manifest.json", needle)


def test_package_missing_member(folder_package):
    (folder_package / "step001" / "G_spatial.exr").unlink()
    assert_refused(run("info", folder_package), "step001/G_spatial.exr")


def test_package_extra_file(folder_package):
    (folder_package / "step000" / "notes.txt").write_text("hello")
    assert_refused(run("info", folder_package), "notes.txt")


def test_package_member_replaced_by_another(folder_package):
    shutil.copy(folder_package / "step000" / "R_mean.exr", folder_package / "step000" / "R_spatial.exr")
    assert_refused(run("info", folder_package), "R_spatial.exr")


def test_package_symlinked_member(folder_package, tmp_path):
    target = folder_package / "step000" / "R_mean.exr"
    outside = tmp_path / "outside.exr"
    shutil.move(target, outside)
    target.symlink_to(outside)
    assert_refused(run("info", folder_package), "R_mean.exr")


def test_package_zero_byte_zip(tmp_path):
    empty = tmp_path / "empty.tvbtf"
    empty.write_bytes(b"")
    assert_refused(run("info", empty), "empty.tvbtf")


def test_package_truncated_zip(random_zip, tmp_path):
    cut = tmp_path / "cut.tvbtf"
    cut.write_bytes(random_zip.read_bytes()[: random_zip.stat().st_size // 2])
    assert_refused(run("info", cut), "cut.tvbtf")


def test_package_missing(tmp_path):
    assert_refused(run("info", tmp_path / "nothing.tvbtf"), "nothing.tvbtf")


# ----------------------------------------------------------------------------- Bonn .btf


def test_bonn_zero_byte(tmp_path):
    f = tmp_path / "empty.btf"
    f.write_bytes(b"")
    assert_refused(run("import-btf", f, tmp_path / "o.tvbtf"), "empty.btf")
    assert not (tmp_path / "o.tvbtf").exists()


def test_bonn_wrong_signature(tmp_path):
    f = tmp_path / "other.btf"
    f.write_bytes(b"!NOTABTF" + bytes(200))
    assert_refused(run("import-btf", f, tmp_path / "o.tvbtf"), "other.btf")
    assert not (tmp_path / "o.tvbtf").exists()


def test_bonn_truncated(random_zip, tmp_path):
    full = tmp_path / "full.btf"
    assert run("export-btf", random_zip, full, "--step", "1").returncode == 0
    cut = tmp_path / "cut.btf"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size - 1000])
    assert_refused(run("import-btf", cut, tmp_path / "o.tvbtf"), "cut.btf")
    assert not (tmp_path / "o.tvbtf").exists()


# ----------------------------------------------------------------------------- arguments and outputs


@pytest.mark.parametrize("args,needle", [
    (["decode", "PKG", "--view", "north", "--light", "0,0", "--age", "0", "--out", "OUT.exr"], "--view"),
    (["decode", "PKG", "--view", "0,0", "--light", "0,0", "--age", "nan", "--out", "OUT.exr"], "age"),
    (["decode", "PKG", "--view", "0,0", "--light", "0,0", "--age", "0", "--out", "FILE/x.exr"], "afile: is not a folder"),
    (["decode", "PKG", "--view", "95,0", "--light", "0,0", "--age", "0", "--out", "OUT.exr"], "polar angle 95 is outside"),
    (["decode", "PKG", "--view", "0,0", "--light", "-10,0", "--age", "0", "--out", "OUT.exr"], "--light: polar angle -10"),
    (["export-btf", "PKG", "OUT.btf", "--step", "7"], "step"),
    (["compress", "MISSING", "OUT"], "missing"),
    (["assemble", "MISSING", "OUT", "--memory-budget", "1G"], "missing"),
])
def test_argument_cases(random_zip, tmp_path, args, needle):
    blocker = tmp_path / "afile"
    blocker.write_text("not a folder")
    subst = {"PKG": str(random_zip), "OUT.exr": str(tmp_path / "o.exr"), "OUT.btf": str(tmp_path / "o.btf"),
             "OUT": str(tmp_path / "o"), "MISSING": str(tmp_path / "missing"), "FILE/x.exr": str(blocker / "x.exr")}
    assert_refused(run(*[subst.get(a, a) for a in args]), needle)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("o")]


# ----------------------------------------------------------------------------- footage and rectified data


@pytest.fixture
def footage(processed_footage, tmp_path) -> Path:
    from conftest import clone_tree

    return clone_tree(processed_footage[0], tmp_path / "footage")


def _a_shot(footage: Path) -> Path:
    # early in rectify's order (step 0, camera 3): a refusal need not wait for the shots before it
    return sorted((footage / "steps" / "S00").rglob("*_E2.dng"))[3]


def test_footage_missing_shot(footage, tmp_path):
    shot = _a_shot(footage)
    shot.unlink()
    assert_refused(run("rectify", footage, tmp_path / "rect", "--resolution", "16"), shot.name, "missing")
    assert not (tmp_path / "rect" / "index.json").exists()


def test_footage_zero_byte_shot(footage, tmp_path):
    shot = _a_shot(footage)
    shot.unlink()
    shot.write_bytes(b"")
    assert_refused(run("rectify", footage, tmp_path / "rect", "--resolution", "16"), shot.name)
    assert not (tmp_path / "rect" / "index.json").exists()


def test_footage_truncated_dng(footage, tmp_path):
    shot = _a_shot(footage)
    data = shot.read_bytes()
    shot.unlink()
    shot.write_bytes(data[: len(data) // 3])
    assert_refused(run("rectify", footage, tmp_path / "rect", "--resolution", "16"), shot.name)
    assert not (tmp_path / "rect" / "index.json").exists()


def test_footage_description_missing(footage, tmp_path):
    (footage / "footage.json").unlink()
    assert_refused(run("calibrate", footage), "footage.json")


def test_footage_counts_disagree(footage, tmp_path):
    path = footage / "footage.json"
    desc = json.loads(path.read_text())
    path.unlink()
    last = desc["time"]["steps"][-1]
    desc["time"]["steps"].append({"age": last["age"] + 10, "label": "later"})  # a step with no shots
    path.write_text(json.dumps(desc))
    proc = run("rectify", footage, tmp_path / "rect", "--resolution", "16")
    assert_refused(proc)
    assert not (tmp_path / "rect" / "index.json").exists()


def test_full_disk_leaves_no_package(tmp_path):
    """A disk that fills up mid-write (simulated by a file-size limit, EFBIG like ENOSPC)."""
    import resource
    import signal

    def small_disk():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a failing write() instead of a kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    out = tmp_path / "full.tvbtf"
    env = {**os.environ, "PYTHONPATH": str(ROOT / "backend")}
    proc = subprocess.run([sys.executable, "-m", "tvbtf.cli", "synth", str(out), "--material", "rust", "--dome", "tiny",
                           "--resolution", "16", "--components", "4"], capture_output=True, text=True, timeout=300,
                          env=env, preexec_fn=small_disk)
    assert_refused(proc, "full.tvbtf", "cannot write")
    assert not list(tmp_path.iterdir())  # neither the package nor a temporary file is left


def test_footage_shot_of_another_bit_depth(footage, tmp_path):
    """A 16-bit shot in footage that declares a 14-bit sensor."""
    import numpy as np
    from tvbtf.acquisition.footage import _dng_bytes, load_footage

    desc_path = footage / "footage.json"
    desc = json.loads(desc_path.read_text())
    desc_path.unlink()
    desc["sensor"]["bits"] = 14  # what the simulated sensor is: white level 16383
    desc_path.write_text(json.dumps(desc))
    sensor = load_footage(footage).sensor
    shot = _a_shot(footage)
    shot.unlink()
    shot.write_bytes(_dng_bytes(np.full((sensor.height, sensor.width), 60000, np.uint16), sensor))
    assert_refused(run("rectify", footage, tmp_path / "rect", "--resolution", "16"), shot.name, "14-bit")
    assert not (tmp_path / "rect" / "index.json").exists()


@pytest.fixture
def rectified(processed_footage, tmp_path) -> Path:
    from conftest import clone_tree

    return clone_tree(processed_footage[1], tmp_path / "rect")


def _an_image(rect: Path) -> Path:
    return rect / "S01" / "V004" / "L007.exr"


def test_rectified_image_with_nan(rectified, tmp_path):
    import numpy as np
    from tvbtf.common.images import read_rgba, write_rgba

    image = _an_image(rectified)
    pixels = read_rgba(image.read_bytes(), str(image))
    pixels[3, 5, 1] = np.nan
    image.unlink()
    write_rgba(image, pixels)
    assert_refused(run("assemble", rectified, tmp_path / "m"), "L007.exr", "NaN")
    assert not (tmp_path / "m" / "matrices.json").exists()


def test_rectified_image_of_the_wrong_size(rectified, tmp_path):
    import numpy as np
    from tvbtf.common.images import write_rgba

    image = _an_image(rectified)
    image.unlink()
    write_rgba(image, np.ones((8, 8, 4), np.float32))
    assert_refused(run("assemble", rectified, tmp_path / "m"), "L007.exr", "8 x 8")
    assert not (tmp_path / "m" / "matrices.json").exists()


def test_rectified_index_missing(rectified, tmp_path):
    (rectified / "rectified.json").unlink()
    assert_refused(run("assemble", rectified, tmp_path / "m"), "rectified.json", "missing")
    assert not (tmp_path / "m").exists()


@pytest.fixture
def matrices(processed_footage, tmp_path_factory) -> Path:
    from tvbtf.compression.assemble import assemble

    out = tmp_path_factory.mktemp("bad_matrices") / "m"
    assemble(processed_footage[1], out, memory_budget=64 << 20)
    return out


def test_matrices_from_a_newer_version(matrices, tmp_path):
    import shutil as sh

    m = tmp_path / "m"
    sh.copytree(matrices, m)
    doc = json.loads((m / "matrices.json").read_text())
    doc["format_version"] = 7
    (m / "matrices.json").write_text(json.dumps(doc))
    assert_refused(run("compress", m, tmp_path / "o.tvbtf"), "matrices.json", "newer")
    assert not (tmp_path / "o.tvbtf").exists()


def test_matrices_with_an_array_missing(matrices, tmp_path):
    import shutil as sh

    m = tmp_path / "m"
    sh.copytree(matrices, m)
    sh.rmtree(m / "S01_G.zarr")
    assert_refused(run("compress", m, tmp_path / "o.tvbtf"), "S01_G.zarr")
    assert not (tmp_path / "o.tvbtf").exists()


def test_matrices_with_a_torn_chunk(matrices, tmp_path):
    import shutil as sh

    m = tmp_path / "m"
    sh.copytree(matrices, m)
    chunk = sorted((m / "S02_B.zarr" / "c").rglob("*"))[-1]
    chunk.write_bytes(chunk.read_bytes()[:100])
    assert_refused(run("compress", m, tmp_path / "o.tvbtf"), "S02_B.zarr")
    assert not (tmp_path / "o.tvbtf").exists()


def test_unwritable_output_folder(random_zip, tmp_path):
    """A folder no one may create files in, root included (the permission bits would not stop root)."""
    assert_refused(run("convert", random_zip, "/proc/tvbtf-out.tvbtf"), "/proc", "cannot write")


def test_memory_budget_that_is_not_a_size(tmp_path):
    assert_refused(run("assemble", tmp_path, tmp_path / "o", "--memory-budget", "lots"), "--memory-budget", "lots")


# ----------------------------------------------------------------------------- inputs that do not belong together


@pytest.fixture(scope="module")
def rust_packages(tmp_path_factory) -> dict:
    """Packages straight from the rust model: the footage's 3 steps at 8 texels, the model's own
    4 steps, and 3 steps on the small dome's 52 directions (the footage has the tiny dome's 25)."""
    out = tmp_path_factory.mktemp("mismatch")
    made = {}
    for name, args in {"steps3": ["--steps", "3", "--dome", "tiny"], "steps4": ["--dome", "tiny"],
                       "small_dome": ["--steps", "3", "--dome", "small"]}.items():
        path = out / f"{name}.tvbtf"
        proc = run("synth", path, "--material", "rust", "--resolution", "8", "--components", "4", *args)
        assert proc.returncode == 0, proc.stderr
        made[name] = path
    return made


def test_eval_against_footage_of_other_steps(rust_packages, processed_footage):
    assert_refused(run("eval", rust_packages["steps4"], "--reference", processed_footage[0]),
                   "--reference", "has 3 aging steps, the package 4")


def test_eval_against_footage_of_another_dome(rust_packages, processed_footage):
    assert_refused(run("eval", rust_packages["small_dome"], "--reference", processed_footage[1]),
                   "--reference", "has 25 views, the package 52")


def test_eval_against_rectified_data_of_another_resolution(rust_packages, processed_footage, tmp_path):
    footage, rect = processed_footage
    assert_refused(run("eval", rust_packages["steps3"], "--reference", rect),
                   "--reference", "rectified at 16 x 16 texels, the package at 8 x 8")
    assert_refused(run("eval", rust_packages["steps3"], "--reference", footage, "--unclipped-in", rect),
                   "--unclipped-in", "rectified at 16 x 16 texels, the package at 8 x 8")


def test_montage_of_another_footages_rectified_data(rectified, processed_footage, tmp_path):
    index = json.loads((rectified / "rectified.json").read_text())
    index["time"]["steps"] = index["time"]["steps"][:2]
    (rectified / "rectified.json").unlink()  # a hard link to the fixture's: replace, never edit in place
    (rectified / "rectified.json").write_text(json.dumps(index))
    assert_refused(run("montage", processed_footage[0], tmp_path / "o.png", "--rectified", rectified),
                   "--rectified", "holds 2 aging steps of 25 views", "3 of 25")
    assert not (tmp_path / "o.png").exists()


def test_calibration_of_another_dome(footage, tmp_path):
    """A calibration.json of a dome with other camera counts (here: its last camera dropped)."""
    doc = json.loads((footage / "calibration.json").read_text())
    doc["cameras"] = doc["cameras"][:-1]
    doc["radiometric"] = {k: (v[:-1] if isinstance(v, list) else v) for k, v in doc["radiometric"].items()}
    other = tmp_path / "foreign-calibration.json"
    other.write_text(json.dumps(doc))
    for args in (["register", footage, "--resolution", "16", "--out", tmp_path / "o.json"],
                 ["rectify", footage, tmp_path / "o", "--resolution", "16"]):
        assert_refused(run(*args, "--calibration", other), "foreign-calibration.json",
                       "calibrates 24 cameras and 25 flashes", "has 25 and 25")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("o")]
