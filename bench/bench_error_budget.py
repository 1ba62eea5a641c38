"""Where the rectified HDR's error comes from, by swapping each source out against ground truth.

Default: four runs on the same simulated dome (same seed): {noisy, noise-free footage} x
{own calibration, true calibration}. Noise-free with the true calibration leaves only the
resampling and merging; the differences attribute the rest.

--effects: the cost of each effect of a real dome that the pipeline does not share (issue 18,
item 3; SimConfig's EFFECTS_OFF): footage with every effect off, with each group alone, and
with all of them (the simulator's default), each calibrated and rectified by the pipeline and
compared with its ground truth (calibration and rectified figures, median and worst over the
seeds).

    python bench/bench_error_budget.py [--quick] [--json]
    python bench/bench_error_budget.py --effects [--seeds 3,4,5] [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.acquisition.calibrate import calibrate, calibration_summary  # noqa: E402
from tvbtf.quality.evaluate import calibration_from_truth, calibration_vs_truth, rectified_vs_truth  # noqa: E402
from tvbtf.acquisition.rectify import rectify  # noqa: E402
from tvbtf.simulation.simulate import SimConfig, simulate  # noqa: E402

RECTIFIED_KEYS = ("psnr_db_median", "psnr_db_p10", "rel_err_median", "rel_err_p90", "marker_err_px_max")
CALIBRATION_KEYS = ("reprojection_rms_px_max", "focal_rel_err_max", "principal_point_err_px_max", "rotation_err_deg_max", "position_err_mm_max",
                    "flash_position_err_mm_max", "radiometric_rel_err_median", "radiometric_rel_err_max",
                    "radiometric_factor_rel_err_median", "radiometric_factor_rel_err_max")
# the effects in groups that describe one cause each (SimConfig's fields)
EFFECT_GROUPS = {
    "flash beside the lens": ("flash_offset_mm", "flash_mount_mm"),
    "principal-point drift": ("principal_drift_px",),
    "k3 and thin prism": ("k3_sigma", "prism_sigma"),
    "flash beam pattern": ("beam_exponent", "beam_aim_deg"),
    "target albedo error": ("target_albedo_error",),
    "holder print": ("print_contrast", "print_blur_mm"),
}


def sources(args) -> dict:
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
                runs[f"{noise} footage, {cal} calibration"] = {k: r[k] for k in RECTIFIED_KEYS}
    return {"bench": "error_budget", "quick": args.quick, "resolution": res, "runs": runs}


def effects(args) -> dict:
    dome, res = ("micro", 8) if args.quick else ("tiny", 16)
    seeds = [int(s) for s in args.seeds.split(",")]
    groups = {"none": ()} | ({} if args.quick else EFFECT_GROUPS) | {"all": None}
    if args.groups:
        wanted = args.groups.split(",")
        unknown = [g for g in wanted if g not in groups]
        if unknown:
            sys.exit(f"--groups: {', '.join(unknown)} not among: {', '.join(groups)}")
        groups = {g: groups[g] for g in wanted}
    per_run = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, keep in groups.items():
            for seed in seeds:
                base = SimConfig(material="rust", dome=dome, steps=1, resolution=res, seed=seed)
                config = base if keep is None else base.without_effects(keep)
                footage = Path(tmp) / f"footage-{seed}"
                simulate(footage, config, overwrite=True)
                cal = calibrate(footage, footage / "calibration.json")
                out = Path(tmp) / f"rectified-{name}-{seed}"
                rectify(footage, out, resolution=res, register=False)
                figures = {"reprojection_rms_px_max": calibration_summary(cal)["reprojection_rms_px_max"]}
                figures |= {k: v for k, v in calibration_vs_truth(cal, footage).items() if k in CALIBRATION_KEYS}
                figures |= {k: v for k, v in rectified_vs_truth(out, footage).items() if k in RECTIFIED_KEYS}
                per_run.setdefault(name, {})[seed] = figures
                print(f"{name}, seed {seed}: " + ", ".join(f"{k} {v:.4g}" for k, v in figures.items()),
                      file=sys.stderr, flush=True)
    # median and worst over the seeds; worst is the largest error, the lowest PSNR
    summary = {}
    for name, by_seed in per_run.items():
        summary[name] = {}
        for key in (*CALIBRATION_KEYS, *RECTIFIED_KEYS):
            values = np.array([f[key] for f in by_seed.values()])
            worst = values.min() if key.startswith("psnr") else values.max()
            summary[name][key] = {"median": float(np.median(values)), "worst": float(worst)}
    return {"bench": "error_budget_effects", "quick": args.quick, "dome": dome, "resolution": res, "seeds": seeds,
            "summary": summary, "runs": per_run}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller domes and fewer runs (under a minute without --effects)")
    ap.add_argument("--effects", action="store_true", help="the cost of each effect the pipeline does not share")
    ap.add_argument("--seeds", default="3,4,5", help="with --effects: the seeds (none of them used for tuning)")
    ap.add_argument("--groups", default="", help="with --effects: only these runs (comma-separated: none, "
                                                 "all or an effect group's name)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    report = effects(args) if args.effects else sources(args)
    if args.json:
        print(json.dumps(report, indent=1))
    elif args.effects:
        for name, figures in report["summary"].items():
            print(f"{name}: " + ", ".join(f"{k} {v['median']:.4g} (worst {v['worst']:.4g})" for k, v in figures.items()))
    else:
        print("\n".join(f"{k}: {v}" for k, v in report["runs"].items()))


if __name__ == "__main__":
    main()
