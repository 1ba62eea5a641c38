"""Direction sets: the reference 151-direction dome and its spherical triangulation.

This module is the one definition of the dome's rings; the simulator, the package
writer and the Bonn .btf import all take their directions from here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from ..format.schema import DirectionSet, triangulation_problem

# (polar angle in degrees, number of azimuths, azimuth of the first one in degrees):
# the UBO2014 dome (Bonn), 151 directions, used for views and lights alike.
DOME_RINGS: tuple[tuple[float, int, float], ...] = (
    (0.0, 1, 0.0),
    (11.0, 6, 15.0),
    (23.5, 12, 0.0),
    (30.0, 12, 15.0),
    (37.5, 12, 0.0),
    (45.0, 18, 0.0),
    (52.5, 18, 7.5),
    (60.0, 24, 0.0),
    (67.5, 24, 7.5),
    (75.0, 24, 0.0),
)
DOME_NAME = "ubo2014-dome-151"


def spherical_to_vectors(theta_deg, phi_deg) -> np.ndarray:
    """Unit vectors (N, 3) in the tangent frame from polar angle and azimuth in degrees."""
    t = np.radians(np.asarray(theta_deg, dtype=np.float64))
    p = np.radians(np.asarray(phi_deg, dtype=np.float64))
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1).reshape(-1, 3)


def ring_angles(rings=DOME_RINGS) -> np.ndarray:
    """(N, 2) polar angle and azimuth (degrees) of every direction, ring by ring."""
    out = []
    for theta, count, offset in rings:
        for j in range(count):
            out.append((theta, (offset + j * 360.0 / count) % 360.0))
    return np.array(out, dtype=np.float64)


def triangulate(vectors: np.ndarray) -> np.ndarray:
    """Counter-clockwise spherical (Delaunay) triangulation (m, 3) of directions on a cap.

    The convex hull of the directions plus the antipode of the cap's centre is the
    spherical Delaunay triangulation closed at the bottom; dropping the faces that touch
    the added point leaves the cap, bounded by its lowest ring.
    """
    v = np.asarray(vectors, dtype=np.float64)
    if len(v) < 3:
        raise ValueError("a direction set needs at least 3 directions")
    centre = v.mean(axis=0)
    centre /= np.linalg.norm(centre)
    try:
        hull = ConvexHull(np.vstack([v, -centre]))
    except QhullError:  # all equal, or all on one great circle: no cap to triangulate
        raise ValueError("directions are degenerate (coincident, or all on one great circle)") from None
    pole = len(v)
    faces = [f for f in hull.simplices if pole not in f]
    tris = []
    for a, b, c in faces:
        if np.dot(v[a], np.cross(v[b], v[c])) < 0:
            b, c = c, b
        tris.append((a, b, c))
    tris = np.array(sorted(tuple(int(i) for i in _rotate_min_first(t)) for t in tris), dtype=np.int64)
    problem = triangulation_problem(v, tris)
    if problem:
        raise ValueError(f"directions cannot be triangulated as a cap: {problem}")
    return tris


def _rotate_min_first(t):
    k = int(np.argmin(t))
    return t[k:] + t[:k] if isinstance(t, tuple) else tuple(t[k:]) + tuple(t[:k])


def direction_set(name: str, vectors: np.ndarray) -> DirectionSet:
    vectors = np.asarray(vectors, dtype=np.float64)
    vectors = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    return DirectionSet(name, vectors, triangulate(vectors))


def dome_direction_set(rings=DOME_RINGS, name: str = DOME_NAME) -> DirectionSet:
    a = ring_angles(rings)
    return direction_set(name, spherical_to_vectors(a[:, 0], a[:, 1]))


# Subsets of the same rings (every k-th azimuth, staggered between rings) for smaller domes.
DOME_SUBSETS: dict[str, tuple[tuple[float, int, float], ...]] = {
    "full": DOME_RINGS,
    # 52 directions
    "small": ((0.0, 1, 0.0), (11.0, 6, 15.0), (23.5, 6, 0.0), (37.5, 6, 30.0), (45.0, 9, 0.0),
              (60.0, 12, 15.0), (75.0, 12, 0.0)),
    # 25 directions
    "tiny": ((0.0, 1, 0.0), (23.5, 6, 30.0), (45.0, 6, 0.0), (60.0, 6, 30.0), (75.0, 6, 0.0)),
    # 13 directions: the least that still spans the dome's polar range, for quick end-to-end checks
    "micro": ((0.0, 1, 0.0), (37.5, 6, 30.0), (75.0, 6, 0.0)),
}


def dome_subset(kind: str) -> DirectionSet:
    """The 'full' 151-direction dome or its 'small' / 'tiny' subsets (same rings, fewer azimuths)."""
    if kind not in DOME_SUBSETS:
        raise ValueError(f"unknown dome {kind!r}; choose one of {', '.join(DOME_SUBSETS)}")
    return dome_direction_set(DOME_SUBSETS[kind], DOME_NAME if kind == "full" else f"ubo2014-dome-{kind}")
