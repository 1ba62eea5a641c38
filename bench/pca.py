"""PCA methods on a BTF-like matrix: error / Eckart-Young optimum, passes, time / svd_lowrank.

The matrix (as in shared/facts/pca.md): a column mean + a power-law spectrum sigma_k ~ 1/k of
rank 600 + 0.5 % noise energy: slowly decaying, the hard case. Every method runs in this
process on the same matrix; the optimum is the exact truncated SVD; the time baseline is
torch.svd_lowrank(niter=2). Also measured: assembly throughput against the disk's
sequential write bandwidth, both in this run.

    python bench/pca.py [--quick] [--json] [--device cuda]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.compression.pca import RowBlocks, pca_svd_lowrank, relative_error, run_pca, set_threads  # noqa: E402


def btf_like(rows: int, cols: int, rank: int = 600, noise: float = 0.005, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rank = min(rank, cols, rows)
    U = np.linalg.qr(rng.standard_normal((rows, rank)).astype(np.float32))[0]
    V = np.linalg.qr(rng.standard_normal((cols, rank)).astype(np.float32))[0]
    s = (1.0 / np.arange(1, rank + 1)).astype(np.float32)
    M = (U * s) @ V.T
    signal = float(np.linalg.norm(M))
    M += rng.standard_normal(M.shape, dtype=np.float32) * (signal * np.sqrt(noise) / np.sqrt(M.size))
    M += rng.uniform(0.2, 1.0, cols).astype(np.float32) * 0.01
    return M


def pca_figures(rows: int, cols: int, cs, device: str) -> dict:
    M = btf_like(rows, cols)
    mean = M.mean(axis=0)
    C = torch.as_tensor(M - mean, dtype=torch.float64)
    sv = torch.linalg.svdvals(C).numpy()
    energy = float(np.sum(sv ** 2))
    out = {}
    for c in cs:
        optimum = np.sqrt(max(energy - np.sum(sv[:c] ** 2), 0) / energy)
        t0 = time.perf_counter()
        base = pca_svd_lowrank(M, mean, c, niter=2, device=device)
        t_base = time.perf_counter() - t0
        row = {"optimum_rel_error": optimum, "svd_lowrank_niter2": {
            "error_ratio": relative_error(energy, base.S) / optimum, "passes": base.passes, "seconds": t_base}}
        for method, passes in (("auto", 3), ("gram", 2), ("subspace", 3), ("empca", 4), ("empca", 11)):
            src = RowBlocks(M, mean, 8192, device)
            t0 = time.perf_counter()
            r = run_pca(src, c, method, passes)
            seconds = time.perf_counter() - t0
            key = method if method != "empca" else f"empca_{passes - 1}_iterations"
            row[key] = {"method": r.method, "error_ratio": relative_error(energy, r.S) / optimum, "passes": r.passes,
                        "seconds": seconds, "time_ratio_vs_svd_lowrank": seconds / t_base}
        out[str(c)] = row
    return {"rows": rows, "cols": cols, "by_components": out}


def assembly_vs_disk(quick: bool) -> dict:
    """Assemble synthetic rectified images and compare with a plain sequential write of as many bytes."""
    from tvbtf.compression.assemble import assemble
    from tvbtf.common.images import write_rgba
    from tvbtf.acquisition.rectify import RECTIFIED_NAME, image_name

    r, n = (64, 24) if quick else (128, 48)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rect = tmp / "rect"
        for v in range(n):
            for l in range(n):
                p = rect / image_name(0, v, l)
                p.parent.mkdir(parents=True, exist_ok=True)
                write_rgba(p, rng.random((r, r, 4), dtype=np.float32))
        dirs = np.tile([[0.0, 0.0, 1.0]], (n, 1)).tolist()
        (rect / RECTIFIED_NAME).write_text(json.dumps({
            "format": "tvbtf-rectified", "format_version": 1, "resolution": [r, r], "size_mm": [50, 50],
            "views": dirs, "lights": dirs, "views_deg": [[0, 0]] * n, "lights_deg": [[0, 0]] * n,
            "time": {"unit": "min", "steps": [{"age": 0, "label": ""}]},
            "shots": {"total": n * n, "done": n * n, "skipped": 0}, "skipped": [], "registration": []}))
        matrix_bytes = r * r * 3 * 4 * n * n
        os.sync()
        t0 = time.perf_counter()
        assemble(rect, tmp / "m", memory_budget=256 << 20)
        os.sync()
        t_assemble = time.perf_counter() - t0
        buf = np.zeros(8 << 20, np.uint8)
        t0 = time.perf_counter()
        with open(tmp / "seq.bin", "wb") as f:
            for _ in range(max(1, matrix_bytes // buf.nbytes)):
                f.write(buf.data)
            f.flush()
            os.fsync(f.fileno())
        t_write = time.perf_counter() - t0
        written = max(1, matrix_bytes // buf.nbytes) * buf.nbytes
    return {"images": n * n, "texels": r * r, "matrix_mb": matrix_bytes / 1e6,
            "assembly_mb_per_s": matrix_bytes / t_assemble / 1e6, "sequential_write_mb_per_s": written / t_write / 1e6,
            "assembly_over_disk_write": (matrix_bytes / t_assemble) / (written / t_write)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="16384 x 1024, c = 8, 32, 100 (under a minute)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    set_threads()
    rows, cols = (16384, 1024) if args.quick else (65536, 2048)
    report = {"bench": "pca", "quick": args.quick, "device": args.device,
              "pca": pca_figures(rows, cols, (8, 32, 100), args.device), "assembly": assembly_vs_disk(args.quick)}
    by_c = report["pca"]["by_components"]
    report["error_ratio"] = {c: v["auto"]["error_ratio"] for c, v in by_c.items()}
    report["passes"] = {c: v["auto"]["passes"] for c, v in by_c.items()}
    report["time_ratio_vs_svd_lowrank"] = {c: v["auto"]["time_ratio_vs_svd_lowrank"] for c, v in by_c.items()}
    print(json.dumps(report, indent=1) if args.json else json.dumps(
        {k: report[k] for k in ("error_ratio", "passes", "time_ratio_vs_svd_lowrank")}, indent=1))


if __name__ == "__main__":
    main()
