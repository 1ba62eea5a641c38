"""The simulator's reflectance models against physical bounds (tvbtf.simulation.materials)."""

from __future__ import annotations

import numpy as np
import pytest

from tvbtf.common.directions import dome_subset
from tvbtf.simulation.materials import Lobe, SurfaceState, make_material, reflectance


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
