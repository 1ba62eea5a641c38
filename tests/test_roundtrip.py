"""Round trips: folder <-> zip (byte for byte) and package <-> Bonn UBO2014 .btf (same values)."""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tvbtf.common.directions import dome_subset
from tvbtf.format.bonn import BonnBTF, BonnChannel, parse_bonn, read_bonn, write_bonn
from tvbtf.format.errors import PackageError
from tvbtf.package.interop import bonn_to_content, export_btf, import_btf, package_to_bonn
from tvbtf.package.io import copy_package, open_package, write_package
from tvbtf.simulation.synth import random_content


def _files(path: Path) -> dict[str, bytes]:
    if path.is_dir():
        return {p.relative_to(path).as_posix(): p.read_bytes() for p in path.rglob("*") if p.is_file()}
    with zipfile.ZipFile(path) as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def test_folder_zip_folder_is_byte_identical(random_package, tmp_path):
    z = copy_package(random_package, tmp_path / "a.tvbtf")
    f = copy_package(z, tmp_path / "b")
    assert _files(random_package) == _files(z) == _files(f)
    with zipfile.ZipFile(z) as zf:
        assert zf.namelist()[0] == "manifest.json"


def test_writer_is_deterministic(tmp_path):
    a = write_package(tmp_path / "a.tvbtf", random_content())
    b = write_package(tmp_path / "b.tvbtf", random_content())
    assert a.read_bytes() == b.read_bytes()


def test_existing_output_is_kept_unless_overwrite(random_package, tmp_path):
    from tvbtf.format.errors import TvbtfError

    out = copy_package(random_package, tmp_path / "c.tvbtf")
    before = out.read_bytes()
    with pytest.raises(TvbtfError, match="already exists"):
        copy_package(random_package, out)
    assert out.read_bytes() == before
    copy_package(random_package, out, overwrite=True)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def _reconstruct_all(pkg_path, step=0):
    with open_package(pkg_path) as pkg:
        return np.stack([pkg.factors(step, c).reconstruct() for c in range(3)])


@pytest.mark.parametrize("half", [False, True])
def test_package_to_bonn_and_back(random_package, tmp_path, half):
    btf = tmp_path / "x.btf"
    assert export_btf(open_package(random_package), 1, btf, half=half) == 0.0  # no analytic layer: exact
    back = import_btf(btf, tmp_path / "back.tvbtf", material="back", age=10.0, unit="min")
    want = _reconstruct_all(random_package, 1)
    got = _reconstruct_all(back)
    rel = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert rel < (2e-3 if half else 2e-6), rel
    with open_package(back) as p:
        m = p.manifest
        assert m.ages.tolist() == [10.0] and m.time_unit == "min"
        assert m.size_mm[0] == pytest.approx(30.0, rel=1e-6)
        np.testing.assert_allclose(m.views.vectors, dome_subset("tiny").vectors, atol=1e-6)


def test_bonn_layout_as_other_readers_see_it(random_package):
    """Decode the written bytes by hand, the way btf.hh does: sum_k U[v*L+l] * SxV[y*W+x], y from the bottom."""
    with open_package(random_package) as pkg:
        buf = io.BytesIO()
        write_bonn(buf, package_to_bonn(pkg, 0)[0], scalar_size=4)
        data = buf.getvalue()
        m = pkg.manifest
        truth = np.stack([pkg.factors(0, c).reconstruct() for c in range(3)])
    assert data.startswith(b"!DFMF08FCR")
    btf = parse_bonn(data)
    assert btf.cosine_flag == 1 and btf.color_model == 0
    assert (btf.width, btf.height) == (m.width, m.height)
    L = len(btf.lights)
    for v, l, x, y in ((0, 0, 0, 0), (3, 17, 5, 2), (24, 24, 11, 9)):
        for c in range(3):
            ch = btf.channels[c]
            value = ch.U[v * L + l] @ ch.SxV[(m.height - 1 - y) * m.width + x]
            assert value == pytest.approx(truth[c, y, x, v, l], rel=1e-5, abs=1e-6)
    np.testing.assert_allclose(np.degrees(btf.views[:, 0]), m.views.angles_deg()[:, 0], atol=1e-4)


def _small_bonn(**kw) -> BonnBTF:
    rng = np.random.default_rng(5)
    d = dome_subset("tiny")
    ang = np.radians(d.angles_deg()).astype(np.float32)
    w, h, k = 6, 5, 3
    chans = [BonnChannel(np.ones(k, np.float32), rng.uniform(0.1, 1, (len(d) ** 2, k)).astype(np.float32),
                         rng.uniform(0.1, 1, (w * h, k)).astype(np.float32)) for _ in range(3)]
    btf = BonnBTF(views=ang, lights=ang, width=w, height=h, channels=chans, pixels_per_mm=2.0)
    for key, value in kw.items():
        setattr(btf, key, value)
    return btf


def _bonn_values(btf: BonnBTF) -> np.ndarray:
    """(3, rows, cols) per-channel reconstruction in the file's own colour space."""
    return np.stack([ch.U.astype(np.float64) @ ch.SxV.T.astype(np.float64) for ch in btf.channels])


@pytest.mark.parametrize("model", [0, 1, 3, 4])
def test_import_folds_linear_colour_models(model):
    from tvbtf.format.bonn import YCOCG_TO_RGB, YUV_TO_RGB

    transform = np.array([[0.6, 0.3, 0.1], [0.2, 0.7, 0.1], [0.1, 0.2, 0.7]], np.float32)
    mean = np.array([0.05, 0.02, 0.01], np.float32)
    btf = _small_bonn(color_model=model, color_transform=transform, color_mean=mean)
    content = bonn_to_content(btf, "mem.btf", "m")
    values = _bonn_values(btf)
    zero = np.zeros(3)
    A, b = {0: (np.eye(3), zero), 1: (YUV_TO_RGB, zero), 3: (transform.T, mean), 4: (YCOCG_TO_RGB, zero)}[model]
    rgb = np.einsum("ji,irc->jrc", A, values) + np.reshape(b, (3, 1, 1))
    for j, f in enumerate(content.factors[0]):
        recon = f.reconstruct()  # (H, W, V, L); file rows count from the bottom
        want = rgb[j].T.reshape(btf.height, btf.width, *recon.shape[2:])[::-1]
        np.testing.assert_allclose(recon, want, rtol=1e-4, atol=1e-5)


def test_import_puts_the_cosine_in_when_the_file_has_it_divided_out():
    btf = _small_bonn(cosine_flag=0)
    content = bonn_to_content(btf, "mem.btf", "m")
    cos_l = content.lights.vectors[:, 2]
    recon = content.factors[0][0].reconstruct()
    want = _bonn_values(btf)[0].T.reshape(btf.height, btf.width, len(cos_l), len(cos_l))[::-1] * cos_l
    np.testing.assert_allclose(recon, want, rtol=1e-4, atol=1e-5)


def _bytes(btf: BonnBTF, scalar=4) -> bytes:
    buf = io.BytesIO()
    write_bonn(buf, btf, scalar_size=scalar)
    return buf.getvalue()


def test_without_the_rotation_flag_too():
    data = _bytes(_small_bonn())
    # drop the 'R' and the (empty) rotation block: the variant btf.hh reads as well
    header_end = 10 + struct.unpack("<I", data[10:14])[0]
    parsed = parse_bonn(data)
    views_end = data.index(struct.pack("<II", parsed.width, parsed.height), header_end) + 8
    plain = data[:9] + data[10:views_end] + data[views_end + 4:]
    again = parse_bonn(plain)
    assert again.rotations is None
    np.testing.assert_array_equal(again.channels[1].SxV, parsed.channels[1].SxV)


BAD_BONN = {
    "signature": (lambda d: b"!FMF12FC" + d[8:], "not a Bonn DFMF"),
    "truncated": (lambda d: d[: len(d) // 2], "is truncated"),
    "trailing bytes": (lambda d: d + b"\0\0\0\0", "unexpected bytes after the last channel"),
    "empty": (lambda d: b"", "is empty"),
    "header size": (lambda d: d[:10] + struct.pack("<I", 999) + d[14:], "header size"),
    "version": (lambda d: d[:14] + struct.pack("<I", 9) + d[18:], "header version is 9"),
}


@pytest.mark.parametrize("case", sorted(BAD_BONN))
def test_bad_bonn_files(case, tmp_path):
    mutate, needle = BAD_BONN[case]
    path = tmp_path / "bad.btf"
    path.write_bytes(mutate(_bytes(_small_bonn())))
    with pytest.raises(PackageError, match=needle):
        read_bonn(path)


def test_nonlinear_colour_model_is_refused():
    with pytest.raises(PackageError, match="colour model 11"):
        bonn_to_content(_small_bonn(color_model=11), "x.btf", "m")


def test_rotations_are_refused_unless_ignored():
    rot = np.tile(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32), (4, 1, 1))
    btf = parse_bonn(_bytes(_small_bonn(rotations=rot)))
    assert btf.rotations.shape == (4, 3, 3)
    with pytest.raises(PackageError, match="--ignore-rotations"):
        bonn_to_content(btf, "x.btf", "m")
    assert bonn_to_content(btf, "x.btf", "m", ignore_rotations=True).factors[0][0].components >= 1


def test_huge_declared_sizes_do_not_allocate():
    data = bytearray(_bytes(_small_bonn()))
    parsed = parse_bonn(bytes(data))
    at = data.index(struct.pack("<II", parsed.width, parsed.height))
    data[at:at + 8] = struct.pack("<II", 60000, 60000)
    with pytest.raises(PackageError, match="expected|truncated"):
        parse_bonn(bytes(data))
