"""Per-texel time warping (tvbtf.compression.warp) and `tvbtf eval --holdout`, against analytic fronts and
the simulated rust."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tvbtf.compression.warp import blend, estimate_interval, otsu_threshold


def _disc_steps(radius_a: float, radius_b: float, size: int = 48):
    """A dark disc on a bright plate growing from radius_a to radius_b (2 samples per texel)."""
    y, x = np.mgrid[0:size, 0:size]
    r = np.hypot(x - size / 2 + 0.5, y - size / 2 + 0.5)
    plate = lambda radius: np.where(r[..., None] < radius, [0.1, 0.05], [0.8, 0.9])  # noqa: E731
    return plate(radius_a), plate(radius_b), r


def test_a_growing_front_is_timed_by_distance():
    a, b, r = _disc_steps(6, 18)
    warp = estimate_interval(a, b)
    assert warp.kinds["front"] == 1 and warp.changed.sum() == ((r >= 6) & (r < 18)).sum()
    ring = warp.changed
    # onset rises linearly from the old edge (radius 6) to the new one (18)
    expected = (r[ring] - 6) / 12
    assert np.abs(warp.onset[ring] - expected).mean() < 0.06
    # half-way through the interval the disc has radius 12 (+- a texel), not a half-dark veil:
    # the ramps hedge (at least 70 % of the interval), so the weight falls with the radius
    w = warp.weight(0.5)
    dark = w > 0.5
    inside = r < 11
    outside = r > 13
    assert dark[ring & inside].all() and not dark[ring & outside].any()
    by_radius = [w[ring & (r >= k) & (r < k + 1)].mean() for k in range(6, 18)]
    assert np.all(np.diff(by_radius) < 0) and by_radius[0] > 0.85 and by_radius[-1] < 0.15
    # sharpened to the texel footprint's ramps (1.5 texels of 12), it settles: an edge, not a blend
    w = warp.weight(0.5, sharpness=6.0)
    assert dark[ring & inside].all() and not (w > 0.5)[ring & outside].any()
    assert np.isin(np.round(w[ring & (inside | outside)], 6), [0.0, 1.0]).mean() > 0.6


def test_unchanged_texels_stay_linear_and_noise_changes_nothing():
    rng = np.random.default_rng(0)
    a = rng.normal(0.5, 0.01, (32, 32, 8))
    b = a + rng.normal(0, 0.01, a.shape)
    warp = estimate_interval(a, b)
    assert not warp.changed.any()
    np.testing.assert_allclose(warp.weight(0.3), 0.3)


def test_a_change_over_nearly_the_whole_plate_is_found():
    """Rust spreading over most of the plate at uneven depth while its first spots only mature:
    no two clear groups (Otsu's separation about 0.70) and the least-changed tenth is no noise
    floor, but the change is solid regions, so Otsu's split stands (the demo's rust 10 -> 70 min
    once found 8 % of its texels changing)."""
    from tvbtf.simulation.materials import tileable_noise

    rng = np.random.default_rng(0)
    size = 48
    amount = 0.4 + 0.6 * tileable_noise(size, size, rng, octaves=2, base=1)
    y, x = np.mgrid[0:size, 0:size]
    spots = np.zeros((size, size), bool)
    for cx, cy in rng.uniform(0, size, (8, 2)):
        spots |= np.hypot(x - cx, y - cy) < 3
    amount = np.where(spots, 0.1, amount)
    a = 0.8 + rng.normal(0, 0.01, (size, size, 8))
    a[spots] = 0.2
    b = a - amount[..., None] * 0.6 + rng.normal(0, 0.01, a.shape)
    assert otsu_threshold(np.sqrt(np.mean((b - a) ** 2, -1)))[1] < 0.8
    warp = estimate_interval(a, b)
    assert np.mean(warp.changed == ~spots) > 0.98 and warp.kinds["front"] >= 1


def _nuclei_plate(size: int = 48, matures: bool = True, seed: int = 0, nuclei: int = 12):
    """A clean plate on which nuclei appear and grow at one pace until they cover nearly all of
    it: a texel turns at t_on (its distance to the nearest nucleus plus that nucleus's birth),
    and from then on matures, darkening by 0.3 over the interval (matures=False: it darkens by
    a smooth random field instead, unrelated to when it turned). Returns the states at interval
    fractions 0 and 1, the state function and t_on."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size]
    centres = rng.uniform(0, size, (nuclei, 2))
    head = rng.uniform(0, 0.3, nuclei)  # born at different times
    d = np.min([np.hypot((x - cx + size / 2) % size - size / 2, (y - cy + size / 2) % size - size / 2) / 16.0 + h
                for (cx, cy), h in zip(centres, head)], axis=0)
    t_on = np.clip(d, 0, None)
    texture = 0.05 * rng.random((size, size, 1))
    from tvbtf.simulation.materials import tileable_noise

    unrelated = tileable_noise(size, size, rng, octaves=3, base=2)[..., None]

    def state(t):
        turned = (t_on < t)[..., None]
        age = np.clip(t - t_on, 0, None)[..., None]
        old = np.array([0.8, 0.8, 0.85, 0.9]) + texture
        new = np.array([0.35, 0.2, 0.1, 0.3]) - 0.3 * (age if matures else unrelated * (t > 0)) + texture
        return np.where(turned, new, old)

    return state(0.0), state(1.0), state, t_on


def test_nuclei_over_nearly_the_whole_plate_are_ordered_by_how_far_they_matured():
    """Nuclei that merge over nearly the whole plate between two steps: the few texels still
    old at the later step are no guide to when the rest turned (they are where it turned last),
    but how far each texel has matured is. The change is one lump with a small group of old
    texels beside it: Otsu's equal-variance split cut such a lump at its middle (half the rust
    called unchanged, the rest thin strips taken for scratches: -3.3 dB against linear on tuning
    seed 1); the minimum-error split takes it all in."""
    from scipy import stats

    a, b, state, t_on = _nuclei_plate()
    assert 0.9 < np.mean(t_on < 1) < 0.99
    warp = estimate_interval(a, b)
    turning = t_on < 1
    # bounds from plate seeds 0-9 (seed 7, where every texel turns, left out): the changed set
    # was exact on all, the order's rank correlation with the truth 0.72-0.94 (seed 0: 0.89),
    # and the warped half-way state never farther from the truth than the cross-fade (0.71-1.0
    # of its squared error; seed 0: 0.92)
    assert np.mean(warp.changed == turning) > 0.97 and warp.kinds["scratch"] == 0
    assert stats.spearmanr(warp.onset[turning], t_on[turning])[0] > 0.65
    truth = state(0.5)
    err = lambda w: np.mean((blend(a, b, w) - truth) ** 2)  # noqa: E731
    assert err(warp.weight(0.5)) < err(np.full(a.shape[:2], 0.5))


def test_cues_that_disagree_give_linear():
    """A later state whose differences have nothing to do with when each texel turned: the two
    cues do not agree, neither can be trusted, and the ramps are (nearly) the cross-fade."""
    a, b, state, t_on = _nuclei_plate(matures=False)
    warp = estimate_interval(a, b)
    timed = warp.changed
    # plate seeds 0-9 (7 left out): support at most 0.17, weights within 0.18 of linear's
    assert warp.support[timed].max() < 0.25
    np.testing.assert_allclose(warp.weight(0.3)[timed], 0.3, atol=0.25)


def test_otsu_separates_two_groups():
    values = np.concatenate([np.full(900, 0.1), np.full(100, 0.9)])
    t, separation = otsu_threshold(values)
    assert 0.1 < t < 0.9 and separation > 0.95


# The warp's widths and priors were chosen on seeds 0-2 (docs/compression.md); these tests use
# seed 10, the first of the validation seeds, and bounds that held on every validation seed
# measured (10-15, tables in docs/compression.md), with a margin.
VALIDATION_SEED = 10


def _synth_package(tmp_path_factory, name: str, seed: int = VALIDATION_SEED):
    """A package of the material straight from the simulator (tiny dome, 48 texels, exact PCA
    at 24 components): the ground truth's own steps, without capture noise."""
    from tvbtf.common.directions import dome_subset
    from tvbtf.simulation.materials import make_material, material_ages
    from tvbtf.package.io import write_package
    from tvbtf.simulation.synth import synth_content

    d = dome_subset("tiny")
    content = synth_content(make_material(name, 48, seed=seed), material_ages(name), d, d, components=24)
    return write_package(tmp_path_factory.mktemp("warp") / f"{name}{seed}.tvbtf", content)


@pytest.fixture(scope="module")
def rust_synth(tmp_path_factory):
    return _synth_package(tmp_path_factory, "rust")


def test_holdout_warped_beats_linear_on_rust(rust_synth, tvbtf_cli):
    """Rust at 40 min predicted from 10 and 70 min: the rust front is where it is, not a veil.
    Over validation seeds 10-15 warped gained 2.9-5.3 dB, SSIM 0.050-0.085 and state accuracy
    0.40-0.59 (seed 10: 24.1 vs 19.8 dB, SSIM 0.908 vs 0.829, state 85 vs 45 %)."""
    report = json.loads(tvbtf_cli("eval", rust_synth, "--holdout", "2", "--json", check=True).stdout)
    lin, war = report["linear"], report["warped"]
    assert report["tau"] == pytest.approx(0.5) and report["changed_fraction"] > 0.3
    assert war["psnr_db"] > lin["psnr_db"] + 2.0
    assert war["ssim"] > lin["ssim"] + 0.03
    assert war["state_accuracy"] > lin["state_accuracy"] + 0.25
    # 10 min from a clean plate and 40 min: nuclei, ordered by how far each texel's rust has
    # matured by 40 min as well as by the square-root prior. Over seeds 10-15 warped gained
    # 1.2-3.1 dB, SSIM 0.025-0.043 and state accuracy 0.01-0.09 (seed 10: 28.1 vs 25.5 dB,
    # SSIM 0.963 vs 0.932); before the maturity order it gained -0.26 to +2.3 dB and predicted
    # the state of fewer texels than linear
    report = json.loads(tvbtf_cli("eval", rust_synth, "--holdout", "1", "--json", check=True).stdout)
    lin, war = report["linear"], report["warped"]
    assert report["regions"]["nucleus"] >= 1
    assert war["psnr_db"] > lin["psnr_db"] + 0.5 and war["ssim"] > lin["ssim"] + 0.01
    assert war["state_accuracy"] > lin["state_accuracy"] - 0.05


@pytest.fixture(scope="module")
def carpaint_synth(tmp_path_factory):
    return _synth_package(tmp_path_factory, "carpaint")


def test_holdout_warped_beats_linear_on_carpaint(carpaint_synth, tvbtf_cli):
    """Car paint at 25, 50 and 75 washes, each predicted from its neighbours: the scratches made
    in between appear one by one, the most weathered first. A guessed order would lose to
    linear's half-way blend (an expected square error of d^2 / 2 against d^2 / 4), so winning
    on average means the weathering order is mostly right; the ramps widen with how few
    scratches the interval has (scratch_width), so an uneven pace costs little. Over validation
    seeds 10-15 (18 hold-outs) warped never lost (least +0.13 dB, seed 11 at 75 washes, where
    the fixed-width ramps lost 0.82 dB), its SSIM was never below linear's (least +0.0016),
    and its mean gain per seed was 4.1-5.9 dB in PSNR and 0.30-0.54 in state accuracy (seed
    10: +7.5 / +4.9 / +5.3 dB)."""
    margins = []
    for k in (1, 2, 3):
        report = json.loads(tvbtf_cli("eval", carpaint_synth, "--holdout", str(k), "--json", check=True).stdout)
        lin, war = report["linear"], report["warped"]
        assert report["regions"]["scratch"] >= 3
        assert war["psnr_db"] > lin["psnr_db"] - 0.5 and war["ssim"] > lin["ssim"] - 0.001, (k, lin, war)
        margins.append((war["psnr_db"] - lin["psnr_db"], war["state_accuracy"] - lin["state_accuracy"]))
    psnr, state = np.mean(margins, axis=0)
    assert psnr > 3.0 and state > 0.2, margins


def test_scratch_ramps_widen_as_the_scratches_get_fewer():
    """The pace's share of a scratch ramp: n equal scratches give sqrt(2 pi / (4 n)) added to
    SCRATCH_WIDTH in quadrature; one scratch that carries nearly all the change counts as one
    (the ramp spans the interval)."""
    from tvbtf.compression.warp import SCRATCH_WIDTH, scratch_width

    change = np.zeros((40, 40))
    labels = np.zeros((40, 40), int)
    for i in range(8):  # eight equal scratches, rows 0, 5, ..., 35
        change[5 * i, 5:25] = 1.0
        labels[5 * i, 5:25] = i + 1
    width = scratch_width(change, labels, np.arange(1, 9))
    assert width == pytest.approx(np.hypot(SCRATCH_WIDTH, np.sqrt(2 * np.pi / 32)))
    assert scratch_width(change, labels, np.arange(1, 3)) > width  # two of them: wider
    change[0, 5:25] = 20.0  # one scratch dominates the change
    assert scratch_width(change, labels, np.arange(1, 9)) == 1.0
    np.testing.assert_allclose(scratch_width(np.ones((4, 4)), np.ones((4, 4), int), np.array([1])), 1.0)
    assert scratch_width(np.zeros((4, 4)), np.ones((4, 4), int), np.array([1])) == 1.0  # nothing changed


def test_holdout_refuses_the_first_and_last_steps(rust_synth, tvbtf_cli):
    proc = tvbtf_cli("eval", rust_synth, "--holdout", "3")
    assert proc.returncode == 2 and "--holdout: 3 is not a middle step" in proc.stderr


# ----------------------------------------------------------------------------- in packages


def test_package_stores_the_maps_and_older_packages_still_read(rust_synth, random_zip):
    from tvbtf.package.io import open_package
    from tvbtf.compression.warp import estimate_warps

    with open_package(rust_synth) as pkg:
        assert pkg.manifest.format_version == 2 and len(pkg.manifest.time_warp) == 3
        factors = [[pkg.factors(s, c) for c in range(3)] for s in range(4)]
        np.testing.assert_array_equal(pkg.time_warp(1), estimate_warps(factors)[1])  # float32 maps, exact
    with open_package(random_zip) as old:  # written without maps: still version 1
        assert old.manifest.format_version == 1 and not old.has_time_warp


def test_a_version_1_manifest_cannot_carry_maps(rust_synth, tmp_path):
    from tvbtf.format.errors import PackageError
    from tvbtf.format.schema import parse_manifest
    import zipfile

    doc = json.loads(zipfile.ZipFile(rust_synth).read("manifest.json"))
    doc["format_version"] = 1
    with pytest.raises(PackageError, match="time_warp: unknown field"):
        parse_manifest(doc)
    doc["format_version"] = 2
    doc["time_warp"]["intervals"].pop()
    with pytest.raises(PackageError, match="one per interval"):
        parse_manifest(doc)


def test_warped_decoding_is_exact_at_measured_ages_and_follows_the_maps(rust_synth):
    from tvbtf.package.decode import Decoder
    from tvbtf.format.interp import texel_centres_uv
    from tvbtf.package.io import open_package
    from tvbtf.compression.warp import ramp_weight

    with open_package(rust_synth) as pkg:
        linear, warped = Decoder(pkg), Decoder(pkg, mode="warped", sharpness=2.0)
        view, light = np.array([0.3, -0.2, 0.93]), np.array([-0.4, 0.1, 0.91])
        view, light = view / np.linalg.norm(view), light / np.linalg.norm(light)
        for age in pkg.manifest.ages:
            np.testing.assert_array_equal(warped.decode_image(view, light, age), linear.decode_image(view, light, age))
        # between 10 and 40 min: per texel, the blend of the two steps the maps say
        a, b = (linear.decode_image(view, light, t).astype(np.float64) for t in (10.0, 40.0))
        maps = pkg.time_warp(1)
        w = ramp_weight(0.3, maps[..., 0], maps[..., 1], maps[..., 2], 2.0)[..., None]
        image = warped.decode_image(view, light, 19.0)
        np.testing.assert_allclose(image, (1 - w) * a + w * b, atol=2e-6)
        # point queries at texel centres agree with the image
        m = pkg.manifest
        uv = texel_centres_uv(m.width, m.height).reshape(-1, 2)
        points = warped.decode(uv, view, light, 19.0).reshape(image.shape)
        np.testing.assert_allclose(points, image, atol=2e-6)
        assert np.abs(image - linear.decode_image(view, light, 19.0)).max() > 0.02  # it does change something


def test_warped_needs_maps(random_zip, tvbtf_cli, tmp_path):
    proc = tvbtf_cli("decode", random_zip, "--view", "0,0", "--light", "30,0", "--age", "5",
                     "--out", tmp_path / "o.exr", "--interpolation", "warped")
    assert proc.returncode == 2 and "has no time-warp maps" in proc.stderr, proc.stderr


def test_unmeasured_columns_are_kept_in_version_3_and_left_out_of_the_warp(rust_synth, tmp_path):
    """Columns clipped at every exposure for part of the sample hold the compression's fill-in,
    which differs from step to step everywhere (the demo's car paint: 2 of the 256 sampled
    columns made 36 % of its texels look changed, against 21 % without them). The package keeps
    their indices (format version 3) and the warp, in compress and in eval --holdout, leaves
    them out."""
    import zipfile

    from tvbtf.format.errors import PackageError
    from tvbtf.format.schema import parse_manifest
    from tvbtf.quality.holdout import holdout
    from tvbtf.package.io import PackageContent, open_package, write_package
    from tvbtf.compression.warp import estimate_warps, sample_columns

    def load():
        with open_package(rust_synth) as pkg:
            return pkg.manifest, [[pkg.factors(s, c) for c in range(3)] for s in range(len(pkg.manifest.steps))]

    m, clean = load()
    _, factors = load()
    n_l = len(m.lights)
    bad = [int(c) for c in sample_columns(len(m.views), n_l)[[10, 100]]]
    rng = np.random.default_rng(0)
    for per_channel in factors:  # fill-in that changes everywhere, step to step
        for f in per_channel:
            for c in bad:
                f.mean[c // n_l, c % n_l] += 400.0 * rng.random()
    kept = estimate_warps(factors, unmeasured=bad)
    assert all(np.array_equal(x, y) for x, y in zip(kept, estimate_warps(clean, unmeasured=bad)))
    spoiled = estimate_warps(factors)
    assert not all(np.array_equal(x, y) for x, y in zip(spoiled, kept))

    def package(name, warp, unmeasured):
        content = PackageContent(
            material_name="rust", size_mm=m.size_mm, views=m.views, lights=m.lights, time_unit=m.time_unit,
            steps=m.steps, factors=factors, time_warp=warp, unmeasured_columns=unmeasured)
        return write_package(tmp_path / name, content)

    v3 = package("v3.tvbtf", kept, [bad[1], bad[0], bad[1]])
    v2 = package("v2.tvbtf", spoiled, [])
    with open_package(v3) as pkg:
        assert pkg.manifest.format_version == 3 and pkg.manifest.unmeasured_columns == tuple(sorted(bad))
    with open_package(v2) as pkg:
        assert pkg.manifest.format_version == 2 and pkg.manifest.unmeasured_columns == ()
    # eval --holdout on the package leaves them out as well: it finds what the clean data shows;
    # counting them turns the front into a nucleus (and more) and costs the warped prediction
    # 4.5-6.9 dB (measured on seeds 10-13)
    clean, with_v3, with_v2 = holdout(rust_synth, 2), holdout(v3, 2), holdout(v2, 2)
    assert abs(with_v3["changed_fraction"] - clean["changed_fraction"]) < 0.01
    assert with_v3["regions"] == clean["regions"] != with_v2["regions"]
    assert with_v2["warped"]["psnr_db"] < clean["warped"]["psnr_db"] - 2.0

    doc = json.loads(zipfile.ZipFile(v3).read("manifest.json"))
    doc["format_version"] = 2
    with pytest.raises(PackageError, match="unmeasured_columns: unknown field"):
        parse_manifest(doc)
    doc["format_version"] = 3
    doc["time_warp"]["unmeasured_columns"] = [max(bad), min(bad)]
    with pytest.raises(PackageError, match="increasing column indices"):
        parse_manifest(doc)
