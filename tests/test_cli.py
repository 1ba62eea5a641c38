"""The command line as a user runs it: in a subprocess, reading its output and exit status."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tvbtf.package.decode import Decoder
from tvbtf.common.directions import spherical_to_vectors
from tvbtf.common.images import read_rgb_exr
from tvbtf.package.io import open_package

COMMANDS = ["info", "decode", "export-btf", "import-btf", "convert", "synth", "simulate"]


def test_every_command_has_help(tvbtf_cli):
    top = tvbtf_cli("--help", check=True).stdout
    for cmd in COMMANDS:
        assert cmd in top
        out = tvbtf_cli(cmd, "--help", check=True).stdout
        assert "Usage" in out


def test_help_texts_are_what_rich_prints():
    """Docstrings reach rich as paragraphs (it wraps them to the terminal: hard-wrapped lines
    printed ragged), and no help text holds a [tag ...] that rich's markup would swallow (the
    '[default: ...]' notes vanished from --help)."""
    import re

    import typer.main

    from tvbtf.cli import app, reflowed

    doc = "First line\n    goes on.\n\n    Second\n    paragraph.\n    - an item\n        indented\n    "
    assert reflowed(doc) == "First line goes on.\n\nSecond paragraph.\n- an item\n    indented"
    group = typer.main.get_command(app)
    assert len(group.commands) > 15
    markup = re.compile(r"(?<!\\)\[[a-z#/@][^\]]*\]")
    for name, command in group.commands.items():
        for paragraph in (command.help or "").split("\n\n"):
            assert all(line.startswith(("- ", "* ", " ")) for line in paragraph.splitlines()[1:]), (name, paragraph)
        for param in command.params:
            assert not markup.search(getattr(param, "help", None) or ""), (name, param.name, param.help)


def test_help_shows_the_defaults_in_prose(tvbtf_cli):
    proc = tvbtf_cli("calibrate", "--help")
    text = " ".join(proc.stdout.replace("│", " ").split())
    assert proc.returncode == 0 and "(default:" in text, proc.stdout


def test_info_json_reports_the_headline_figures(tvbtf_cli, random_zip):
    out = tvbtf_cli("info", random_zip, "--json", check=True).stdout
    info = json.loads(out)
    assert info["material"] == "random-test"
    assert info["ages"] == [0.0, 10.0, 40.0]
    assert len(info["views"]) == 25 and len(info["lights"]) == 25
    assert info["views"][0] == [0.0, 0.0]
    assert all(len(a) == 2 and 0 <= a[0] <= 75 and 0 <= a[1] < 360 for a in info["views"])
    assert info["components"] == 5
    assert info["bytes"] == random_zip.stat().st_size
    hdr = 12 * 10 * 25 * 25 * 3 * 3 * 4
    assert info["compression_ratio_hdr"] == pytest.approx(hdr / random_zip.stat().st_size)


def test_info_human_readable(tvbtf_cli, random_package):
    out = tvbtf_cli("info", random_package, check=True).stdout
    assert "random-test" in out and "compression ratio" in out


def test_decode_writes_the_decoders_image(tvbtf_cli, random_zip, tmp_path):
    out = tmp_path / "img.exr"
    tvbtf_cli("decode", random_zip, "--view", "30,45", "--light", "52,200", "--age", "25", "--out", out, check=True)
    image = read_rgb_exr(out)
    with open_package(random_zip) as pkg:
        want = Decoder(pkg).decode_image(spherical_to_vectors(30, 45)[0], spherical_to_vectors(52, 200)[0], 25.0)
    np.testing.assert_allclose(image, want, rtol=1e-6)
    png = tmp_path / "img.png"
    tvbtf_cli("decode", random_zip, "--view", "0,0", "--light", "0,0", "--age", "0", "--out", png, check=True)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_synth_builds_a_package_info_can_read(tvbtf_cli, tmp_path):
    out = tmp_path / "ex.tvbtf"
    tvbtf_cli("synth", out, "--material", "rust", "--dome", "tiny", "--resolution", "8", "--components", "4", check=True)
    info = json.loads(tvbtf_cli("info", out, "--json", check=True).stdout)
    assert info["material"] == "rust" and info["ages"] == [0.0, 10.0, 40.0, 70.0] and info["components"] == 4
    assert info["age_unit"] == "min"


def test_synth_lambert_reads_albedo_times_cosine(tvbtf_cli, tmp_path):
    out = tmp_path / "l.tvbtf"
    tvbtf_cli("synth", out, "--material", "lambert", "--albedo", "0.3", "--dome", "small", "--resolution", "4",
              "--components", "1", check=True)
    img = tmp_path / "l.exr"
    tvbtf_cli("decode", out, "--view", "37.5,30", "--light", "60,15", "--age", "0", "--out", img, check=True)
    np.testing.assert_allclose(read_rgb_exr(img), 0.3 * np.cos(np.radians(60)), rtol=1e-6)


def test_bonn_round_trip_through_the_cli(tvbtf_cli, random_zip, tmp_path):
    btf = tmp_path / "s.btf"
    tvbtf_cli("export-btf", random_zip, btf, "--step", "2", "--float32", check=True)
    back = tmp_path / "back"
    tvbtf_cli("import-btf", btf, back, "--material", "roundtrip", "--age", "40", "--unit", "min", check=True)
    info = json.loads(tvbtf_cli("info", back, "--json", check=True).stdout)
    assert info["material"] == "roundtrip" and info["ages"] == [40.0]


@pytest.mark.parametrize("args,needle", [
    (["info", "MISSING"], "does not exist"),
    (["decode", "PKG", "--view", "30", "--light", "0,0", "--age", "0", "--out", "OUT.exr"], "--view: '30' is not THETA,PHI"),
    (["decode", "PKG", "--view", "30,0", "--light", "0,0", "--age", "0", "--out", "OUT.tiff"], "must end in .exr or .png"),
    (["decode", "PKG", "--view", "30,0", "--light", "0,0", "--age", "nan", "--out", "OUT.exr"], "--age: nan is not finite"),
    (["export-btf", "PKG", "OUT.btf", "--step", "7"], "has no step 7"),
    (["import-btf", "PKG", "OUT"], "not a Bonn DFMF"),
    (["synth", "OUT", "--dome", "huge"], "'huge' is not one of"),
    (["synth", "OUT", "--material", "wood"], "'wood' is not one of"),
    (["synth", "OUT", "--lobes", "phong"], "--lobes: 'phong' is not one of"),
    (["synth", "OUT", "--material", "lambert", "--lobes", "beckmann"], "--lobes: lobe shapes are a choice of rust"),
    (["simulate", "OUT", "--material", "ggx", "--lobes", "beckmann"], "--lobes: lobe shapes are a choice of rust"),
    (["simulate", "OUT", "--image-size", "big"], "--image-size: 'big' is not WIDTHxHEIGHT"),
    (["simulate", "OUT", "--zoom-steps", "0.5,2"], "--zoom-steps: '0.5,2' must increase strictly"),
    (["simulate", "OUT", "--raw", "jpg"], "--raw: 'jpg' is not one of"),
    (["simulate", "PKG"], "exists and is not a folder"),
    (["simulate", "OUT", "--effect", "flash_offset=10"], "--effect: 'flash_offset=10' is not NAME=VALUE"),
    (["simulate", "OUT", "--no-effects", "--effect", "beam_exponent=-2"], "--effect: 'beam_exponent=-2': the value"),
    (["convert", "PKG", "NOWHERE/x.tvbtf"], "output folder does not exist"),
])
def test_bad_input_gives_one_line_and_exit_2(tvbtf_cli, random_zip, tmp_path, args, needle):
    subst = {"PKG": str(random_zip), "MISSING": str(tmp_path / "missing"), "OUT.exr": str(tmp_path / "o.exr"),
             "OUT.tiff": str(tmp_path / "o.tiff"), "OUT.btf": str(tmp_path / "o.btf"), "OUT": str(tmp_path / "o"),
             "NOWHERE/x.tvbtf": str(tmp_path / "nowhere" / "x.tvbtf")}
    proc = tvbtf_cli(*[subst.get(a, a) for a in args])
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tvbtf: error: ") and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("o")]


def test_debug_shows_the_traceback(tvbtf_cli, tmp_path):
    proc = tvbtf_cli("--debug", "info", tmp_path / "missing")
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_usage_errors_exit_2(tvbtf_cli):
    proc = tvbtf_cli("decode")
    assert proc.returncode == 2 and "Missing" in proc.stderr
