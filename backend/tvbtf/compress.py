"""PCA compression of BTF matrices into package factors.

`factorize_dense` is the exact (Eckart-Young optimal) mean-centred PCA of a matrix that
fits in memory; the out-of-core methods of the compression stage build on the same
conventions: rows are texels (row-major, row 0 at the top), columns (view * L + light),
the mean is taken over texels per column, and signs are fixed so results are repeatable.
"""

from __future__ import annotations

import numpy as np
import torch

from .package import ChannelFactors


def fix_signs(spatial: np.ndarray, angular: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip each component so its largest-magnitude spatial entry is positive (deterministic output)."""
    flip = np.sign(spatial[np.argmax(np.abs(spatial), axis=0), np.arange(spatial.shape[1])])
    flip[flip == 0] = 1
    return spatial * flip, angular * flip


def factorize_dense(btf: np.ndarray, components: int) -> ChannelFactors:
    """Exact rank-`components` mean-centred PCA of one step and channel.

    btf (H, W, V, L) float, reflectance factor. Computed through the eigendecomposition of
    the smaller Gram matrix in float64, so it is optimal to rounding.
    """
    h, w, v, l = btf.shape
    m = torch.from_numpy(np.ascontiguousarray(btf, dtype=np.float64).reshape(h * w, v * l))
    mean = m.mean(dim=0)
    centred = m - mean
    c = min(components, min(centred.shape))
    if centred.shape[0] <= centred.shape[1]:
        gram = centred @ centred.T
        evals, evecs = torch.linalg.eigh(gram)
        order = torch.argsort(evals, descending=True)[:c]
        sigma = torch.sqrt(torch.clamp(evals[order], min=0))
        spatial = evecs[:, order]
        angular = (centred.T @ spatial) / torch.where(sigma > 0, sigma, 1.0)
    else:
        gram = centred.T @ centred
        evals, evecs = torch.linalg.eigh(gram)
        order = torch.argsort(evals, descending=True)[:c]
        sigma = torch.sqrt(torch.clamp(evals[order], min=0))
        angular = evecs[:, order]
        spatial = (centred @ angular) / torch.where(sigma > 0, sigma, 1.0)
    spatial, angular = fix_signs(spatial.numpy(), angular.numpy())
    return ChannelFactors(
        mean=mean.numpy().reshape(v, l).astype(np.float32),
        singular_values=sigma.numpy(),
        spatial=spatial.reshape(h, w, c).astype(np.float32),
        angular=angular.reshape(v, l, c).astype(np.float32),
    )
