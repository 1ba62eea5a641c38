"""The package readers survive fuzzing: mutated manifests, zips, folders, EXRs and Bonn files are
refused with a one-line TvbtfError naming the file, never a crash, hang or runaway allocation.

This is the short fuzz CI runs (hypothesis drives the mutators of tests/fuzz_targets.py, with a
fixed seed so every run tries the same inputs); bench/fuzz_readers.py is the long one. Below
it, the minimized inputs of the bugs the fuzzing found, as regression tests.
"""

from __future__ import annotations

import io
import json
import struct
import time
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_targets as fz
from tvbtf.format.bonn import parse_bonn
from tvbtf.format.errors import TvbtfError
from tvbtf.common.images import read_rgba

# A few hundred inputs per target, sized so the file runs in well under a minute on 2 cores.
EXAMPLES = {"manifest": 800, "zip": 400, "folder": 300, "exr": 800, "bonn": 600}


@pytest.fixture(scope="module")
def guard() -> fz.Guard:
    return fz.Guard()


@pytest.mark.parametrize("target", fz.TARGETS)
def test_seeds_are_read(target, guard):
    for data in fz.seeds()[target]:
        outcome, finding = guard.run(target, data)
        assert finding is None, finding.report()
        # a manifest alone parses, then its files are missing; an 8 x 8 EXR is not the 4 x 4 expected
        assert outcome == "ok" or (target == "manifest" and outcome.endswith(": is missing")) or (
            target == "exr" and "pixels, expected 4 x 4" in outcome), outcome


@pytest.mark.parametrize("target", fz.TARGETS)
def test_reader_survives_mutated_inputs(target, guard):
    seeds = fz.seeds()[target]
    tried = []

    # deadline off: the guard's own 2 s limit tells a hang from a slow CI machine
    @settings(max_examples=EXAMPLES[target], deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(rng=st.randoms(use_true_random=False), which=st.integers(0, len(seeds) - 1))
    def fuzz(rng, which):
        data = fz.mutate(target, seeds[which], rng, seeds)
        tried.append(len(data))
        _, finding = guard.run(target, data)
        assert finding is None, finding.report()

    fuzz()
    assert len(tried) >= EXAMPLES[target]


# ----------------------------------------------------------------------------- the guards themselves


def test_guard_reports_crash_hang_allocation_and_bad_message():
    guard = fz.Guard(time_limit=0.3, memory_mb=64)

    def crash(data):
        return [][1]

    def hang(data):
        while True:
            time.sleep(0.01)

    def allocate(data):
        return np.ones(256 * 2**20 // 8)  # 256 MiB against a 64 MiB budget

    def bad_message(data):
        try:
            raise TvbtfError("elsewhere", "first line\nsecond line")
        except TvbtfError as e:
            return fz._expect_message(e, "fuzz")

    kinds = {name: guard.run("custom", b"x", check=check)[1] for name, check in
             (("crash", crash), ("hang", hang), ("allocation", allocate), ("message", bad_message))}
    for name, finding in kinds.items():
        assert finding is not None and finding.kind == name, (name, finding)
    assert "IndexError" in kinds["crash"].error
    start = time.perf_counter()
    assert guard.run("custom", b"x", check=lambda data: "ok") == ("ok", None)
    assert time.perf_counter() - start < 0.3


# ----------------------------------------------------------------------------- regressions (minimized inputs)


def _seed_members(i=0):
    return fz._unzip(fz.seeds()["zip"][i])


def _refused_zip(data, *needles):
    outcome, finding = fz.Guard().run("zip", data)
    assert finding is None, finding.report()
    assert outcome.startswith("refused: "), outcome
    for needle in needles:
        assert needle in outcome, outcome
    return outcome


def _exr_seed() -> bytes:
    return fz.seeds()["exr"][0]  # a package's spatial factor: 4 x 4 RGBA float, ZIP


def _with_window(data: bytes, box) -> bytes:
    attrs, end = fz._exr_attributes(data)
    attrs = [(n, t, struct.pack("<iiii", *box) if n == b"dataWindow" else p) for n, t, p in attrs]
    return fz._exr_join(data[:8], attrs, data[end:])


@pytest.mark.parametrize("box", [(0, 0, 16383, 16383), (0, 0, 2**31 - 2, 7), (-2**31, 0, 2**31 - 1, 3)])
def test_exr_claiming_more_pixels_than_its_bytes_hold_is_refused_before_decoding(box):
    """Found by fuzzing: a 600-byte EXR whose data window claims gigabytes made the decoder
    allocate for all of it (OpenEXR's binding then reports the failure only as a printed warning)."""
    data = _with_window(_exr_seed(), box)
    outcome, finding = fz.Guard().run("exr", data)
    assert finding is None, finding.report()
    assert outcome.startswith("refused: "), outcome
    with pytest.raises(TvbtfError, match=r"^fuzz.exr: (claims .* refused as a decompression bomb|is not a readable)"):
        read_rgba(data, "fuzz.exr")


def test_exr_with_a_channel_name_that_is_not_utf8_is_refused():
    """Found by fuzzing: OpenEXR's binding raised UnicodeDecodeError reading the channel names."""
    data = bytearray(_exr_seed())
    at = data.index(b"chlist\0") + len(b"chlist\0") + 4  # first channel name, "A"
    assert data[at:at + 2] == b"A\0"
    data[at] = 0xFF
    with pytest.raises(TvbtfError, match="^bad.exr: is not a readable OpenEXR image"):
        read_rgba(bytes(data), "bad.exr")


def test_exr_with_a_second_part_is_refused_before_decoding(tmp_path):
    """Every part is decoded on reading, so a small first part must not let a big second one through."""
    import OpenEXR

    rgba = np.zeros((4, 4, 4), np.float32)
    parts = [OpenEXR.Part({"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION}, {"RGBA": rgba},
                          name="a"),
             OpenEXR.Part({"type": OpenEXR.scanlineimage, "compression": OpenEXR.ZIP_COMPRESSION},
                          {"Z": np.zeros((4, 4), np.float32)}, name="b")]
    with OpenEXR.File(parts) as f:
        f.write(str(tmp_path / "two.exr"))
    with pytest.raises(TvbtfError, match="has 2 parts; expected a plain single-part image"):
        read_rgba((tmp_path / "two.exr").read_bytes(), "two.exr", (4, 4))


def _central_entry(data: bytes, name: str) -> int:
    at = data.find(b"PK\x01\x02")
    while at >= 0:
        n = struct.unpack_from("<H", data, at + 28)[0]
        if data[at + 46:at + 46 + n] == name.encode():
            return at
        at = data.find(b"PK\x01\x02", at + 4)
    raise AssertionError(name)


def test_zip_member_declaring_more_bytes_than_the_archive_holds_is_refused():
    """Found by fuzzing: a member whose central directory (and manifest) claims 4 GiB made the
    reader allocate 4 GiB for one read() before finding the data missing (MemoryError)."""
    members = _seed_members()
    name = "step000/R_spatial.exr"
    fz._patch_manifest_bytes(members, name, 2**32 - 2)
    data = bytearray(fz._rezip(members))
    at = _central_entry(bytes(data), name)
    struct.pack_into("<II", data, at + 20, 2**32 - 2, 2**32 - 2)
    _refused_zip(bytes(data), "R_spatial.exr", "past the end of the archive")


def test_zip_member_with_corrupt_deflate_data_is_refused():
    """Found by fuzzing: zlib.error escaped from reading a deflated member."""
    members = [fz.Member(m.name, m.data, zipfile.ZIP_DEFLATED) for m in _seed_members()]
    data = bytearray(fz._rezip(members))
    info = zipfile.ZipFile(io.BytesIO(bytes(data))).getinfo("manifest.json")
    start = info.header_offset + 30 + len(info.filename.encode())  # no extra field
    data[start] = 0x07  # final block of the reserved type 3: "invalid block type"
    _refused_zip(bytes(data), "manifest.json", "cannot be read from the zip", "invalid block type")


def test_zip_needing_a_newer_zip_version_is_refused():
    """Found by fuzzing: zipfile's NotImplementedError ('zip file version 25.5') escaped."""
    data = bytearray(fz.seeds()["zip"][0])
    struct.pack_into("<H", data, _central_entry(bytes(data), "manifest.json") + 6, 255)
    _refused_zip(bytes(data), "uses unsupported zip features", "zip file version")


def test_zip_entry_with_strong_encryption_flag_is_refused():
    data = bytearray(fz.seeds()["zip"][0])
    at = _central_entry(bytes(data), "manifest.json")
    struct.pack_into("<H", data, at + 8, 0x40)
    _refused_zip(bytes(data), "manifest.json", "unsupported zip flags 0x40")


def test_zip_name_flagged_utf8_that_is_not_is_refused():
    data = bytearray(fz.seeds()["zip"][0])
    at = _central_entry(bytes(data), "manifest.json")
    struct.pack_into("<H", data, at + 8, 0x800)
    data[at + 46] = 0xFF
    _refused_zip(bytes(data), "is not a valid .tvbtf zip archive")


def test_zip_error_naming_a_long_local_header_stays_short():
    """Found by fuzzing: zipfile's 'File name in directory ... and header ... differ' quoted
    13,000 characters of the archive into the one-line message."""
    data = bytearray(fz.seeds()["zip"][0])
    struct.pack_into("<H", data, 26, 4000)  # the first local header (manifest.json)'s name length
    message = _refused_zip(bytes(data), "manifest.json", "cannot be read from the zip")
    assert len(message) < 300, message


def _manifest_with(edit) -> bytes:
    doc = json.loads(fz.seeds()["manifest"][0])
    edit(doc)
    return json.dumps(doc).encode()


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d.__setitem__("color_space", "y" * 100_000), "color_space: must be 'linear-rec709', not 'yyy"),
    (lambda d: d.__setitem__("x" * 100_000, 1), "unknown field"),
    (lambda d: d["factors"][0].__setitem__("step", "x" * 4000), "found step 'xxx"),
    (lambda d: d["factors"][0]["mean"].__setitem__("path", "a" * 4000 + ".exr"), "longer than 256 characters"),
    (lambda d: d["model"].__setitem__("packing", [[[[0]]]] * 1000), "not a list of 1000 entries"),
    (lambda d: d.__setitem__("format_version", 10**4000), "an integer of 13288 bits is outside"),
])
def test_manifest_messages_stay_one_short_line(edit, needle):
    """Found by fuzzing: a long string in a manifest field was quoted whole into the message."""
    outcome = fz.check_manifest(_manifest_with(edit))  # raises BadMessage for a long or multi-line one
    assert needle in outcome, outcome


def _bonn(**fields) -> bytes:
    btf = parse_bonn(fz.seeds()["bonn"][3])  # colour model 3: the file's own transform
    for key, value in fields.items():
        setattr(btf, key, value)
    buf = io.BytesIO()
    from tvbtf.format.bonn import write_bonn

    write_bonn(buf, btf, scalar_size=4)
    return buf.getvalue()


def _bonn_outcome(data: bytes) -> str:
    outcome, finding = fz.Guard().run("bonn", data)
    assert finding is None, finding.report()
    return outcome


def test_bonn_with_nan_in_its_colour_transform_is_refused():
    """Found by fuzzing: the import's SVD raised LinAlgError ('SVD did not converge')."""
    t = np.eye(3, dtype=np.float32)
    t[1, 2] = np.nan
    assert "colour mean or transform holds NaN or Inf" in _bonn_outcome(_bonn(color_transform=t))


def test_bonn_with_a_colour_transform_row_of_zeros_imports_as_a_constant_channel():
    """Found by fuzzing: np.concatenate of no factors raised ValueError."""
    t = np.array([[1, 0, 0], [0, 0, 0], [0, 0, 1]], np.float32)
    assert _bonn_outcome(_bonn(color_transform=t)) == "ok"
    from tvbtf.package.interop import bonn_to_content

    content = bonn_to_content(parse_bonn(_bonn(color_transform=t)), "m.btf", "m")
    g = content.factors[0][1]
    assert g.components == 1 and g.singular_values[0] == 0
    np.testing.assert_allclose(g.mean, 0.2)  # colour mean of G, whatever the texel


@pytest.mark.parametrize("how", ["same", "one great circle"])
def test_bonn_with_degenerate_directions_is_refused(how):
    """Found by fuzzing: scipy's QhullError escaped from triangulating the view directions."""
    views = parse_bonn(fz.seeds()["bonn"][3]).views.copy()
    if how == "same":
        views[:] = views[1]
    else:
        views[:, 1] = 0.0
        views[:, 0] = np.linspace(0.1, 1.2, len(views))
    assert "degenerate" in _bonn_outcome(_bonn(views=views))


def test_folder_harness_skips_a_repeated_name_instead_of_blocking_on_its_fifo():
    """Found by the long fuzz, in the harness itself: a FIFO entry then a file of the same name
    made the unpacking open the FIFO for writing, which blocks (a false hang)."""
    members = _seed_members()
    fifo = fz.Member("extra.exr", b"", attr=(0o010644) << 16)
    data = fz._rezip(members + [fifo, fz.Member("extra.exr", b"data")])
    assert fz.Guard(time_limit=1.0).run("folder", data) == ("skipped", None)


def test_bonn_whose_values_overflow_float32_after_the_colour_model_is_refused():
    """Found while fuzzing the import: finite float32 factors times a huge colour transform gave
    a mean beyond float32, which the package writer then refused with a ValueError."""
    btf = parse_bonn(fz.seeds()["bonn"][3])
    big = [fz.BonnChannel(c.S, np.full_like(c.U, 3e38), np.full_like(c.SxV, 3e38)) for c in btf.channels]
    data = _bonn(channels=big, color_transform=np.full((3, 3), 3e38, np.float32))
    assert "overflows float32 after the colour model" in _bonn_outcome(data)


def test_bonn_with_rotations_is_refused_unless_they_are_ignored():
    rotations = np.tile(np.eye(3, dtype=np.float32), (2, 1, 1))
    rotations[1, 0, 1] = 0.5
    data = _bonn(rotations=rotations)
    from tvbtf.package.interop import bonn_to_content

    with pytest.raises(TvbtfError, match="--ignore-rotations"):
        bonn_to_content(parse_bonn(data, "r.btf"), "r.btf", "r")
    assert _bonn_outcome(data) == "ok"  # the check retries with ignore_rotations, as the CLI flag does
