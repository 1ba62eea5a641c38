"""Issue 19's fit-time figure: the Principled fit (tvbtf.shading.layer.fit_layer, what `tvbtf fit`
and `tvbtf synth --analytic` run per step) against the exact PCA of the same matrices
(tvbtf.compression.compress.factorize_dense of its three channels, what `tvbtf synth` runs),
timed in the same process, one after the other, on one thread each (the fit's own setting; the
PCA is given the same so the ratio compares work, not cores).

Cases: a material model's BTF at one aged step on the full 151-direction dome (the fit sees its
2,000 columns, the PCA all 22,801) and on the 25-camera tiny dome (the demo's: all 625 columns
each). Seeds are validation seeds (nothing of the fit was chosen on them).

    python bench/bench_fit.py [--quick] [--json]

--quick: rust, 4 x 4 texels, both domes (under a minute). Full: rust and car paint, 8 x 8
texels on the full dome and 32 x 32 on the tiny one.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402


def case(material: str, seed: int, resolution: int, dome: str, components: int) -> dict:
    from tvbtf.common.directions import dome_subset
    from tvbtf.compression.compress import factorize_dense
    from tvbtf.shading.layer import fit_layer
    from tvbtf.simulation.materials import make_material, material_ages
    from tvbtf.simulation.synth import material_btf

    ages = material_ages(material, None)
    model = make_material(material, resolution, seed=seed, ages=ages)
    d = dome_subset(dome)
    age = ages[len(ages) // 2]
    btf = material_btf(model, age, d, d)
    _, h, w, nv, nl = btf.shape
    values = btf.reshape(3, h * w, nv * nl).transpose(1, 2, 0)
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        for channel in btf:
            factorize_dense(channel, components)
        pca = time.perf_counter() - t0
        t0 = time.perf_counter()
        _, report = fit_layer(values, d.vectors, d.vectors)
        fit = time.perf_counter() - t0
    return {"material": material, "seed": seed, "texels": h * w, "dome": dome, "columns": nv * nl, "age": float(age),
            "fit_columns": report["fit_columns"], "pca_components": components, "pca_s": pca, "fit_s": fit,
            "fit_over_pca": fit / pca, "fit_s_per_texel": fit / (h * w),
            "fit_rel_rmse_median": report["fit_rel_rmse_median"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        plan = [("rust", 6, 4, "full"), ("rust", 6, 4, "tiny")]
    else:
        plan = [(m, 6, 8, "full") for m in ("rust", "carpaint")] + [(m, 6, 32, "tiny") for m in ("rust", "carpaint")]
    rows = []
    for material, seed, resolution, dome in plan:
        rows.append(case(material, seed, resolution, dome, 32))
        if not args.json:
            r = rows[-1]
            print(f"{material:8s} {dome:4s} {r['texels']:5d} texels x {r['columns']:5d} columns: PCA {r['pca_s']:.2f} s, "
                  f"fit {r['fit_s']:.1f} s ({r['fit_s_per_texel']:.3f} s per texel) = {r['fit_over_pca']:.0f} x the PCA",
                  flush=True)
    if args.json:
        print(json.dumps({"cases": rows, "quick": args.quick}, indent=1))


if __name__ == "__main__":
    main()
