"""The dome's direction sets and the barycentric interpolation over their triangulation."""

import numpy as np
import pytest

from tvbtf.common.directions import DOME_RINGS, dome_direction_set, dome_subset, spherical_to_vectors
from tvbtf.format.interp import SphericalInterpolator
from tvbtf.format.schema import triangulation_problem


def test_dome_has_151_directions_in_the_documented_rings():
    d = dome_direction_set()
    assert len(d) == 151
    angles = d.angles_deg()
    rings = {}
    for theta, phi in angles:
        rings.setdefault(round(theta, 6), []).append(phi)
    assert sorted(rings) == [r[0] for r in DOME_RINGS]
    for theta, count, offset in DOME_RINGS:
        phis = np.sort(rings[theta])
        assert len(phis) == count
        assert phis[0] == pytest.approx(offset % (360 / count), abs=1e-9)
        np.testing.assert_allclose(np.diff(phis), 360.0 / count, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(d.vectors, axis=1), 1.0, atol=1e-15)


@pytest.mark.parametrize("kind,count", [("full", 151), ("small", 52), ("tiny", 25)])
def test_subsets_are_subsets_of_the_full_dome(kind, count):
    d = dome_subset(kind)
    full = dome_direction_set().vectors
    assert len(d) == count
    assert triangulation_problem(d.vectors, d.triangles) is None
    nearest = np.max(d.vectors @ full.T, axis=1)
    np.testing.assert_allclose(nearest, 1.0, atol=1e-12)


def _interp(kind="full"):
    d = dome_subset(kind)
    return d, SphericalInterpolator(d.vectors, d.triangles)


def test_weights_are_exact_at_measured_directions():
    d, si = _interp()
    idx, w = si.weights(d.vectors)
    dense = np.zeros((len(d), len(d)))
    np.add.at(dense, (np.repeat(np.arange(len(d)), 3), idx.ravel()), w.ravel())
    np.testing.assert_allclose(dense, np.eye(len(d)), atol=1e-12)


def test_weights_are_a_partition_of_unity_and_reproduce_the_direction():
    d, si = _interp()
    rng = np.random.default_rng(0)
    # up to 72 degrees: between two 75-degree directions the cap boundary (a great-circle arc)
    # rises above the 75-degree circle, and points outside the cap are clamped.
    q = spherical_to_vectors(rng.uniform(0, 72, 5000), rng.uniform(0, 360, 5000))
    idx, w = si.weights(q)
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    # Inside the cap, sum w_i d_i is parallel to the query (the ray meets the triangle there).
    p = np.einsum("nk,nkj->nj", w, d.vectors[idx])
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    np.testing.assert_allclose(p, q, atol=1e-9)


def _dense_weights(si, n, q):
    idx, w = si.weights(q)
    dense = np.zeros((len(q), n))
    np.add.at(dense, (np.repeat(np.arange(len(q)), 3), idx.ravel()), w.ravel())
    return dense


@pytest.mark.parametrize("kind", ["full", "tiny"])
def test_weights_are_continuous_along_paths_crossing_triangle_edges(kind):
    """Great circles and rings sampled finely: no jump larger than the path step allows.

    The weights are Lipschitz with a constant set by the smallest triangle; a jump at an
    edge would show as a change of order 1 between neighbouring samples.
    """
    d, si = _interp(kind)
    paths = [
        spherical_to_vectors(np.linspace(0, 89, 4000), np.full(4000, 7.0)),  # meridian, through many edges
        spherical_to_vectors(np.full(4000, 40.0), np.linspace(0, 360, 4000)),  # between rings
        spherical_to_vectors(np.full(4000, 74.0), np.linspace(0, 360, 4000)),  # near the boundary
        spherical_to_vectors(np.full(4000, 80.0), np.linspace(0, 360, 4000)),  # outside: clamped
    ]
    a, b = spherical_to_vectors([20, 70], [10, 200])
    t = np.linspace(0, 1, 4000)[:, None]
    paths.append(np.sin((1 - t) * 1.4) * a + np.sin(t * 1.4) * b)  # a great-circle arc over the zenith
    for path in paths:
        dense = _dense_weights(si, len(d), path)
        step = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", path[1:], path[:-1]) /
                                            np.linalg.norm(path[1:], axis=1) / np.linalg.norm(path[:-1], axis=1), -1, 1)))
        jumps = np.abs(np.diff(dense, axis=0)).sum(axis=1)
        # smallest triangle edge is ~5 degrees on the full dome: |dw| <= ~2 * step / 5deg per sample
        assert (jumps <= 1.0 * step + 1e-9).all(), (jumps.max(), step.max())
        changes = (np.abs(np.diff(dense.argmax(axis=1))) > 0).sum()
        assert changes > 0  # the path really crosses triangles


def test_directions_below_the_lowest_ring_clamp_to_it():
    d, si = _interp()
    theta = d.angles_deg()[:, 0]
    lowest = np.flatnonzero(np.isclose(theta, 75.0))
    phi = np.linspace(0, 360, 721)
    for below in (76.0, 85.0, 90.0, 120.0):
        idx, w = si.weights(spherical_to_vectors(np.full_like(phi, below), phi))
        used = np.unique(idx[w > 1e-12])
        assert set(used) <= set(lowest)
    # at a lowest-ring direction itself, clamping gives exactly that direction
    for k in lowest[:5]:
        t, p = d.angles_deg()[k]
        idx, w = si.weights(spherical_to_vectors([85.0], [p]))
        assert idx[0][np.argmax(w[0])] == k and w[0].max() == pytest.approx(1.0, abs=1e-9)
    # continuity across the boundary: just inside equals just outside in the limit
    p = 3.7
    inside = _dense_weights(si, len(d), spherical_to_vectors([74.0], [p]))
    outside = _dense_weights(si, len(d), spherical_to_vectors([76.0], [p]))
    assert np.abs(inside - outside).sum() < 0.3
