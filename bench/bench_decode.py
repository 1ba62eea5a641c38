"""Reference decoder throughput, against the literal definition as the baseline.

The baseline evaluates each query as the weighted sum of its 4 spatial x 9 angular
reconstructed samples (mean + sum_k U S V per sample); the decoder interpolates the factors
first and takes one dot product per query. Both run here, on the same package and queries,
and must agree; the figure is their speed ratio.

    python bench/bench_decode.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.simulation.synth import random_content  # noqa: E402
from tvbtf.package.decode import Decoder  # noqa: E402
from tvbtf.format.interp import bilinear_taps, temporal_weights  # noqa: E402
from tvbtf.package.io import open_package, write_package  # noqa: E402


def baseline(dec: Decoder, uv, views, lights, ages) -> np.ndarray:
    m = dec.manifest
    sp_idx, sp_w = bilinear_taps(uv, m.width, m.height)
    ang_idx, ang_w = dec.angular_taps(views, lights)
    i0, i1, t = temporal_weights(m.ages, ages)
    out = np.zeros((len(uv), 3))
    for n in range(len(uv)):
        for step, wt in ((i0[n], 1 - t[n]), (i1[n], t[n])):
            if wt == 0:
                continue
            for c in range(3):
                f = dec.package.factors(int(step), c)
                S = f.spatial.reshape(-1, f.components)[sp_idx[n]] * f.singular_values  # (4, c)
                A = f.angular.reshape(-1, f.components)[ang_idx[n]]  # (9, c)
                samples = f.mean.reshape(-1)[ang_idx[n]][None, :] + S @ A.T  # (4, 9)
                out[n, c] += wt * (sp_w[n][:, None] * ang_w[n][None, :] * samples).sum()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small run, under a minute")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    dome, res, comps, n_base, n_fast = ("tiny", 32, 8, 300, 20000) if args.quick else ("full", 64, 16, 1000, 200000)
    with tempfile.TemporaryDirectory() as tmp:
        pkg_path = write_package(Path(tmp) / "b.tvbtf", random_content(res, res, dome, components=comps))
        with open_package(pkg_path) as pkg:
            dec = Decoder(pkg)
            rng = np.random.default_rng(0)
            n = n_fast
            uv = rng.random((n, 2))
            views = rng.standard_normal((n, 3)) * [1, 1, 0.3] + [0, 0, 1]
            lights = rng.standard_normal((n, 3)) * [1, 1, 0.3] + [0, 0, 1]
            ages = rng.uniform(-5, 45, n)
            dec.decode(uv[:10], views[:10], lights[:10], ages[:10])  # load factors before timing
            t0 = time.perf_counter()
            fast = dec.decode(uv, views, lights, ages)
            t_fast = (time.perf_counter() - t0) / n
            t0 = time.perf_counter()
            slow = baseline(dec, uv[:n_base], views[:n_base], lights[:n_base], ages[:n_base])
            t_base = (time.perf_counter() - t0) / n_base
            err = float(np.abs(fast[:n_base] - slow).max() / np.abs(slow).max())
            t0 = time.perf_counter()
            dec.decode_image(views[0], lights[0], 20.0)
            t_image = time.perf_counter() - t0
    result = {
        "bench": "decode", "quick": args.quick, "dome": dome, "resolution": res, "components": comps,
        "decoder_queries_per_s": 1 / t_fast, "baseline_queries_per_s": 1 / t_base,
        "speedup_vs_baseline": t_base / t_fast, "max_rel_diff_vs_baseline": err,
        "decode_image_s": t_image,
    }
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        for k, v in result.items():
            print(f"{k:28s} {v:.4g}" if isinstance(v, float) else f"{k:28s} {v}")
    if err > 1e-5:
        sys.exit(f"decoder and baseline disagree: {err}")


if __name__ == "__main__":
    main()
