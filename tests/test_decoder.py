"""The reference decoder: exact at samples, continuous between them, true to the material model."""

import numpy as np
import pytest

from tvbtf.package.decode import Decoder, decode
from tvbtf.common.directions import spherical_to_vectors
from tvbtf.format.interp import texel_centres_uv
from tvbtf.package.io import open_package


@pytest.fixture(scope="module")
def pkg(random_package):
    with open_package(random_package) as p:
        yield p


def _truth(pkg, step):
    """(channels, H, W, V, L) reconstruction of a step straight from the factors."""
    return np.stack([pkg.factors(step, c).reconstruct() for c in range(3)])


def test_exact_at_measured_directions_ages_and_texel_centres(pkg):
    m = pkg.manifest
    dec = Decoder(pkg)
    uv = texel_centres_uv(m.width, m.height).reshape(-1, 2)
    rng = np.random.default_rng(0)
    for step, age in enumerate(m.ages):
        truth = _truth(pkg, step)
        for _ in range(6):
            v, l = rng.integers(len(m.views)), rng.integers(len(m.lights))
            got = dec.decode(uv, m.views.vectors[v], m.lights.vectors[l], age)
            want = truth[:, :, :, v, l].reshape(3, -1).T
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
            image = dec.decode_image(m.views.vectors[v], m.lights.vectors[l], age)
            np.testing.assert_allclose(image.reshape(-1, 3), want, rtol=1e-5, atol=1e-6)


def test_temporal_interpolation_is_linear_and_clamped(pkg):
    m = pkg.manifest
    dec = Decoder(pkg)
    v, l = m.views.vectors[3], m.lights.vectors[7]
    a0, a1, a2 = m.ages
    img = {a: dec.decode_image(v, l, a) for a in (a0, a1, a2)}
    mid = dec.decode_image(v, l, 0.25 * a1 + 0.75 * a2)
    np.testing.assert_allclose(mid, 0.25 * img[a1] + 0.75 * img[a2], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dec.decode_image(v, l, a0 - 100), img[a0], rtol=1e-6)
    np.testing.assert_allclose(dec.decode_image(v, l, a2 + 1e6), img[a2], rtol=1e-6)


def test_spatial_interpolation_is_bilinear_and_tiles(pkg):
    m = pkg.manifest
    dec = Decoder(pkg)
    v, l, age = m.views.vectors[0], m.lights.vectors[2], m.ages[1]
    image = dec.decode_image(v, l, age)
    w, h = m.width, m.height
    # halfway between texel (x, y) and (x + 1, y) is their average; across the border it wraps.
    for x, y in ((0, 0), (w - 1, 3), (4, h - 1)):
        u = (x + 1.0) / w
        vv = 1.0 - (y + 0.5) / h
        got = dec.decode([[u, vv]], v, l, age)[0]
        want = 0.5 * (image[y, x] + image[y, (x + 1) % w])
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    uv = np.array([[0.3, 0.6], [0.81, 0.05]])
    np.testing.assert_allclose(dec.decode(uv + [3.0, -2.0], v, l, age), dec.decode(uv, v, l, age), rtol=1e-5)


def test_continuous_in_direction_along_paths_crossing_edges(pkg):
    m = pkg.manifest
    dec = Decoder(pkg)
    n = 3000
    view_path = spherical_to_vectors(np.linspace(0, 85, n), np.full(n, 33.0))
    light_path = spherical_to_vectors(np.full(n, 50.0), np.linspace(0, 360, n))
    uv = np.full((n, 2), 0.37)
    for views, lights in ((view_path, m.lights.vectors[5]), (m.views.vectors[9], light_path)):
        values = dec.decode(uv, views, lights, m.ages[1] * 0.6)
        jumps = np.abs(np.diff(values, axis=0)).max()
        scale = np.abs(values).max()
        # 3000 samples over <= 360 degrees: a discontinuity would be a jump of order `scale`.
        assert jumps < 0.02 * scale, (jumps, scale)


def test_components_option_truncates_the_sum(pkg):
    m = pkg.manifest
    v, l, age = m.views.vectors[4], m.lights.vectors[4], m.ages[0]
    f = pkg.factors(0, 1)
    want = f.mean[4, 4] + f.spatial[:, :, :2] @ (f.singular_values[:2] * f.angular[4, 4, :2])
    got = Decoder(pkg, components=2).decode_image(v, l, age)[:, :, 1]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_zero_length_directions_are_treated_as_the_normal(pkg):
    m = pkg.manifest
    got = decode(pkg, [[0.5, 0.5]], [0, 0, 0], [0, 0, 0], m.ages[0])
    want = decode(pkg, [[0.5, 0.5]], [0, 0, 1], [0, 0, 1], m.ages[0])
    np.testing.assert_allclose(got, want)


def test_package_of_a_material_model_matches_the_model(rust_package, rust_material):
    """End to end: material model -> PCA (all components) -> EXR -> zip -> decoder, at measured samples."""
    from tvbtf.simulation.synth import material_btf

    with open_package(rust_package) as pkg:
        m = pkg.manifest
        truth = material_btf(rust_material, m.ages[1], m.views, m.lights)  # (3, H, W, V, L)
        dec = Decoder(pkg)
        got = np.stack([dec.decode_image(m.views.vectors[v], m.lights.vectors[l], m.ages[1])
                        for v in range(len(m.views)) for l in range(len(m.lights))])
    want = truth.transpose(3, 4, 1, 2, 0).reshape(got.shape)
    rel = np.linalg.norm(got - want) / np.linalg.norm(want)
    # Full rank (64 of 64 components): what is left is float32 rounding.
    assert rel < 1e-5, rel
