"""Where the rectified HDR's error comes from: noise, calibration, and the rest (resampling,
interpolation, HDR weighting), by swapping each out against ground truth.

Four runs on the same simulated dome (same seed): {noisy, noise-free footage} x {own
calibration, true calibration}. Noise-free with the true calibration leaves only the
resampling and merging; the differences attribute the rest.

    python bench/bench_error_budget.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.acquisition.calibrate import calibrate  # noqa: E402
from tvbtf.quality.evaluate import calibration_from_truth, rectified_vs_truth  # noqa: E402
from tvbtf.acquisition.rectify import rectify  # noqa: E402
from tvbtf.simulation.simulate import SimConfig, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny dome, one step, 16 texels")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res, steps = (16, 1) if args.quick else (32, 2)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for noise in ("noisy", "noise-free"):
            footage = tmp / noise
            simulate(footage, SimConfig(material="rust", dome="tiny", steps=steps, resolution=res, seed=3,
                                        noise_free=noise == "noise-free"))
            calibrate(footage, footage / "own.json")
            calibration_from_truth(footage).save(footage / "true.json")
            for cal in ("own", "true"):
                out = tmp / f"{noise}-{cal}"
                rectify(footage, out, resolution=res, calibration_path=footage / f"{cal}.json", register=False)
                r = rectified_vs_truth(out, footage)
                runs[f"{noise} footage, {cal} calibration"] = {
                    k: r[k] for k in ("psnr_db_median", "psnr_db_p10", "rel_err_median", "rel_err_p90",
                                      "marker_err_px_max")}
    report = {"bench": "error_budget", "quick": args.quick, "resolution": res, "runs": runs}
    print(json.dumps(report, indent=1) if args.json else "\n".join(f"{k}: {v}" for k, v in runs.items()))


if __name__ == "__main__":
    main()
