"""Rectify + HDR throughput: shots/s and MB/s of raw footage read, with 1 and N workers; peak RAM.

A shot is one (step, camera, flash) with its whole exposure bracket. Baseline, in the same
process: decoding the same raw files with LibRaw and nothing else, so the ratio says what
the calibration-aware warping and HDR merging cost on top of reading the footage.

    python bench/bench_rectify.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.acquisition.calibrate import calibrate  # noqa: E402
from tvbtf.acquisition.footage import load_footage, read_raw  # noqa: E402
from tvbtf.acquisition.rectify import rectify  # noqa: E402
from tvbtf.simulation.simulate import SimConfig, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny dome, 16 texels (under a minute)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    dome, res = ("tiny", 16) if args.quick else ("small", 32)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        footage_dir = tmp / "footage"
        simulate(footage_dir, SimConfig(material="rust", dome=dome, steps=1, resolution=res, seed=1))
        calibrate(footage_dir)
        f = load_footage(footage_dir)
        raws = sorted((footage_dir / "steps").rglob("*.dng"))
        nbytes = sum(p.stat().st_size for p in raws)
        shots = len(f.cameras) * len(f.flashes)
        t0 = time.perf_counter()
        for p in raws:
            read_raw(p, f.sensor)
        decode_only = time.perf_counter() - t0
        results = []
        for workers in (1, os.cpu_count() or 1):
            out = tmp / f"rect{workers}"
            t0 = time.perf_counter()
            rectify(footage_dir, out, resolution=res, register=False, workers=workers)
            elapsed = time.perf_counter() - t0
            results.append({"workers": workers, "seconds": elapsed, "shots_per_s": shots / elapsed,
                            "footage_mb_per_s": nbytes / elapsed / 1e6,
                            "time_over_decode_only": elapsed / decode_only})
            shutil.rmtree(out)
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    report = {"bench": "rectify", "quick": args.quick, "dome": dome, "resolution": res,
              "image": f"{f.sensor.width}x{f.sensor.height}", "exposures": len(f.exposures), "shots": shots,
              "footage_mb": nbytes / 1e6, "decode_only_shots_per_s": shots / decode_only, "runs": results,
              "peak_rss_mb_main": peak_self, "peak_rss_mb_largest_worker": peak_children,
              "cpu_count": os.cpu_count()}
    print(json.dumps(report, indent=1) if args.json else
          "\n".join(f"{k}: {v}" for k, v in report.items()))


if __name__ == "__main__":
    main()
