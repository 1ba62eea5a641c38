"""The model behind warp.scratch_width: how a scratch ramp's width trades the order's errors
against the pace's, on scratch texels alone (docs/compression.md, "The scratches' pace").

Texels are ranked r in [0, 1) by the estimator and turned at their true rank (a Gaussian
copula of the estimated one with Spearman correlation RHO); by the held-out step at tau = 1/2
the share p of them has turned. Each texel's weight is ramp_weight(1/2, onset r, width W).
Printed: warped's squared error against linear's (1/4 of the difference squared) in dB, at
p = 0.5, 0.3 and 0.2, and its worst over p in [0.15, 0.85] and [0, 1].

    python tools/scratch_pace_model.py [--rho 0.85] [--widths 0.3,0.43,0.69,1]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.stats import norm, rankdata

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.format.interp import ramp_weight  # noqa: E402

TEXELS = 20000


def losses(width: float, rho: float, seed: int = 0) -> np.ndarray:
    """Warped against linear in dB at p = 0, 0.05, ..., 1."""
    rank = (np.arange(TEXELS) + 0.5) / TEXELS
    pearson = 2 * np.sin(np.pi * rho / 6) if rho < 1 else 1.0  # of the copula, for Spearman rho
    latent = pearson * norm.ppf(rank) + np.sqrt(max(0.0, 1 - pearson**2)) * np.random.default_rng(seed).standard_normal(TEXELS)
    true_rank = (rankdata(latent) - 0.5) / TEXELS
    w = ramp_weight(0.5, rank, np.full(TEXELS, width), np.ones(TEXELS))
    return np.array([10 * np.log10(np.mean((w - (true_rank < p)) ** 2) / 0.25) for p in np.linspace(0, 1, 21)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rho", type=float, default=0.85, help="the order's rank correlation with the true one")
    ap.add_argument("--widths", default="0.3,0.43,0.69,1")
    args = ap.parse_args()
    for width in map(float, args.widths.split(",")):
        d = losses(width, args.rho)
        print(f"rho {args.rho} width {width:.2f}: p = 0.5 {d[10]:+.2f} dB, 0.3 {d[6]:+.2f}, 0.2 {d[4]:+.2f}; "
              f"worst over [0.15, 0.85] {d[3:18].max():+.2f}, over [0, 1] {d.max():+.2f}")


if __name__ == "__main__":
    main()
