"""The analytic layer (format version 4): a Principled BSDF per texel and step in the package,
the factors holding the residual (tvbtf.shading.layer, tvbtf synth --analytic), decoded,
evaluated at unmeasured directions (eval --novel) and exported."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tvbtf.cli import main
from tvbtf.common.directions import dome_subset, spherical_to_vectors
from tvbtf.format.errors import PackageError
from tvbtf.format.schema import ANALYTIC_MODEL, ANALYTIC_MODELS, SCHLICK_COAT_MODEL
from tvbtf.package.decode import Decoder
from tvbtf.package.io import open_package, write_package
from tvbtf.quality.novel import novel_eval
from tvbtf.shading.layer import COATS, MAP_CHANNELS, tabulate
from tvbtf.simulation.materials import make_material, material_ages
from tvbtf.simulation.synth import material_btf, random_content, synth_content


def _random_maps(rng, h, w):
    maps = rng.uniform(0.0, 1.0, (h, w, len(MAP_CHANNELS))).astype(np.float32)
    maps[..., MAP_CHANNELS.index("anisotropic_rotation")] *= 0.5
    return maps


def test_maps_round_trip_and_bad_maps_are_refused(tmp_path):
    content = random_content(width=6, height=5, steps=(0.0, 10.0), components=3)
    rng = np.random.default_rng(3)
    content.analytic = [_random_maps(rng, 5, 6) for _ in range(2)]
    for model in ANALYTIC_MODELS:  # each model is written and read back as itself
        content.analytic_model = model
        write_package(tmp_path / "p.tvbtf", content, overwrite=True)
        with open_package(tmp_path / "p.tvbtf") as pkg:
            assert pkg.manifest.format_version == 4 and pkg.has_analytic and pkg.analytic_model == model
            pkg.check_all()
            for s in range(2):
                np.testing.assert_array_equal(pkg.analytic(s), content.analytic[s])
    content.analytic_model = "phong"
    with pytest.raises(ValueError, match="unknown analytic model 'phong'"):
        write_package(tmp_path / "phong", content)
    content.analytic_model = ANALYTIC_MODEL
    # without a layer the same content is still written as an older version
    content.analytic = None
    write_package(tmp_path / "old", content)
    with open_package(tmp_path / "old") as pkg:
        assert pkg.manifest.format_version < 4 and not pkg.has_analytic
        with pytest.raises(PackageError, match="no analytic layer"):
            pkg.analytic(0)
    bad = _random_maps(rng, 5, 6)
    bad[2, 3, MAP_CHANNELS.index("roughness")] = 1.5
    content.analytic = [bad, bad]
    with pytest.raises(ValueError, match="roughness outside"):
        write_package(tmp_path / "bad", content)
    assert not (tmp_path / "bad").exists()


def test_a_tampered_map_is_refused(tmp_path):
    content = random_content(width=4, height=4, steps=(0.0,), components=2)
    content.analytic = [_random_maps(np.random.default_rng(1), 4, 4)]
    path = write_package(tmp_path / "p", content)
    exr = path / "step000" / "analytic.exr"
    data = bytearray(exr.read_bytes())
    data[-5] ^= 0xFF
    exr.write_bytes(bytes(data))
    with pytest.raises(PackageError, match="analytic.exr.*SHA-256"):
        open_package(path)  # checksums are verified on opening
    with open_package(path, verify=False) as pkg, pytest.raises(PackageError, match="analytic.exr.*SHA-256"):
        pkg.analytic(0)  # and again on loading


@pytest.fixture(scope="module", params=list(COATS))
def carpaint_layered(request):
    """Car paint on the tiny dome, 2 x 2 texels (the fit's cost is per texel), two steps, the
    layer fitted (with each coat) and the residual at full rank (4 components: no PCA loss), so
    the decode at the dome's pairs must be the data."""
    d = dome_subset("tiny")
    ages = material_ages("carpaint", 2)
    material = make_material("carpaint", 2, seed=12, ages=ages)
    report: list = []
    content = synth_content(material, ages, d, d, 4, analytic=True, report=report, coat=request.param)
    assert content.analytic_model == COATS[request.param]
    return material, ages, content, report


def test_the_decode_is_the_data_at_measured_directions(carpaint_layered, tmp_path):
    material, ages, content, report = carpaint_layered
    path = write_package(tmp_path / "cp", content)
    d = dome_subset("tiny").vectors
    assert len(report) == 2 and all(0 < r["residual_energy_share"] < 0.2 for r in report), report
    with open_package(path) as pkg:
        for s, age in enumerate(ages):
            btf = material_btf(material, age, dome_subset("tiny"), dome_subset("tiny"))
            for analytic in ("exact", "tabulated"):
                dec = Decoder(pkg, analytic=analytic)
                for v, l in ((0, 0), (4, 17), (22, 9)):
                    got = dec.decode_image(d[v], d[l], age)
                    want = btf[:, :, :, v, l].transpose(1, 2, 0)
                    # float32 factors of values up to ~5: 1e-6 relative to the peak
                    assert np.abs(got - want).max() <= 2e-6 * max(want.max(), 1.0), (s, analytic, v, l)
            # decode() at texel centres is decode_image
            uv = np.array([[0.25, 0.75], [0.75, 0.25]])  # texels (0, 0) and (1, 1)
            vec = Decoder(pkg).decode(uv, d[4], d[17], age)
            img = Decoder(pkg).decode_image(d[4], d[17], age)
            np.testing.assert_allclose(vec, img[[0, 1], [0, 1]], rtol=1e-5, atol=1e-6)


def test_the_layer_evaluated_between_measured_directions_is_the_bsdf(carpaint_layered, tmp_path):
    """Away from the dome's pairs, the exact decode is the layer's BSDF there plus the
    interpolated residual; the tabulated one interpolates the layer too."""
    _, ages, content, _ = carpaint_layered
    path = write_package(tmp_path / "cp", content)
    view, light = np.array([0.3, -0.2, 0.93]), np.array([-0.35, 0.1, 0.93])
    view, light = view / np.linalg.norm(view), light / np.linalg.norm(light)
    with open_package(path) as pkg:
        exact = Decoder(pkg).decode_image(view, light, ages[0])
        tab = Decoder(pkg, analytic="tabulated").decode_image(view, light, ages[0])
        layer = tabulate(pkg.analytic(0).reshape(-1, len(MAP_CHANNELS)), view[None], light[None],
                         pkg.analytic_model)[:, 0, 0].reshape(2, 2, 3)
        m = pkg.manifest
        dec = Decoder(pkg)
        idx, w = dec.angular_taps(view[None], light[None])
        taps = tabulate(pkg.analytic(0).reshape(-1, len(MAP_CHANNELS)), m.views.vectors, m.lights.vectors,
                        pkg.analytic_model).reshape(4, -1, 3)
        layer_interp = np.einsum("t,ntc->nc", w[0], taps[:, idx[0]]).reshape(2, 2, 3)
    np.testing.assert_allclose(exact - tab, layer - layer_interp, atol=2e-5)
    assert np.abs(layer - layer_interp).max() > 1e-3  # the point is not a trivial one


@pytest.mark.parametrize("material, coat, most, share", [("lambert", "schlick", 1e-4, 0.25),
                                                         ("ggx", "principled", 0.05, 0.25), ("ggx", "schlick", 0.1, 0.7)])
def test_novel_directions_gain_over_the_btf(tmp_path, material, coat, most, share):
    """A Lambertian is a Principled BSDF (Specular IOR Level 0): exact between the dome's pairs
    (measured 1.2e-7 far, 0 per texel). The simulator's "ggx" adds a GGX lobe (Schlick Fresnel)
    to a base it does not dim: Principled's coat comes near it (measured 2.1 % against the BTF's
    14.1 %), the Schlick coat, which dims the base by the view's Fresnel, less so (7.8 %: the
    fit on 25 directions takes a metallic lobe instead of the coat's). The BTF alone
    interpolates between 25 directions."""
    d = dome_subset("tiny")
    model = make_material(material, 2, seed=0)
    content = synth_content(model, [0.0], d, d, 4, analytic=True, coat=coat)
    path = write_package(tmp_path / "p", content)
    report = novel_eval(path, f"model:{material}:0", 60, seed=4)
    row = report["ages"][0]
    assert report["analytic_layer"] == COATS[coat] and row["measured"]
    assert row["package"]["rel_rmse"] < most, row
    assert row["package"]["rel_rmse"] < share * row["btf_only"]["rel_rmse"], row
    assert row["btf_only"]["rel_rmse"] > 0.02, row
    assert row["package"]["de2000_mean"] < row["btf_only"]["de2000_mean"], row
    # the layer alone (world light, Detail 0): the Lambertian exactly; on "ggx" the residual adds
    # to it (measured 3.0 / 8.0 % alone against 2.1 / 7.8 % with it), and both beat the BTF
    assert row["layer_only"]["rel_rmse"] >= row["package"]["rel_rmse"] - 1e-9, row
    assert row["layer_only"]["rel_rmse"] < (most if material == "lambert" else 0.6 * row["btf_only"]["rel_rmse"]), row


def test_synth_with_a_normal_map(tmp_path, capsys):
    """`synth --analytic --normal-map` writes the fitted normals (car paint's flakes are tilted);
    without it the map's normals are the surface's; the package decodes to its appearance at
    the measured directions either way (the residual takes the rest)."""
    from tvbtf.simulation.synth import material_btf

    tilts = {}
    for flag in ([], ["--normal-map"]):
        out = tmp_path / f"cp{len(flag)}"
        assert main(["synth", str(out), "--material", "carpaint", "--dome", "tiny", "--resolution", "4",
                     "--components", "25", "--steps", "2", "--analytic", *flag]) == 0
        with open_package(out) as pkg:
            m = pkg.manifest
            maps = pkg.analytic(1)
            tilts[bool(flag)] = np.degrees(np.arcsin(np.clip(np.hypot(2 * maps[..., 10] - 1, 2 * maps[..., 11] - 1), 0, 1)))
            btf = material_btf(make_material("carpaint", 4, seed=0, ages=list(m.ages)), m.ages[1], m.views, m.lights)
            texel = (1, 2)
            uv = np.array([[(texel[1] + 0.5) / 4, 1 - (texel[0] + 0.5) / 4]])
            got = Decoder(pkg).decode(np.repeat(uv, 5, 0), m.views.vectors[[0, 3, 7, 11, 20]],
                                      m.lights.vectors[[2, 3, 9, 0, 24]], m.ages[1])
            want = btf[:, texel[0], texel[1], [0, 3, 7, 11, 20], [2, 3, 9, 0, 24]].T
            np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    capsys.readouterr()
    assert np.all(tilts[False] == 0) and np.median(tilts[True]) > 2, tilts
    # without --analytic there is no layer to give a normal map: refused before any work
    for command in (["synth", str(tmp_path / "no"), "--material", "carpaint", "--dome", "tiny"],
                    ["process", str(tmp_path / "footage"), str(tmp_path / "no.tvbtf")]):
        assert main(command + ["--normal-map"]) == 2, command
        err = capsys.readouterr().err
        assert "--normal-map" in err and "--analytic" in err, err
        assert not (tmp_path / "no").exists() and not (tmp_path / "no.tvbtf").exists()


def test_eval_novel_cli_and_without_a_layer(tmp_path, capsys):
    """A package without a layer decodes the same both ways; the CLI's JSON carries both, at
    the measured ages and half-way."""
    out = tmp_path / "rust"
    assert main(["synth", str(out), "--material", "rust", "--dome", "tiny", "--resolution", "4",
                 "--components", "4", "--steps", "2"]) == 0
    capsys.readouterr()
    assert main(["eval", str(out), "--reference", "model:rust:0", "--novel", "20", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [r["measured"] for r in report["ages"]] == [True, True, False]
    for r in report["ages"]:
        assert r["package"] == r["btf_only"]
        assert "layer_only" not in r  # no layer to show alone
        assert np.isfinite(r["package"]["rel_rmse"]) and r["package"]["rel_rmse"] > 0 and r["package"]["de2000_mean"] > 0
    assert main(["eval", str(out), "--reference", "model:nothing:0", "--novel", "5"]) == 2
    assert "model:NAME:SEED" in capsys.readouterr().err


def test_export_btf_writes_the_whole_appearance(carpaint_layered, tmp_path, capsys):
    from tvbtf.package.interop import import_btf

    material, ages, content, _ = carpaint_layered
    path = write_package(tmp_path / "cp", content)
    assert main(["export-btf", str(path), str(tmp_path / "x.btf"), "--step", "1", "--float32"]) == 0
    assert "0.000 % relative error" in capsys.readouterr().err  # full rank: exact (rich prints to stderr)
    back = import_btf(tmp_path / "x.btf", tmp_path / "back")
    btf = material_btf(material, ages[1], dome_subset("tiny"), dome_subset("tiny"))
    with open_package(back) as pkg:
        got = np.stack([pkg.factors(0, c).reconstruct() for c in range(3)])
    assert np.abs(got - btf).max() < 1e-5 * btf.max()


def test_a_package_written_before_the_normal_map_reads_with_the_surfaces_normal(tmp_path):
    """Format version 4 packages written before the normal map name ten channels; their maps
    read back with the normal map's two at the surface's normal (0.5, 0.5), and the decoder
    evaluates them as the layer without a Normal input."""
    from tvbtf.format.schema import ANALYTIC_CHANNELS_FLAT

    content = random_content(width=4, height=4, steps=(0.0, 10.0), components=2)
    content.analytic = [_random_maps(np.random.default_rng(s), 4, 4) for s in range(2)]
    path = write_package(tmp_path / "p", content)
    doc = json.loads((path / "manifest.json").read_text())
    doc["analytic"]["channels"] = list(ANALYTIC_CHANNELS_FLAT)
    (path / "manifest.json").write_text(json.dumps(doc))
    rng = np.random.default_rng(4)
    uv = rng.uniform(0, 1, (50, 2))
    view, light = spherical_to_vectors(rng.uniform(0, 70, 50), rng.uniform(0, 360, 50)), \
        spherical_to_vectors(rng.uniform(0, 70, 50), rng.uniform(0, 360, 50))
    with open_package(path) as pkg:
        maps = pkg.analytic(0)
        assert pkg.manifest.analytic_channels == ANALYTIC_CHANNELS_FLAT and maps.shape == (4, 4, 12)
        np.testing.assert_allclose(maps[..., :10], content.analytic[0][..., :10], rtol=0, atol=0)
        assert np.all(maps[..., 10:] == 0.5)
        old = Decoder(pkg).decode(uv, view, light, 0.0)
    content.analytic = [np.concatenate([m[..., :10], np.full((4, 4, 2), 0.5, np.float32)], -1) for m in content.analytic]
    with open_package(write_package(tmp_path / "flat", content)) as pkg:
        np.testing.assert_array_equal(Decoder(pkg).decode(uv, view, light, 0.0), old)


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.__setitem__("format_version", 3), ["analytic"]),  # the field is version 4's
    (lambda d: d["analytic"].__setitem__("channels", ["r"] * 10), ["analytic.channels"]),
    (lambda d: d["analytic"]["steps"].pop(), ["analytic.steps", "one per step"]),
    (lambda d: d["analytic"]["steps"][1].__setitem__("step", 0), ["analytic.steps[1].step"]),
    (lambda d: d["analytic"].__setitem__("model", "phong"), ["analytic.model", "phong", SCHLICK_COAT_MODEL]),
])
def test_a_bad_analytic_manifest_is_refused(tmp_path, edit, words):
    content = random_content(width=4, height=4, steps=(0.0, 10.0), components=2)
    content.analytic = [_random_maps(np.random.default_rng(s), 4, 4) for s in range(2)]
    path = write_package(tmp_path / "p", content)
    doc = json.loads((path / "manifest.json").read_text())
    edit(doc)
    (path / "manifest.json").write_text(json.dumps(doc))
    with pytest.raises(PackageError) as e:
        open_package(path)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_the_render_checks_layered_package_without_anisotropy(tmp_path):
    # the render check's package (tvbtf.render.blender_render, no bpy needed to write it):
    # anisotropic=False zeroes only the Anisotropic map, which EEVEE does not render
    from tvbtf.render.blender_render import layered_package

    k = MAP_CHANNELS.index("anisotropic")
    with_it = open_package(layered_package(tmp_path / "a.tvbtf"))
    without = open_package(layered_package(tmp_path / "b.tvbtf", anisotropic=False))
    for step in range(len(with_it.manifest.steps)):
        a, b = with_it.analytic(step), without.analytic(step)
        assert a[..., k].max() > 0.5 and not b[..., k].any()
        others = [c for c in range(len(MAP_CHANNELS)) if c != k]
        assert np.array_equal(a[..., others], b[..., others])


def test_between_texel_centres_the_layer_blends_the_texels_bsdfs(tmp_path):
    """The decoder's layer between texel centres: the bilinear blend of the four texels' BSDFs
    (what the simulator's material is, and what the node group's Dither 1 renders on average),
    or with layer_blend="inputs" the BSDF of their blended inputs (Dither 0); decode_taps gives
    what one dithered sample shows, one step's layer of one texel, which decode blends by the
    steps' and the bilinear weights."""
    from tvbtf.format.interp import bilinear_taps, texel_centres_uv
    from tvbtf.render.blender_render import layered_package
    from tvbtf.shading.layer import evaluate_maps

    pkg = open_package(layered_package(tmp_path / "l.tvbtf"))
    m = pkg.manifest
    rng = np.random.default_rng(3)
    uv = rng.random((300, 2))
    view, light = np.array([0.2, 0.1, 0.97]), np.array([-0.3, 0.2, 0.93])
    view, light = view / np.linalg.norm(view), light / np.linalg.norm(light)
    age = 0.0  # a measured age: the first step's layer alone, plus its residual
    maps = pkg.analytic(0).reshape(-1, len(MAP_CHANNELS))
    idx, w = bilinear_taps(uv, m.width, m.height)
    by_texel = evaluate_maps(maps, view, light, pkg.analytic_model)  # (texels, 3)
    bsdfs = np.einsum("nt,ntc->nc", w, by_texel[idx])
    inputs = evaluate_maps(np.einsum("nt,ntk->nk", w, maps[idx]), view, light, pkg.analytic_model)
    np.testing.assert_allclose(Decoder(pkg, residual=False).decode(uv, view, light, age), bsdfs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(Decoder(pkg, residual=False, layer_blend="inputs").decode(uv, view, light, age), inputs,
                               rtol=1e-5, atol=1e-6)
    assert np.abs(bsdfs - inputs).max() > 0.05 * np.abs(bsdfs).max()  # random maps: the two differ
    for analytic in ("exact", "tabulated"):
        dec = Decoder(pkg, analytic=analytic)
        taps, weights = dec.decode_taps(uv, view, light, 5.0)  # half-way between the steps (0, 10)
        np.testing.assert_allclose(np.einsum("nsta,nstac->nc", weights, taps), dec.decode(uv, view, light, 5.0),
                                   rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(weights.sum(-1), 0.5 * w[:, None, :].repeat(2, 1))
    # each candidate: one step's layer of one texel, plus that step's residual at one of the 3 x 3
    # (view, light) vertices of its interpolation (the node path), or the residual interpolated
    # and blended between the steps (the OSL path)
    def residual_at(at, v=view, lt=light):
        return Decoder(pkg).decode(uv, v, lt, at) - Decoder(pkg, residual=False).decode(uv, v, lt, at)

    ang_idx, ang_w = Decoder(pkg).angular_taps(np.tile(view, (len(uv), 1)), np.tile(light, (len(uv), 1)))
    n_l = len(m.lights)
    taps, weights = Decoder(pkg).decode_taps(uv, view, light, 0.0)
    np.testing.assert_allclose(weights[:, 0], w[:, :, None] * ang_w[:, None, :])
    own0 = evaluate_maps(pkg.analytic(0).reshape(-1, len(MAP_CHANNELS)), view, light, pkg.analytic_model)
    for a in range(9):  # at a dome direction the interpolation is that vertex's value alone
        v_at, l_at = m.views.vectors[ang_idx[0, a] // n_l], m.lights.vectors[ang_idx[0, a] % n_l]
        np.testing.assert_allclose(taps[:, 0, :, a], residual_at(0.0, v_at, l_at)[:, None] + own0[idx],
                                   rtol=1e-5, atol=1e-5)

    steps = [s.age for s in m.steps]
    own = [evaluate_maps(pkg.analytic(k).reshape(-1, len(MAP_CHANNELS)), view, light, pkg.analytic_model)
           for k in range(2)]
    for at, share in ((0.0, 0.0), (5.0, 0.5)):
        taps, weights = Decoder(pkg).decode_taps(uv, view, light, at)
        np.testing.assert_allclose(weights[:, 1].sum((-1, -2)), share)
        for slot in range(2):
            if weights[:, slot].sum() > 0:  # picked at all
                interpolated = np.einsum("na,ntac->ntc", ang_w, taps[:, slot])
                np.testing.assert_allclose(interpolated, residual_at(steps[slot])[:, None] + own[slot][idx],
                                           rtol=1e-5, atol=1e-5)
        blended, weights = Decoder(pkg).decode_taps(uv, view, light, at, steps="blended")
        assert blended.shape == (len(uv), 1, 4, 1, 3) and np.array_equal(weights[:, 0, :, 0], w)
        layer = (1 - share) * own[0][idx] + share * own[1][idx]
        np.testing.assert_allclose(blended[:, 0, :, 0], residual_at(at)[:, None] + layer, rtol=1e-5, atol=1e-5)
    # at texel centres the blends agree and are decode_image
    centres = texel_centres_uv(m.width, m.height).reshape(-1, 2)
    image = Decoder(pkg).decode_image(view, light, 5.0).reshape(-1, 3)
    for blend in ("bsdfs", "inputs"):
        np.testing.assert_allclose(Decoder(pkg, layer_blend=blend).decode(centres, view, light, 5.0), image,
                                   rtol=1e-5, atol=1e-6)
    with pytest.raises(Exception, match="layer_blend"):
        Decoder(pkg, layer_blend="nearest")
