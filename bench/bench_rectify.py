"""Rectify + HDR throughput: shots/s and MB/s of raw footage read, with 1 and N workers; peak
RAM; and where one worker's time goes.

A shot is one (step, camera, flash) with its whole exposure bracket. Baseline, in the same
process: decoding the same raw files with LibRaw and nothing else (tvbtf's reader), so the
ratio says what locating the holder, HDR merging, demosaicing, resampling and writing cost on
top of reading the footage. The profile (cProfile, a separate one-worker run) splits the time
between the once-per-(step, camera) holder location and the per-shot work, so the ratio at a
full dome's 151 flashes per camera is given as well, labelled as a projection from it.

    python bench/bench_rectify.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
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

# (label, function name, file suffix) of the profile's rows, as cumulative times
PROFILE_ROWS = (
    ("locate the holder (per step and camera)", "locate", "rectify.py"),
    ("decode raws", "read_raw", "footage.py"),
    ("measure exposure factors", "measure_exposure_factors", "hdr.py"),
    ("merge the bracket", "merge_bracket", "hdr.py"),
    ("demosaic", "demosaic", "hdr.py"),
    ("resample (cv2.remap)", "remap", "~"),
    ("write EXR", "write_rgba", "images.py"),
    ("fsync", "fsync", "~"),
)


def profile_rows(stats: pstats.Stats) -> dict:
    out = {}
    for label, name, where in PROFILE_ROWS:
        total = 0.0
        for (path, _, func), (_, _, _, cumulative, _) in stats.stats.items():
            if func.strip("<>").endswith(name) and (path.endswith(where) or where == "~" and path == "~"):
                total += cumulative
        out[label] = total
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny dome, 16 texels (under a minute)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--flashes", type=int, default=151, help="flashes per camera the projection is for")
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
        step_cameras = len(f.cameras)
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
                            "time_over_decode_only": elapsed / decode_only,
                            "throughput_share_of_decode": decode_only / elapsed})
            shutil.rmtree(out)
        profiler = cProfile.Profile()
        profiler.enable()
        t0 = time.perf_counter()
        rectify(footage_dir, tmp / "rect-profiled", resolution=res, register=False, workers=1)
        profiled = time.perf_counter() - t0
        profiler.disable()
        rows = profile_rows(pstats.Stats(profiler))
        shutil.rmtree(tmp / "rect-profiled")
    one = results[0]["seconds"]
    # split one worker's time by the profile's share of holder location, then project to a dome
    # with args.flashes flashes per (step, camera): location once, the rest per shot
    locate_share = rows["locate the holder (per step and camera)"] / profiled
    locate_s = one * locate_share / step_cameras
    per_shot_s = one * (1 - locate_share) / shots
    decode_per_shot = decode_only / shots
    projected = (locate_s + args.flashes * per_shot_s) / (args.flashes * decode_per_shot)
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    report = {"bench": "rectify", "quick": args.quick, "dome": dome, "resolution": res,
              "image": f"{f.sensor.width}x{f.sensor.height}", "exposures": len(f.exposures), "shots": shots,
              "flashes_per_camera": len(f.flashes), "footage_mb": nbytes / 1e6,
              "decode_only_shots_per_s": shots / decode_only, "runs": results,
              "profile_one_worker_s": {"total (profiled run)": profiled, **rows},
              "locate_s_per_step_camera": locate_s, "per_shot_s_without_locate": per_shot_s,
              "decode_s_per_shot": decode_per_shot,
              "projection": {"note": f"a projection, not a measurement: one worker, {args.flashes} flashes per "
                                     "camera, this run's per-shot and per-camera times",
                             "flashes_per_camera": args.flashes, "time_over_decode_only": projected,
                             "throughput_share_of_decode": 1 / projected},
              "peak_rss_mb_main": peak_self, "peak_rss_mb_largest_worker": peak_children,
              "cpu_count": os.cpu_count()}
    print(json.dumps(report, indent=1) if args.json else
          "\n".join(f"{k}: {v}" for k, v in report.items()))


if __name__ == "__main__":
    main()
