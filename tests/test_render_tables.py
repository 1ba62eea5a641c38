"""The renderers' data and arithmetic (tvbtf.format.render_tables), replayed in numpy on the
very atlas the Blender extension uploads, against the reference decoder."""

import numpy as np
import pytest

from tvbtf.package.decode import Decoder
from tvbtf.common.directions import dome_subset, spherical_to_vectors
from tvbtf.format.interp import SphericalInterpolator
from tvbtf.format.render_tables import atlas_decode, build_atlas, cell_id_map, interpolation_cells, shader_weights
from tvbtf.package.io import open_package


@pytest.mark.parametrize("dome", ["tiny", "full"])
def test_cell_lookup_reproduces_the_decoders_weights(dome):
    d = dome_subset(dome)
    rows, verts = interpolation_cells(d.vectors, d.triangles)
    ids = cell_id_map(d.vectors, d.triangles)
    rng = np.random.default_rng(0)
    q = spherical_to_vectors(rng.uniform(0, 89, 4000), rng.uniform(0, 360, 4000))
    q = np.vstack([q, d.vectors])
    si = SphericalInterpolator(d.vectors, d.triangles)
    ref_idx, ref_w = si.weights(q)
    got_idx, got_w = shader_weights(rows, verts, ids, q)
    dense = lambda idx, w: np.bincount((np.arange(len(q))[:, None] * len(d) + idx).ravel(), w.ravel(),
                                       minlength=len(q) * len(d)).reshape(len(q), len(d))
    diff = np.abs(dense(ref_idx, ref_w) - dense(got_idx, got_w)).sum(axis=1)
    assert np.median(diff) < 1e-9
    # Within a texel (0.35 degrees) of a cell edge the map may name the neighbouring cell,
    # whose weights there are off by the distance times the change of slope: small and rare.
    assert np.percentile(diff, 99) < 0.02 and diff.max() < 0.08
    np.testing.assert_allclose(dense(got_idx, got_w)[-len(d):], np.eye(len(d)), atol=1e-9)


def _atlas_of(path):
    pkg = open_package(path)
    def load(s, ch):
        f = pkg.factors(s, ch)
        return f.mean, f.singular_values, f.spatial, f.angular
    warp = pkg.time_warp if pkg.has_time_warp else None
    image, layout = build_atlas(pkg.manifest, load, components=5, load_warp=warp)
    return pkg, image, layout


@pytest.fixture(scope="module")
def atlas(random_package):
    return _atlas_of(random_package)


@pytest.fixture(scope="module")
def warped_atlas(warped_package):
    return _atlas_of(warped_package)


def _queries(m, n, seed):
    rng = np.random.default_rng(seed)
    uv = rng.random((n, 2)) * 3 - 1
    views = np.vstack([m.views.vectors[rng.integers(len(m.views), size=n // 2)],
                       spherical_to_vectors(rng.uniform(0, 80, n - n // 2), rng.uniform(0, 360, n - n // 2))])
    lights = np.vstack([m.lights.vectors[rng.integers(len(m.lights), size=n // 2)],
                        spherical_to_vectors(rng.uniform(0, 80, n - n // 2), rng.uniform(0, 360, n - n // 2))])
    return uv, views, lights, rng.uniform(-5, 50, n)


@pytest.mark.parametrize("sharpness", [1.0, 0.5, 4.0])
def test_warped_atlas_decode_agrees_with_the_decoder(warped_atlas, sharpness):
    """Warped interpolation: the maps sampled bilinearly from the atlas's warp blocks, then the
    ramp, as the decoder does from the package's maps; held as tightly as linear."""
    pkg, image, layout = warped_atlas
    assert layout["time_warp"]
    uv, views, lights, ages = _queries(pkg.manifest, 3000, 5)
    want = Decoder(pkg, mode="warped", sharpness=sharpness).decode(uv, views, lights, ages)
    got = atlas_decode(image, layout, uv, views, lights, ages, mode="warped", sharpness=sharpness)
    assert np.linalg.norm(got - want) / np.linalg.norm(want) < 2e-3
    np.testing.assert_allclose(got[:1500], want[:1500], rtol=1e-4, atol=1e-5)
    linear = Decoder(pkg).decode(uv, views, lights, ages)
    assert np.linalg.norm(linear - want) / np.linalg.norm(want) > 0.05  # the maps do matter here


def test_an_atlas_without_maps_warps_like_linear(atlas):
    """A version 1 package's atlas holds identity ramps: warped is then exactly linear."""
    pkg, image, layout = atlas
    assert not layout["time_warp"]
    uv, views, lights, ages = _queries(pkg.manifest, 500, 6)
    np.testing.assert_array_equal(atlas_decode(image, layout, uv, views, lights, ages, mode="warped", sharpness=3.0),
                                  atlas_decode(image, layout, uv, views, lights, ages))


def test_atlas_decode_agrees_with_the_decoder(atlas):
    pkg, image, layout = atlas
    m = pkg.manifest
    rng = np.random.default_rng(1)
    n = 3000
    uv = rng.random((n, 2)) * 3 - 1
    views = np.vstack([m.views.vectors[rng.integers(len(m.views), size=n // 2)],
                       spherical_to_vectors(rng.uniform(0, 80, n - n // 2), rng.uniform(0, 360, n - n // 2))])
    lights = np.vstack([m.lights.vectors[rng.integers(len(m.lights), size=n // 2)],
                        spherical_to_vectors(rng.uniform(0, 80, n - n // 2), rng.uniform(0, 360, n - n // 2))])
    ages = rng.uniform(-5, 50, n)
    want = Decoder(pkg).decode(uv, views, lights, ages)
    got = atlas_decode(image, layout, uv, views, lights, ages)
    rel = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert rel < 2e-3, rel
    half = n // 2  # measured directions: the cell lookup is exact there
    np.testing.assert_allclose(got[:half], want[:half], rtol=1e-4, atol=1e-5)


def test_atlas_layout_bands_are_identical_per_step(atlas):
    _, image, layout = atlas
    assert layout["steps"] == 3 and image.shape[0] >= 3 * layout["band_height"]
    assert layout["terms"] == 6 and layout["blocks"] == 2
    assert np.isfinite(image).all()


@pytest.mark.parametrize("which", ["atlas", "warped_atlas"])
def test_atlas_directory_row_holds_the_layout(which, request):
    """The OSL shader reads the layout from the atlas's top row, nothing else: it must say
    exactly what build_atlas laid out, and atlas_decode driven by it gives the same values."""
    from tvbtf.format.render_tables import read_directory

    _, image, layout = request.getfixturevalue(which)
    directory = read_directory(image)
    for key, value in directory.items():
        want = layout[key]
        if isinstance(want, (list, tuple)):
            want = np.asarray(want).tolist()
        assert np.asarray(value).tolist() == want, key
    rng = np.random.default_rng(3)
    uv = rng.random((200, 2))
    d = spherical_to_vectors(rng.uniform(0, 80, 200), rng.uniform(0, 360, 200))
    ages = rng.uniform(0, 40, 200)
    merged = {**layout, **directory}
    for mode in ("linear", "warped"):
        np.testing.assert_array_equal(atlas_decode(image, merged, uv, d, d[::-1], ages, mode),
                                      atlas_decode(image, layout, uv, d, d[::-1], ages, mode))


def test_world_albedo_of_a_lambertian_is_its_albedo():
    """The world-light term: a Lambertian of albedo a must give a at every texel and age."""
    from tvbtf.common.directions import dome_subset
    from tvbtf.format.render_tables import atlas_albedo
    from tvbtf.simulation.materials import make_material
    from tvbtf.package.io import ChannelFactors  # noqa: F401  (content type used by synth)
    from tvbtf.simulation.synth import synth_content

    d = dome_subset("small")
    content = synth_content(make_material("lambert", 4, albedo=0.35, ages=(0.0,)), (0.0,), d, d, 2)

    class M:  # the manifest fields build_atlas reads
        width = height = 4
        views = lights = d
        steps = content.steps

    def load(s, ch):
        f = content.factors[s][ch]
        return f.mean, f.singular_values, f.spatial, f.angular

    image, layout = build_atlas(M, load, components=2)
    got = atlas_albedo(image, layout, np.random.default_rng(0).random((50, 2)), 0.0)
    np.testing.assert_allclose(got, 0.35, rtol=1e-4)


def test_an_auto_width_atlas_is_smaller_and_decodes_like_a_2048_one(warped_package):
    """width=None (the default) packs the same blocks into the narrowest-area atlas: fewer
    texels than the old fixed 2048, and the shaders' arithmetic on it gives the same values."""
    from tvbtf.format.render_tables import AUTO_WIDTH_STEP, read_directory

    pkg = open_package(warped_package)
    def load(s, ch):
        f = pkg.factors(s, ch)
        return f.mean, f.singular_values, f.spatial, f.angular
    fixed, fixed_layout = build_atlas(pkg.manifest, load, components=5, width=2048, load_warp=pkg.time_warp)
    auto, layout = build_atlas(pkg.manifest, load, components=5, load_warp=pkg.time_warp)
    assert fixed.shape[1] == 2048 and fixed_layout["size"] == [2048, fixed.shape[0]]
    assert layout["size"] == [auto.shape[1], auto.shape[0]] and auto.shape[1] % AUTO_WIDTH_STEP == 0
    assert auto.shape[0] * auto.shape[1] < 0.6 * fixed.shape[0] * fixed.shape[1], (auto.shape, fixed.shape)
    assert read_directory(auto)["band_height"] == layout["band_height"]
    uv, views, lights, ages = _queries(pkg.manifest, 3000, 8)
    for mode in ("linear", "warped"):
        want = atlas_decode(fixed, fixed_layout, uv, views, lights, ages, mode, 2.0)
        got = atlas_decode(auto, layout, uv, views, lights, ages, mode, 2.0)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)  # only the texel offsets differ
    nonzero = lambda img: np.sort(img[:-1][img[:-1] != 0])  # the blocks' texels, without the directory row
    np.testing.assert_array_equal(nonzero(auto), nonzero(fixed))  # the same texels, less padding
    narrow, narrow_layout = build_atlas(pkg.manifest, load, components=5, width=700, load_warp=pkg.time_warp)
    assert narrow.shape[1] == 700
    np.testing.assert_allclose(atlas_decode(narrow, narrow_layout, uv, views, lights, ages),
                               atlas_decode(fixed, fixed_layout, uv, views, lights, ages), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="does not fit"):
        build_atlas(pkg.manifest, load, components=5, width=300)  # the 512-texel id maps


def test_packing_keeps_blocks_inside_the_width_and_apart():
    from tvbtf.format.render_tables import choose_width, shelf_pack

    rng = np.random.default_rng(0)
    for trial in range(200):
        shapes = [tuple(int(v) for v in rng.integers(1, 80, 2)) for _ in range(rng.integers(1, 30))]
        width = int(rng.integers(max(w for _, w in shapes), 300))
        origins, height = shelf_pack(shapes, width)
        assert height % 4 == 0 and height >= 4
        cover = np.zeros((height, width), int)
        for (h, w), (x, y) in zip(shapes, origins):
            assert x + w <= width and y + h <= height
            cover[y:y + h, x:x + w] += 1
        assert cover.max() == 1
    shapes = [(34, 34), (9, 9)] * 6 + [(34, 34), (34, 34)]
    shared = [(20, 4), (512, 512), (20, 4), (512, 512)]
    best = choose_width(shapes, shared, steps=3, directory_length=30)
    assert best % 4 == 0 and best >= 512
    from tvbtf.format.render_tables import atlas_height
    area = best * atlas_height(shapes, shared, 3, best)
    assert all(w * atlas_height(shapes, shared, 3, w) >= area for w in range(512, 4097, 4))
    assert choose_width([(4, 5000)], [], 1, 10) == 5000  # wider than AUTO_WIDTH_MAX: the narrowest possible
