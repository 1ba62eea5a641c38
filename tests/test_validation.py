"""Every way a package can be wrong is refused with its own message naming the field or file."""

from __future__ import annotations

import copy
import json
import os
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tvbtf.format.errors import PackageError
from tvbtf.common.images import write_rgba
from tvbtf.package.io import open_package


def _clone(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "pkg"
    shutil.copytree(src, dst)
    return dst


def _edit_manifest(pkg: Path, edit) -> None:
    path = pkg / "manifest.json"
    data = json.loads(path.read_text())
    edit(data)
    # "INF" stands for 1e999: valid JSON text that parses to infinity (NaN has no JSON spelling).
    path.write_text(json.dumps(data).replace('"INF"', "1e999"))


def _refused(path, *needles):
    with pytest.raises(PackageError) as info:
        with open_package(path) as p:
            p.check_all()
    message = str(info.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message, message
    return message


def _set(path, value):
    def edit(data):
        obj = data
        for key in path[:-1]:
            obj = obj[key]
        obj[path[-1]] = value
    return edit


def _delete(path):
    def edit(data):
        obj = data
        for key in path[:-1]:
            obj = obj[key]
        del obj[path[-1]]
    return edit


MANIFEST_CASES = {
    "not a tvbtf manifest": (_set(["format"], "gltf"), ["format", "not a TV-BTF manifest"]),
    "newer format version": (_set(["format_version"], 99), ["format_version", "newer", "update tvbtf"]),
    "format version not an int": (_set(["format_version"], "1"), ["format_version", "integer"]),
    "unknown top-level field": (_set(["script"], "import os"), ["script", "unknown field"]),
    "missing material": (_delete(["material"]), ["material", "missing"]),
    "empty material name": (_set(["material", "name"], ""), ["material.name", "empty"]),
    "negative size": (_set(["sample", "size_mm"], [-5.0, 5.0]), ["sample.size_mm[0]", "positive"]),
    "size with three entries": (_set(["sample", "size_mm"], [5.0, 5.0, 1.0]), ["sample.size_mm", "3 entries"]),
    "absurd resolution": (_set(["sample", "resolution"], [100000, 100000]), ["sample.resolution[0]", "outside"]),
    "resolution mismatch": (_set(["sample", "resolution"], [13, 10]), ["step000/R_spatial.exr", "is 12 x 20 pixels, expected 13 x 20"]),
    "wrong colour space": (_set(["color_space"], "sRGB"), ["color_space", "linear-rec709"]),
    "cosine divided out": (_set(["value", "cosine"], "divided-out"), ["value.cosine", "included"]),
    "non-unit direction": (lambda d: d["views"]["vectors"].__setitem__(3, [0.1, 0.2, 0.9]),
                           ["views.vectors[3]", "not a unit vector"]),
    "infinite direction": (lambda d: d["lights"]["vectors"].__setitem__(2, ["INF", 0.0, 1.0]),
                      ["lights.vectors[2][0]", "not finite"]),
    "direction below the horizon": (lambda d: d["views"]["vectors"].__setitem__(1, [1.0, 0.0, 0.0]),
                                    ["views.vectors[1]", "below"]),
    "duplicate direction": (lambda d: d["views"]["vectors"].__setitem__(4, list(d["views"]["vectors"][5])),
                            ["views.vectors[5]", "duplicates views.vectors[4]"]),
    "direction with two coordinates": (lambda d: d["lights"]["vectors"].__setitem__(0, [0.0, 1.0]),
                                       ["lights.vectors[0]", "2 entries"]),
    "triangle index out of range": (lambda d: d["views"]["triangles"].__setitem__(0, [0, 1, 999]),
                                    ["views.triangles[0][2]", "outside"]),
    "flipped triangle": (lambda d: d["views"]["triangles"].__setitem__(0, d["views"]["triangles"][0][::-1]),
                         ["views.triangles", "counter-clockwise"]),
    "missing triangle": (lambda d: d["lights"]["triangles"].pop(7), ["lights.triangles"]),
    "ages not ascending": (_set(["time", "steps", 2, "age"], 5.0), ["time.steps[2].age", "strictly ascending"]),
    "infinite age": (_set(["time", "steps", 1, "age"], "INF"), ["time.steps[1].age", "not finite"]),
    "no steps": (_set(["time", "steps"], []), ["time.steps", "0 entries"]),
    "duplicate channel": (_set(["channels"], ["R", "R", "B"]), ["channels[1]", "duplicate"]),
    "bad channel name": (_set(["channels"], ["R", "G", "../B"]), ["channels[2]", "not a valid channel name"]),
    "factors count": (lambda d: d["factors"].pop(), ["factors", "expected one per step and channel"]),
    "factors out of order": (lambda d: d["factors"].insert(0, d["factors"].pop(1)),
                             ["factors[0]", "expected step 0 channel 'R'"]),
    "components mismatch": (_set(["factors", 0, "components"], 4), ["factors[0].singular_values", "5 values for 4"]),
    "too many components": (_set(["factors", 0, "components"], 5000), ["factors[0].components", "outside"]),
    "increasing singular values": (_set(["factors", 1, "singular_values", 1], 1e9),
                                   ["factors[1].singular_values[1]", "must not increase"]),
    "negative singular value": (_set(["factors", 1, "singular_values", 4], -1.0),
                                ["factors[1].singular_values[4]", "negative"]),
    "singular value is a string": (_set(["factors", 2, "singular_values", 0], "big"),
                                   ["factors[2].singular_values[0]", "number"]),
    "path with ..": (_set(["factors", 0, "mean", "path"], "../outside.exr"), ["factors[0].mean.path", "leaves the package"]),
    "absolute path": (_set(["factors", 0, "spatial", "path"], "/etc/passwd.exr"), ["factors[0].spatial.path", "relative"]),
    "backslash path": (_set(["factors", 0, "spatial", "path"], "step000\\R_spatial.exr"), ["relative POSIX"]),
    "not an exr": (_set(["factors", 0, "angular", "path"], "step000/R_angular.py"), ["factors[0].angular.path", "not an .exr"]),
    "same file twice": (_set(["factors", 1, "mean", "path"], "step000/R_mean.exr"), ["factors[1].mean.path", "already used"]),
    "bad sha256": (_set(["factors", 0, "mean", "sha256"], "xyz"), ["factors[0].mean.sha256", "hexadecimal"]),
    "wrong checksum": (_set(["factors", 3, "angular", "sha256"], "0" * 64), ["step001/R_angular.exr", "SHA-256"]),
    "wrong byte count": (_set(["factors", 0, "mean", "bytes"], 12), ["step000/R_mean.exr", "manifest.json says 12"]),
    "boolean as integer": (_set(["factors", 0, "components"], True), ["factors[0].components", "integer"]),
}


@pytest.mark.parametrize("case", sorted(MANIFEST_CASES))
def test_manifest_errors(case, random_package, tmp_path):
    edit, needles = MANIFEST_CASES[case]
    pkg = _clone(random_package, tmp_path)
    _edit_manifest(pkg, edit)
    _refused(pkg, *needles)


def test_messages_are_distinct():
    assert len({tuple(n) for _, n in MANIFEST_CASES.values()}) == len(MANIFEST_CASES)


def test_missing_manifest(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    (pkg / "manifest.json").unlink()
    _refused(pkg, "manifest.json", "is missing", "not a TV-BTF package")


def test_manifest_not_json(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    (pkg / "manifest.json").write_text('{"format": "tvbtf", ')
    _refused(pkg, "manifest.json", "not valid JSON", "line 1")


def test_manifest_with_nan_literal(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    text = (pkg / "manifest.json").read_text().replace('"format_version": 1', '"format_version": NaN', 1)
    (pkg / "manifest.json").write_text(text)
    _refused(pkg, "manifest.json", "NaN")


def test_missing_file(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    (pkg / "step002" / "G_spatial.exr").unlink()
    _refused(pkg, "step002/G_spatial.exr", "is missing")


def test_extra_file(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    (pkg / "step000" / "notes.txt").write_text("hello")
    _refused(pkg, "step000/notes.txt", "not listed in manifest.json")


def test_symlink_in_folder(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    target = pkg / "step000" / "R_mean.exr"
    moved = tmp_path / "elsewhere.exr"
    shutil.move(target, moved)
    os.symlink(moved, target)
    _refused(pkg, "R_mean.exr", "symbolic link")


def test_corrupt_byte_fails_checksum(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    f = pkg / "step001" / "B_spatial.exr"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    _refused(pkg, "step001/B_spatial.exr", "SHA-256 does not match")


def _rewrite_exr(pkg: Path, rel: str, image: np.ndarray) -> None:
    """Replace one EXR and fix its checksum and size in the manifest (a well-formed lie)."""
    import hashlib

    path = pkg / rel
    path.unlink()
    write_rgba(path, image)
    data = path.read_bytes()

    def edit(m):
        for entry in m["factors"]:
            for role in ("mean", "spatial", "angular"):
                if entry[role]["path"] == rel:
                    entry[role]["sha256"] = hashlib.sha256(data).hexdigest()
                    entry[role]["bytes"] = len(data)
    _edit_manifest(pkg, edit)


def test_nan_in_factor_image(random_package, tmp_path):
    from tvbtf.common.images import read_rgba

    pkg = _clone(random_package, tmp_path)
    rel = "step000/G_angular.exr"
    image = read_rgba((pkg / rel).read_bytes(), rel)
    image[3, 2, 1] = np.nan
    _rewrite_exr(pkg, rel, image)
    _refused(pkg, rel, "non-finite value")


def test_wrong_image_size(random_package, tmp_path):
    pkg = _clone(random_package, tmp_path)
    _rewrite_exr(pkg, "step000/R_spatial.exr", np.zeros((7, 7, 4), np.float32))
    _refused(pkg, "step000/R_spatial.exr", "is 7 x 7 pixels")


def test_file_that_is_not_an_exr(random_package, tmp_path):
    import hashlib

    pkg = _clone(random_package, tmp_path)
    rel = "step000/B_mean.exr"
    data = b"this is not an image at all" * 10
    (pkg / rel).write_bytes(data)

    def edit(m):
        m["factors"][2]["mean"].update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data))
    _edit_manifest(pkg, edit)
    _refused(pkg, rel, "not a readable OpenEXR image")


def test_nonexistent_package(tmp_path):
    _refused(tmp_path / "nothing-here.tvbtf", "does not exist")


def test_zero_byte_zip(tmp_path):
    path = tmp_path / "empty.tvbtf"
    path.write_bytes(b"")
    _refused(path, "empty.tvbtf", "not a valid .tvbtf zip")


def test_truncated_zip(random_zip, tmp_path):
    path = tmp_path / "cut.tvbtf"
    path.write_bytes(random_zip.read_bytes()[:5000])
    _refused(path, "cut.tvbtf", "not a valid .tvbtf zip")


def _zip_with(tmp_path, random_package, extra: list[tuple[zipfile.ZipInfo | str, bytes]], skip=()) -> Path:
    out = tmp_path / "crafted.tvbtf"
    with zipfile.ZipFile(out, "w") as zf:
        for p in sorted(random_package.rglob("*")):
            rel = p.relative_to(random_package).as_posix()
            if p.is_file() and rel not in skip:
                zf.write(p, rel)
        for info, data in extra:
            zf.writestr(info, data)
    return out


def test_zip_entry_escaping_the_folder(random_package, tmp_path):
    _refused(_zip_with(tmp_path, random_package, [("../../evil.exr", b"x")]), "../../evil.exr", "leaves the package")


def test_zip_absolute_entry(random_package, tmp_path):
    _refused(_zip_with(tmp_path, random_package, [("/tmp/evil.exr", b"x")]), "/tmp/evil.exr", "relative POSIX")


def test_zip_symlink_entry(random_package, tmp_path):
    info = zipfile.ZipInfo("step000/link.exr")
    info.external_attr = (0o120777 << 16)
    _refused(_zip_with(tmp_path, random_package, [(info, b"/etc/passwd")]), "link.exr", "symbolic link")


def test_zip_duplicate_entry(random_package, tmp_path):
    data = (random_package / "step000" / "R_mean.exr").read_bytes()
    with pytest.warns(UserWarning):
        path = _zip_with(tmp_path, random_package, [("step000/R_mean.exr", data)])
    _refused(path, "step000/R_mean.exr", "appears twice")


def test_zip_extra_entry(random_package, tmp_path):
    _refused(_zip_with(tmp_path, random_package, [("run_me.py", b"print(1)")]), "run_me.py", "not listed")


def test_zip_missing_entry(random_package, tmp_path):
    path = _zip_with(tmp_path, random_package, [], skip={"step001/G_mean.exr"})
    _refused(path, "step001/G_mean.exr", "is missing")


def test_zip_decompression_bomb(random_package, tmp_path):
    info = zipfile.ZipInfo("bomb.exr")
    info.compress_type = zipfile.ZIP_DEFLATED
    _refused(_zip_with(tmp_path, random_package, [(info, b"\0" * (64 << 20))]), "bomb.exr", "decompression bomb")


def test_valid_packages_open(random_package, random_zip):
    for path in (random_package, random_zip):
        with open_package(path) as p:
            p.check_all()
            assert p.manifest.material_name == "random-test"
