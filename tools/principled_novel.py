"""Issue 19's question on one material: at (view, light) pairs the dome did not measure, how
close do (a) the measured BTF alone, barycentrically interpolated as the decoder does,
(b) a per-texel Principled BSDF fitted to the measured pairs, and (c) that BSDF plus the
measured residual (data - fit at the dome's pairs, interpolated the same way) come to the
material model's own reflectance?

Lossless: the BTF is the model's exact values on the full 151-direction dome (no PCA), so
what is measured is interpolation against the analytic layer, not compression.

    python tools/principled_novel.py --material rust --seed 5 --resolution 8 --columns 1500 \
        --step 1 [--texels K] [--novel 200] [--json]

--texels K: a random K of the resolution^2 texels (the fit's cost is per texel).

The fit sees --columns random (view, light) pairs of the dome (the fit's cost grows with them);
the residual is taken at every dome pair. Novel pairs: uniform over the cap theta <= 75 deg.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.common.directions import dome_subset, spherical_to_vectors  # noqa: E402
from tvbtf.format.interp import SphericalInterpolator  # noqa: E402
from tvbtf.shading.fit import EPS_SHARE, fit_principled  # noqa: E402
from tvbtf.shading.layer import fit_columns  # noqa: E402
from tvbtf.shading.principled import Principled, evaluate  # noqa: E402
from tvbtf.simulation.materials import LOBE_SHAPES, make_material, material_ages, reflectance  # noqa: E402
from tvbtf.simulation.synth import material_btf  # noqa: E402

MAX_THETA = 75.0


def _cap(rng, m):
    theta = np.degrees(np.arccos(rng.uniform(np.cos(np.radians(MAX_THETA)), 1.0, m)))
    return spherical_to_vectors(theta, rng.uniform(0.0, 360.0, m))


def _rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def measure(model, age: float, resolution: int, seed: int, columns: int = 1500, texels: int = 0,
            novel: int = 200, iterations: int = 40, peak_deg: float = 6.0, package_columns: bool = False) -> dict:
    """The report for one material model at one age (what main prints); `model` is any object
    with the Material interface (tools/carpaint_budget.py passes altered car paints).
    package_columns: the fit sees the columns a package's fit sees (tvbtf.shading.layer.fit_columns:
    half of them nearest the mirror direction), not `columns` drawn at random."""
    dome = dome_subset("full")
    d = dome.vectors
    btf = material_btf(model, age, dome, dome)  # (3, H, W, V, L)
    n = resolution ** 2
    data = btf.reshape(3, n, len(d), len(d))
    rng = np.random.default_rng(seed + 1000)
    chosen = np.sort(rng.choice(n, texels, replace=False)) if 0 < texels < n else np.arange(n)
    data, n = data[:, chosen], len(chosen)
    cols = rng.choice(len(d) ** 2, columns, replace=False)  # drawn either way: the novel pairs stay the same
    if package_columns:
        cols = fit_columns(d, d, columns)
    vi, li = cols // len(d), cols % len(d)
    t0 = time.perf_counter()
    fit = fit_principled(data[:, :, vi, li].transpose(1, 2, 0), d[vi], d[li], iterations=iterations)
    fit_s = time.perf_counter() - t0
    p = Principled(**{k: x[None] for k, x in fit.params.items()})

    # the residual's share of the data's energy over every dome pair
    fitted = np.empty_like(data)
    for v in range(len(d)):
        fitted[:, :, v, :] = (np.pi * evaluate(p, d[v], d[:, None, :])).transpose(2, 1, 0)
    residual_share = float(np.sum((data - fitted) ** 2) / np.sum(data.astype(np.float64) ** 2))

    nv, nl = _cap(rng, novel), _cap(rng, novel)
    state = model.state(age)
    truth = np.stack([reflectance(state, nv[k], nl[k:k + 1])[0].reshape(-1, 3)[chosen] for k in range(novel)])
    interp = SphericalInterpolator(dome.vectors, dome.triangles)
    v_idx, v_w = interp.weights(nv)
    l_idx, l_w = interp.weights(nl)
    btf_only = np.zeros((novel, n, 3))
    fitted_taps = np.zeros((novel, n, 3))
    for a in range(3):
        for c in range(3):
            w = (v_w[:, a] * l_w[:, c])[:, None, None]
            btf_only += w * data[:, :, v_idx[:, a], l_idx[:, c]].transpose(2, 1, 0)
            fitted_taps += w * fitted[:, :, v_idx[:, a], l_idx[:, c]].transpose(2, 1, 0)
    analytic = np.pi * evaluate(p, nv[:, None, :], nl[:, None, :])
    combined = analytic + (btf_only - fitted_taps)
    # the residual where the dome's spacing resolves the fitted layer: damped by how far the
    # layer's own interpolation over the same taps is from its value (the residual's
    # interpolation is no better than that), relative to the value plus the fit's floor
    miss = np.abs(fitted_taps - analytic)
    floor = EPS_SHARE * np.mean(data, axis=(2, 3)).T[None]  # (1, texels, 3)
    damped = analytic + (btf_only - fitted_taps) / (1.0 + miss / (np.abs(analytic) + floor))
    # where the analytic layer's error lies: pairs whose half vector is within peak_deg of the
    # normal (the coat's and the flakes' highlights) against the rest
    half = nv + nl
    near_peak = half[:, 2] / np.linalg.norm(half, axis=-1) > np.cos(np.radians(peak_deg))
    sq_err = np.sum((analytic - truth) ** 2, axis=(1, 2))
    report = {"age": age, "resolution": resolution, "texels": n, "fit_columns": columns,
              "novel_pairs": novel, "fit_s": fit_s, "fit_rel_rmse_median": float(np.median(fit.rel_rmse)),
              "residual_energy_share": residual_share,
              "analytic_error_near_peak": {"half_angle_deg": peak_deg, "pairs": int(near_peak.sum()),
                                           "share_of_squared_error": float(sq_err[near_peak].sum() / sq_err.sum())}}
    for name, x in (("btf_only", btf_only), ("analytic", analytic), ("analytic_plus_residual", combined),
                    ("analytic_plus_damped_residual", damped)):
        report[name] = {"rel_rmse": _rel(x, truth), "far_rel_rmse": _rel(x.mean(1), truth.mean(1))}
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--material", default="rust")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--resolution", type=int, default=8)
    ap.add_argument("--columns", type=int, default=1500)
    ap.add_argument("--step", type=int, default=1, help="of the material's three default steps")
    ap.add_argument("--texels", type=int, default=0, help="a random subset of this many texels (0: all)")
    ap.add_argument("--novel", type=int, default=200)
    ap.add_argument("--iterations", type=int, default=40)
    ap.add_argument("--lobes", default=None, choices=LOBE_SHAPES, help="of rust and car paint (default: beckmann, "
                                                                       "the simulator's; the docs' first tables are ggx)")
    ap.add_argument("--package-columns", action="store_true", help="fit on the columns a package's fit sees")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    ages = material_ages(args.material, 3)
    age = ages[args.step]
    model = make_material(args.material, args.resolution, seed=args.seed, ages=ages, lobes=args.lobes)
    report = {"material": args.material, "seed": args.seed, **measure(
        model, age, args.resolution, args.seed, args.columns, args.texels, args.novel, args.iterations,
        package_columns=args.package_columns)}
    n, fit_s, residual_share = report["texels"], report["fit_s"], report["residual_energy_share"]
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"{args.material} seed {args.seed} at {age:g}, {n} texels of {args.resolution}^2, fit on {args.columns} pairs in {fit_s:.0f} s; "
              f"residual {100 * residual_share:.2f} % of the energy")
        for name in ("btf_only", "analytic", "analytic_plus_residual", "analytic_plus_damped_residual"):
            print(f"  {name:24s} rel_rmse {100 * report[name]['rel_rmse']:6.2f} %   "
                  f"far_rel_rmse {100 * report[name]['far_rel_rmse']:6.2f} %")


if __name__ == "__main__":
    main()
