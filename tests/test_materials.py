"""The simulator's reflectance models against physical bounds (tvbtf.simulation.materials)."""

from __future__ import annotations

import numpy as np
import pytest

from tvbtf.common.directions import dome_subset
from tvbtf.simulation.materials import Lobe, SurfaceState, _microfacet, make_material, reflectance


def _flake_plate(tilt_deg: float, turn_deg: float, size: int = 4) -> SurfaceState:
    """A flat plate of identical flakes tilted by tilt_deg toward azimuth turn_deg (no diffuse)."""
    t, p = np.radians(tilt_deg), np.radians(turn_deg)
    normal = np.broadcast_to([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], (size, size, 3)).copy()
    full = lambda v: np.full((size, size), float(v))  # noqa: E731
    lobe = Lobe(full(1.0), np.full((size, size, 3), 0.5), full(0.22), full(0.22), full(0.0), normal=normal)
    return SurfaceState(full(0.0), np.zeros((size, size, 3)), [lobe], texel_mm=1.0)


@pytest.mark.parametrize("name", ["carpaint", "rust"])
def test_reflectance_is_bounded_over_the_dome(name):
    """No (view, light) pair of the small dome (all ten rings, up to 75 degrees) reads more than the sharpest lobe allows at its
    mirror direction: the clear coat (alpha 0.06) at 75 degrees reaches about 70 times a white
    target. A flake seen near its own horizon once read over 4000 (a division by its own
    clamped cosines)."""
    d = np.asarray(dome_subset("small").vectors)
    material = make_material(name, 16, seed=0)
    state = material.state(material.default_ages[-1])
    worst = max(float(reflectance(state, v, d).max()) for v in d)
    assert 1.0 < worst < 100.0


def test_a_tilted_flake_is_reciprocal_and_dark_beyond_its_horizon():
    plate = _flake_plate(30, 0)
    d = np.asarray(dome_subset("small").vectors)
    values = np.stack([reflectance(plate, v, d, shadows=np.ones((len(d), 4, 4)))[:, 0, 0, 0] for v in d])
    # reflectance factor = pi f cos(theta_l): f is symmetric in (view, light)
    cos_l = d[:, 2]
    brdf = values / cos_l[None, :]
    np.testing.assert_allclose(brdf, brdf.T, rtol=1e-4, atol=1e-7)
    # views and lights behind the flake's plane (tilted 30 degrees toward +x) see nothing of it
    flake_n = np.array([np.sin(np.radians(30)), 0.0, np.cos(np.radians(30))])
    behind = d @ flake_n <= 0
    assert behind.any() and np.all(values[behind] == 0) and np.all(values[:, behind] == 0)
    # and its highlight is where its normal is the half vector
    v, l = np.unravel_index(np.argmax(values), values.shape)
    h = (d[v] + d[l]) / np.linalg.norm(d[v] + d[l])
    assert np.degrees(np.arccos(h @ flake_n)) < 12


def test_car_paint_scratches_appear_one_by_one_and_then_weather():
    paint = make_material("carpaint", 32, seed=0)
    ages = paint.ages
    per_step = paint.SCRATCHES_PER_STEP
    for k in range(1, len(ages)):
        batch = [sc["age"] for sc in paint.scratches[(k - 1) * per_step:k * per_step]]
        assert all(ages[k - 1] < a <= ages[k] for a in batch) and len(set(batch)) == per_step
    alone = make_material("carpaint", 32, seed=0)

    def cover_of(sc):
        alone.scratches = [sc]
        return float(alone.scratch_maps(sc["age"])[0].sum())

    first = max(paint.scratches[:per_step], key=cover_of)  # the most visible of the first batch
    alone.scratches = [first]
    cover_before = alone.scratch_maps(first["age"] - 1e-6)[0]
    cover, _, marring_new = alone.scratch_maps(first["age"])
    _, _, marring_old = alone.scratch_maps(first["age"] + 50)
    groove = cover > 0.5
    assert groove.sum() >= 3 and not cover_before.any()  # all at once, at its own wash
    assert np.all(marring_new[groove] == 0)
    np.testing.assert_allclose(marring_old[groove], 1 - np.exp(-50 / paint.WEATHER_WASHES))
    # a marred groove scatters more light everywhere: brighter under a frontal view and light
    fresh = reflectance(alone.state(first["age"]), np.array([0, 0, 1.0]), np.array([[0.5, 0, 0.866]]))
    old = reflectance(alone.state(first["age"] + 50), np.array([0, 0, 1.0]), np.array([[0.5, 0, 0.866]]))
    assert np.all(old[0][groove].mean(-1) > fresh[0][groove].mean(-1))


def _lobe(shape: str, alpha: float) -> Lobe:
    one = np.ones((1, 1))
    return Lobe(one, np.ones((1, 1, 3)), alpha * one, alpha * one, 0 * one, shape=shape)


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.6])
def test_a_beckmann_lobe_is_reciprocal_conserves_energy_and_has_a_shorter_tail(alpha):
    """The lobe shape the fitted Principled BSDF (GGX) cannot express: reciprocal; its
    directional albedo (f0 = 1, Monte Carlo over the hemisphere, 200k draws: standard error
    under 1 %) at most 1 and no less than GGX's (fewer steep facets shadow each other: 0.84
    against 0.59 at alpha 0.6, equal within noise at 0.1); the same peak as
    GGX of the same alpha (D(h = n) = 1 / (pi alpha^2) for both), but far less light 3 alphas
    off the mirror (exp(-9) against GGX's 1 / 10^2)."""
    n = np.array([[[0.0, 0.0, 1.0]]])
    d = np.asarray(dome_subset("small").vectors)
    rng = np.random.default_rng(1)
    z, phi = rng.random(200_000), 2 * np.pi * rng.random(200_000)
    hemisphere = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], -1)
    albedo = {}
    for shape in ("ggx", "beckmann"):
        lobe = _lobe(shape, alpha)
        brdf = np.stack([_microfacet(lobe, n, v, d)[:, 0, 0, 0] for v in d])
        np.testing.assert_allclose(brdf, brdf.T, rtol=1e-6, atol=1e-9)
        view = np.array([np.sin(0.5), 0.0, np.cos(0.5)])
        albedo[shape] = 2 * np.pi * np.mean(_microfacet(lobe, n, view, hemisphere)[:, 0, 0, 0] * z)
    assert albedo["beckmann"] <= 1.02 and albedo["beckmann"] >= 0.97 * albedo["ggx"]
    v = np.array([0.0, 0.0, 1.0])
    mirror = _microfacet(_lobe("beckmann", alpha), n, v, v[None])[0, 0, 0, 0]
    np.testing.assert_allclose(mirror, _microfacet(_lobe("ggx", alpha), n, v, v[None])[0, 0, 0, 0], rtol=1e-3)
    off = np.arctan(3 * alpha)  # half vector three alphas (in slope) from the normal
    light = np.array([[np.sin(2 * off), 0.0, np.cos(2 * off)]])
    ratio = _microfacet(_lobe("beckmann", alpha), n, v, light) / _microfacet(_lobe("ggx", alpha), n, v, light)
    assert float(ratio.max()) < 0.05


def test_lobe_shapes_are_a_choice_of_rust_and_car_paint_only():
    for name in ("rust", "carpaint"):
        ggx, beckmann = (make_material(name, 8, seed=3, lobes=s) for s in ("ggx", "beckmann"))
        age = ggx.default_ages[1]
        a, b = ggx.state(age), beckmann.state(age)
        np.testing.assert_array_equal(a.diffuse, b.diffuse)  # same texture and aging, other lobes
        # the steel's lobe, the flakes' lobe (car paint's scratch glint and coat stay GGX)
        assert b.lobes[0].shape == "beckmann" and all(lobe.shape == "ggx" for lobe in a.lobes + b.lobes[1:])
        assert "beckmann" in beckmann.description() and "beckmann" not in ggx.description()
        view = np.array([0.0, 0.0, 1.0])
        assert not np.allclose(reflectance(a, view, np.array([[0.3, 0.0, 0.954]])),
                               reflectance(b, view, np.array([[0.3, 0.0, 0.954]])))
    with pytest.raises(ValueError, match="lobe shapes are a choice of rust and carpaint"):
        make_material("lambert", 4, lobes="beckmann")
    with pytest.raises(ValueError, match="unknown lobe shape"):
        make_material("rust", 4, lobes="phong")


def test_the_default_lobes_are_outside_the_fits_model():
    """Issue 19: rust's steel and car paint's flakes are Beckmann unless GGX is asked for, and
    footage records the lobes it was made with (the other materials have no choice)."""
    from tvbtf.simulation.simulate import SimConfig

    for name in ("rust", "carpaint"):
        assert make_material(name, 4).lobes == "beckmann" == make_material(name, 4, lobes=None).lobes
        assert make_material(name, 4, lobes="ggx").lobes == "ggx"
        assert SimConfig(material=name).lobes == "beckmann"
        assert SimConfig(material=name, lobes="ggx").lobes == "ggx"
    for name in ("lambert", "ggx"):
        assert make_material(name, 4).lobes == "ggx" == SimConfig(material=name).lobes
