"""Dome simulator throughput at the full 151-direction dome: shots/s, MB/s, peak RAM, footage per step.

Renders a few complete (step, camera) tasks of the full dome (151 flashes x E exposures each)
and, as the baseline in the same process, writes the same number of bytes of precomputed DNGs:
the ratio says how far the simulator is from being bound by the disk.

    python bench/bench_simulate.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.simulation.simulate import SimConfig, _Worker, TRUTH_DIR  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(resolution: int, cameras: int, tmp: Path) -> dict:
    out = tmp / f"r{resolution}"
    (out / TRUTH_DIR).mkdir(parents=True)
    config = SimConfig(material="rust", dome="full", resolution=resolution, workers=1)
    t0 = time.perf_counter()
    worker = _Worker(config, out)
    setup = time.perf_counter() - t0
    f = worker.footage
    n = len(f.cameras)
    np.lib.format.open_memmap(out / TRUTH_DIR / "btf_S00.npy", mode="w+", dtype=np.float32,
                              shape=(n, n, resolution, resolution, 3)).flush()
    np.lib.format.open_memmap(out / TRUTH_DIR / "exposure_S00.npy", mode="w+", dtype=np.float64,
                              shape=(n, n, len(f.exposures))).flush()
    t0 = time.perf_counter()
    worker._prepare_step(0)
    prepare = time.perf_counter() - t0
    picks = np.linspace(0, n - 1, cameras).astype(int)
    t0 = time.perf_counter()
    shots = sum(worker.step_camera(0, int(c)) for c in picks)
    elapsed = time.perf_counter() - t0
    rss = peak_rss_mb()
    written = sum(p.stat().st_size for p in (out / "steps").rglob("*.dng"))
    bytes_per_shot = written / shots
    # Baseline: write the same bytes (the shots just written) again, with nothing to compute.
    files = sorted((out / "steps").rglob("*.dng"))[:256]
    blobs = [p.read_bytes() for p in files]
    t0 = time.perf_counter()
    for i in range(shots):
        (tmp / f"copy{i % 64}.dng").write_bytes(blobs[i % len(blobs)])
    write_only = time.perf_counter() - t0
    return {
        "resolution": resolution, "image": f"{f.sensor.width}x{f.sensor.height}", "cameras_rendered": int(cameras),
        "shots": shots, "shots_per_s": shots / elapsed, "mb_per_s": written / elapsed / 1e6,
        "baseline_write_only_mb_per_s": written / write_only / 1e6,
        "simulator_over_write_only_time": elapsed / write_only,
        "step_setup_s": prepare, "dome_setup_s": setup,
        "footage_gb_per_step": bytes_per_shot * f.shots_per_step() / 1e9,
        "ground_truth_gb_per_step": n * n * resolution * resolution * 3 * 4 / 1e9,
        "hours_per_step_one_core": f.shots_per_step() / (shots / elapsed) / 3600,
        "peak_rss_mb": rss,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="R = 64 only, 1 camera task (under a minute)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    plan = [(64, 1)] if args.quick else [(64, 3), (128, 2)]
    with tempfile.TemporaryDirectory() as tmp:
        results = [measure(r, c, Path(tmp)) for r, c in plan]
    report = {"bench": "simulate", "quick": args.quick, "dome": "full", "cores_used": 1,
              "cpu_count": os.cpu_count(), "results": results}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for r in results:
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
