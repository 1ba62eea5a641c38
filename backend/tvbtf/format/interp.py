"""Interpolation weights that define how a package is evaluated between its samples.

Spatial: bilinear in texel space, wrapping at the borders (the material tiles).
Angular: barycentric over the spherical triangulation of a direction set; a direction
outside the measured cap is first moved to the nearest point of the cap's boundary.
Temporal: linear between the neighbouring steps, clamped outside the measured ages.

Pure numpy, shared verbatim with the Blender extension, which bakes the same weights
into its lookup tables; the reference decoder (tvbtf.package.decode) combines them.
"""

from __future__ import annotations

import numpy as np

# Queries are processed in chunks so that (queries x triangles x 3) stays small.
_CHUNK = 4096
_INSIDE_TOLERANCE = 1e-12


def texel_centres_uv(width: int, height: int) -> np.ndarray:
    """(height, width, 2) uv of every texel centre; texel row 0 is the top of the image (v near 1)."""
    u = (np.arange(width) + 0.5) / width
    v = 1.0 - (np.arange(height) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def bilinear_taps(uv: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel indices (N, 4) into a row-major (height, width) grid and weights (N, 4).

    uv (N, 2): u to the right, v up; row 0 of the grid is the top (v = 1). Wraps at borders.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    x = uv[:, 0] * width - 0.5
    y = (1.0 - uv[:, 1]) * height - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    x0 = x0.astype(np.int64) % width
    y0 = y0.astype(np.int64) % height
    x1 = (x0 + 1) % width
    y1 = (y0 + 1) % height
    idx = np.stack([y0 * width + x0, y0 * width + x1, y1 * width + x0, y1 * width + x1], axis=1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    return idx, w


def temporal_weights(ages: np.ndarray, age) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For query ages (N,), the two neighbouring steps i0, i1 (N,) and the weight t of i1.

    Exact at measured ages (t is 0 or 1 there) and clamped outside [ages[0], ages[-1]].
    """
    ages = np.asarray(ages, dtype=np.float64)
    a = np.clip(np.atleast_1d(np.asarray(age, dtype=np.float64)), ages[0], ages[-1])
    if len(ages) == 1:
        zero = np.zeros(a.shape, dtype=np.int64)
        return zero, zero, np.zeros(a.shape)
    i1 = np.clip(np.searchsorted(ages, a, side="right"), 1, len(ages) - 1)
    i0 = i1 - 1
    t = (a - ages[i0]) / (ages[i1] - ages[i0])
    return i0, i1, np.clip(t, 0.0, 1.0)


def ramp_weight(tau, onset, width, changed, sharpness: float = 1.0):
    """Weight of the later step at interval fraction tau for (possibly interpolated) time-warp
    maps (onset, width, changed); sharpness narrows the ramps of changing texels. The definition
    packages store (docs/format.md); the decoder, atlas_decode and both shaders compute it."""
    width = width / (1.0 + changed * (sharpness - 1.0))
    lo = np.maximum(0.0, onset - width / 2)
    hi = np.minimum(1.0, onset + width / 2)
    return np.clip((tau - lo) / np.maximum(hi - lo, 1e-9), 0.0, 1.0)


def normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors (N, 3); a zero vector becomes the normal (0, 0, 1)."""
    v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    n = np.linalg.norm(v, axis=1, keepdims=True)
    out = np.where(n > 1e-300, v / np.where(n > 1e-300, n, 1.0), 0.0)
    out[n[:, 0] <= 1e-300] = (0.0, 0.0, 1.0)
    return out


class SphericalInterpolator:
    """Barycentric weights over a spherical triangulation (a cap such as the dome's hemisphere).

    For a direction d inside triangle (A, B, C) the weights are the planar barycentric
    coordinates of the point where the ray d meets the triangle's plane, so they are exact
    at the vertices and agree on shared edges (continuous). A direction outside the cap
    takes the weights of the nearest point on the cap's boundary (great-circle arcs between
    consecutive lowest-ring directions), which is continuous too.
    """

    def __init__(self, vectors: np.ndarray, triangles: np.ndarray):
        self.vectors = np.asarray(vectors, dtype=np.float64)
        self.triangles = np.asarray(triangles, dtype=np.int64)
        corners = self.vectors[self.triangles]  # (m, 3 corners, 3 xyz)
        # Solve [A B C] w = d for every triangle at once: w = inv(M) d with M's columns A, B, C.
        self._inverse = np.linalg.inv(corners.transpose(0, 2, 1))
        directed = {(int(a), int(b)) for t in self.triangles for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
        self.boundary = np.array(sorted(e for e in directed if (e[1], e[0]) not in directed), dtype=np.int64)
        a = self.vectors[self.boundary[:, 0]]
        b = self.vectors[self.boundary[:, 1]]
        normal = np.cross(a, b)
        self._edge_normal = normal / np.linalg.norm(normal, axis=1, keepdims=True)
        # Least-squares coordinates of a point of the edge's plane in the basis (A, B).
        basis = np.stack([a, b], axis=2)  # (e, 3, 2)
        self._edge_pinv = np.linalg.pinv(basis)  # (e, 2, 3)

    def weights(self, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vertex indices (N, 3) and weights (N, 3) summing to 1 for unit directions (N, 3)."""
        d = normalize(directions)
        idx = np.empty((len(d), 3), dtype=np.int64)
        w = np.empty((len(d), 3), dtype=np.float64)
        for s in range(0, len(d), _CHUNK):
            idx[s:s + _CHUNK], w[s:s + _CHUNK] = self._weights_chunk(d[s:s + _CHUNK])
        return idx, w

    def _weights_chunk(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        bary = np.einsum("tij,nj->nti", self._inverse, d)  # (n, m, 3)
        score = bary.min(axis=2)
        best = np.argmax(score, axis=1)
        rows = np.arange(len(d))
        w = np.clip(bary[rows, best], 0.0, None)
        total = w.sum(axis=1, keepdims=True)
        inside = (score[rows, best] >= -_INSIDE_TOLERANCE) & (total[:, 0] > 0)
        w = w / np.where(total > 0, total, 1.0)
        idx = self.triangles[best]
        out = np.flatnonzero(~inside)
        if out.size:
            idx[out], w[out] = self._boundary_weights(d[out])
        return idx, w

    def _boundary_weights(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weights of the nearest boundary point for directions outside the cap."""
        n = self._edge_normal  # (e, 3)
        p = d[:, None, :] - np.einsum("ne,ej->nej", d @ n.T, n)  # projection on each edge's plane
        ab = np.einsum("eij,nej->nei", self._edge_pinv, p)  # (n, e, 2)
        on_arc = (ab >= 0).all(axis=2) & (ab.sum(axis=2) > 0)
        p_len = np.linalg.norm(p, axis=2)
        # Cosine of the angle to the closest point of each arc: the projection if it lies on
        # the arc, else the nearer endpoint.
        cos_a = d @ self.vectors[self.boundary[:, 0]].T
        cos_b = d @ self.vectors[self.boundary[:, 1]].T
        cos_end = np.maximum(cos_a, cos_b)
        cos_arc = np.where(on_arc, p_len, -np.inf)
        cos_best = np.maximum(cos_arc, cos_end)
        edge = np.argmax(cos_best, axis=1)
        rows = np.arange(len(d))
        a_idx = self.boundary[edge, 0]
        b_idx = self.boundary[edge, 1]
        use_arc = cos_arc[rows, edge] >= cos_end[rows, edge]
        wab = np.clip(ab[rows, edge], 0.0, None)
        wab = wab / np.maximum(wab.sum(axis=1, keepdims=True), 1e-300)
        endpoint_a = cos_a[rows, edge] >= cos_b[rows, edge]
        wa = np.where(use_arc, wab[:, 0], endpoint_a.astype(np.float64))
        idx = np.stack([a_idx, b_idx, a_idx], axis=1)
        w = np.stack([wa, 1.0 - wa, np.zeros_like(wa)], axis=1)
        return idx, w
