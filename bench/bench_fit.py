"""Issue 19's fit-time figure: the Principled fit (tvbtf.shading.layer.fit_layer, what `tvbtf fit`
and `tvbtf synth --analytic` run per step) against the PCA of the same matrices, timed in the
same process, one after the other, on one thread each (the fit's own setting; the PCA is given
the same so the ratio compares work, not cores). Two PCAs:

- `pca_dense`: tvbtf.compression.compress.factorize_dense of the three channels, what
  `tvbtf synth` runs;
- `pca_stage`: tvbtf.compression.pca.run_pca of each channel's centred matrix by row blocks,
  with the method `tvbtf compress` picks for that shape (tvbtf.compression.pca.choose_method:
  subspace iteration for every case here, the tiny dome's 625 columns included).

Cases: a material model's BTF at one aged step on the full 151-direction dome (the fit sees its
2,000 columns, the PCAs all 22,801) and on the 25-camera tiny dome (the demo's: all 625 columns
each). Seeds are validation seeds (nothing of the fit was chosen on them). Each case also times the
fit with a normal map (`--normal-map`: the same fit, then 20 iterations with the Normal free),
reported against the fit without. The fit's Cycles
lookup tables are built once per process before anything is timed (about 0.7 s, then cached).

    python bench/bench_fit.py [--quick] [--json]

--quick: rust, 4 x 4 texels on both domes and 16 x 16 on the full one (under a minute). Full:
rust and car paint, 8 x 8 and 32 x 32 texels on the full dome and 32 x 32 on the tiny one.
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
    from tvbtf.compression.pca import RowBlocks, run_pca
    from tvbtf.shading.layer import fit_layer
    from tvbtf.shading.principled_torch import tables
    from tvbtf.simulation.materials import make_material, material_ages
    from tvbtf.simulation.synth import material_btf

    ages = material_ages(material, None)
    model = make_material(material, resolution, seed=seed, ages=ages)
    d = dome_subset(dome)
    age = ages[len(ages) // 2]
    btf = material_btf(model, age, d, d)
    _, h, w, nv, nl = btf.shape
    values = btf.reshape(3, h * w, nv * nl).transpose(1, 2, 0)
    tables(torch.device("cpu"), torch.float64)
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        t0 = time.perf_counter()
        for channel in btf:
            factorize_dense(channel, components)
        dense = time.perf_counter() - t0
        matrices = [np.ascontiguousarray(channel.reshape(h * w, nv * nl), np.float32) for channel in btf]
        t0 = time.perf_counter()
        for m in matrices:
            method = run_pca(RowBlocks(m, m.mean(0, dtype=np.float64)), components).method
        stage = time.perf_counter() - t0
        t0 = time.perf_counter()
        _, report = fit_layer(values, d.vectors, d.vectors)
        fit = time.perf_counter() - t0
        t0 = time.perf_counter()
        _, mapped = fit_layer(values, d.vectors, d.vectors, normal_map=True)
        fit_normal = time.perf_counter() - t0
    return {"material": material, "seed": seed, "texels": h * w, "dome": dome, "columns": nv * nl, "age": float(age),
            "fit_columns": report["fit_columns"], "pca_components": components, "pca_dense_s": dense,
            "pca_stage_s": stage, "pca_stage_method": method, "fit_s": fit,
            "fit_over_pca_dense": fit / dense, "fit_over_pca_stage": fit / stage, "fit_ms_per_texel": 1e3 * fit / (h * w),
            "fit_rel_rmse_median": report["fit_rel_rmse_median"], "fit_normal_map_s": fit_normal,
            "fit_normal_map_over_fit": fit_normal / fit, "fit_normal_map_rel_rmse_median": mapped["fit_rel_rmse_median"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.quick:
        plan = [("rust", 6, 4, "full"), ("rust", 6, 4, "tiny"), ("rust", 6, 16, "full")]
    else:
        plan = [(m, 6, r, "full") for m in ("rust", "carpaint") for r in (8, 32)] + \
            [(m, 6, 32, "tiny") for m in ("rust", "carpaint")]
    rows = []
    for material, seed, resolution, dome in plan:
        rows.append(case(material, seed, resolution, dome, 32))
        if not args.json:
            r = rows[-1]
            print(f"{material:8s} {dome:4s} {r['texels']:5d} texels x {r['columns']:5d} columns: fit {r['fit_s']:.1f} s "
                  f"({r['fit_ms_per_texel']:.0f} ms per texel) = {r['fit_over_pca_dense']:.0f} x the dense PCA "
                  f"({r['pca_dense_s']:.2f} s), {r['fit_over_pca_stage']:.0f} x the stage's "
                  f"({r['pca_stage_method']}, {r['pca_stage_s']:.2f} s); with a normal map "
                  f"{r['fit_normal_map_s']:.1f} s ({r['fit_normal_map_over_fit']:.2f} x the fit)", flush=True)
    if args.json:
        print(json.dumps({"cases": rows, "quick": args.quick}, indent=1))


if __name__ == "__main__":
    main()
