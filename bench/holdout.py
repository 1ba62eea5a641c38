"""Issue 22's validation protocol: warped against linear interpolation on hold-outs the warp was
not tuned on.

For every seed x material (rust, car paint) x step count (3, 4, 5) x source kind, every middle
step K is held out and predicted at its own age from the other measured steps
(`tvbtf.quality.holdout.holdout`, what `tvbtf eval PKG --holdout K` runs), once linearly and once
warped. Source kinds:
- synth: `tvbtf synth` packages straight from the material model (tiny dome, exact PCA);
- processed: `tvbtf simulate --dome tiny --resolution 32 --steps N --seed S` footage run through
  `tvbtf process --resolution 32 --components 32` (capture noise, calibration, clipping); the
  package's own decoded steps are the data.

Tuning seeds are 0-2 (`--seeds tuning`): every width, prior and threshold of the warp was chosen
on them. Validation seeds are 10-29 (`--seeds validation`, the default); nothing was chosen on
them. Packages are cached in --cache (processed footage takes 1-2 minutes per package on two
cores, and is deleted once processed); hold-outs are recomputed on every run, so a change to
the estimator is judged on the same packages.

    python bench/holdout.py [--quick] [--json] [--seeds validation|tuning|10-29|10,11]
                            [--kinds synth,processed] [--cache DIR] [--cached-only]

--quick: synth only, validation seed 10, 3 and 4 steps (under a minute).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.quality.holdout import holdout  # noqa: E402
from tvbtf.simulation.materials import LOBE_SHAPES, default_lobes  # noqa: E402

MATERIALS = ("rust", "carpaint")
STEP_COUNTS = (3, 4, 5)
SEED_SETS = {"tuning": list(range(0, 3)), "validation": list(range(10, 30))}
RESOLUTION = 32
COMPONENTS = 32


def parse_seeds(text: str) -> list[int]:
    if text in SEED_SETS:
        return SEED_SETS[text]
    seeds = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds += list(range(int(lo), int(hi or lo) + 1))
    return seeds


def synth_package(cache: Path, material: str, seed: int, steps: int, resolution: int, lobes: str) -> Path:
    from tvbtf.common.directions import dome_subset
    from tvbtf.package.io import write_package
    from tvbtf.simulation.materials import make_material, material_ages
    from tvbtf.simulation.synth import synth_content

    out = cache / f"synth-{material}-{lobes}-r{resolution}-s{seed}-n{steps}" / "package.tvbtf"
    if not out.exists():
        ages = material_ages(material, steps)
        d = dome_subset("tiny")
        content = synth_content(make_material(material, resolution, seed=seed, ages=ages, lobes=lobes), ages, d, d,
                                COMPONENTS)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_package(out, content)
    return out


def processed_package(cache: Path, material: str, seed: int, steps: int, lobes: str, cached_only: bool) -> Path | None:
    case = cache / f"processed-{material}-{lobes}-s{seed}-n{steps}"
    out = case / "package.tvbtf"
    if out.exists() or cached_only:
        return out if out.exists() else None
    footage = case / "footage"
    shutil.rmtree(case, ignore_errors=True)
    case.mkdir(parents=True)
    tvbtf = [sys.executable, "-m", "tvbtf.cli"]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent / "backend"))
    for command in (["simulate", str(footage), "--material", material, "--dome", "tiny", "--resolution",
                     str(RESOLUTION), "--steps", str(steps), "--seed", str(seed), "--lobes", lobes],
                    ["process", str(footage), str(out), "--resolution", str(RESOLUTION), "--components",
                     str(COMPONENTS)]):
        proc = subprocess.run(tvbtf + command, env=env, capture_output=True, text=True)
        if proc.returncode:
            shutil.rmtree(case, ignore_errors=True)  # nothing half made stays in the cache
            raise SystemExit(f"bench/holdout.py: tvbtf {' '.join(command)} failed (exit {proc.returncode}):\n"
                             + proc.stderr[-2000:])
    shutil.rmtree(footage)
    shutil.rmtree(case / "package.tvbtf.work", ignore_errors=True)
    return out


def holdouts(package: Path, steps: int) -> list[dict]:
    rows = []
    for k in range(1, steps - 1):
        r = holdout(package, k)
        lin, war = r["linear"], r["warped"]
        rows.append({"holdout": k, "age": r["age"], "tau": r["tau"], "changed": r["changed_fraction"],
                     "regions": r["regions"], "support": r.get("support"), "linear": lin, "warped": war,
                     "psnr_gain_db": war["psnr_db"] - lin["psnr_db"], "ssim_gain": war["ssim"] - lin["ssim"]})
    return rows


def summarise(rows: list[dict]) -> dict:
    if not rows:
        return {"holdouts": 0}
    gain = np.array([r["psnr_gain_db"] for r in rows])
    ssim = np.array([r["ssim_gain"] for r in rows])
    return {"holdouts": len(rows),
            "psnr_not_worse": int(np.sum(gain >= 0)), "ssim_not_worse": int(np.sum(ssim >= 0)),
            "psnr_not_worse_share": float(np.mean(gain >= 0)), "ssim_not_worse_share": float(np.mean(ssim >= 0)),
            "median_gain_db": float(np.median(gain)), "worst_gain_db": float(gain.min()),
            "worst_ssim_gain": float(ssim.min()),
            "below_half_db": int(np.sum(gain < -0.5))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="synth, seed 10, 3 and 4 steps")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--seeds", default="validation", help="validation (10-29), tuning (0-2), or a list: 10-14,20")
    ap.add_argument("--materials", default=",".join(MATERIALS))
    ap.add_argument("--steps", default=",".join(map(str, STEP_COUNTS)))
    ap.add_argument("--kinds", default="synth,processed")
    ap.add_argument("--cache", type=Path, default=None, help="package cache (default: a temporary folder)")
    ap.add_argument("--cached-only", action="store_true", help="skip processed packages not in the cache")
    ap.add_argument("--lobes", default=None, choices=LOBE_SHAPES,
                    help="rust's steel and car paint's flakes (default: the simulator's, beckmann; issue 22's "
                         "validation set was run on ggx)")
    args = ap.parse_args()
    seeds, kinds = parse_seeds(args.seeds), args.kinds.split(",")
    step_counts = [int(s) for s in args.steps.split(",")]
    resolution = RESOLUTION
    if args.quick:
        seeds, kinds, step_counts = [10], ["synth"], [3, 4]
    materials = args.materials.split(",")
    tmp = None
    cache = args.cache
    if cache is None:
        tmp = tempfile.TemporaryDirectory()
        cache = Path(tmp.name)
    start = time.perf_counter()
    cases = []
    for kind in kinds:
        for seed in seeds:
            for material in materials:
                for steps in step_counts:
                    lobes = args.lobes or default_lobes(material)
                    if kind == "synth":
                        package = synth_package(cache, material, seed, steps, resolution, lobes)
                    else:
                        package = processed_package(cache, material, seed, steps, lobes, args.cached_only)
                    if package is None:
                        continue
                    for row in holdouts(package, steps):
                        cases.append({"kind": kind, "material": material, "lobes": lobes, "seed": seed, "steps": steps,
                                      **row})
                        if not args.json:
                            print(f"{kind:9s} {material:8s} seed {seed:2d} {steps} steps hold-out {row['holdout']}: "
                                  f"linear {row['linear']['psnr_db']:6.2f} dB / {row['linear']['ssim']:.3f}  "
                                  f"warped {row['warped']['psnr_db']:6.2f} dB / {row['warped']['ssim']:.3f}  "
                                  f"gain {row['psnr_gain_db']:+.2f} dB", flush=True)
    groups = {"all": cases}
    for kind in kinds:
        for material in materials:
            groups[f"{kind} {material}"] = [c for c in cases if c["kind"] == kind and c["material"] == material]
    report = {"bench": "holdout", "quick": args.quick, "seeds": seeds, "kinds": kinds, "step_counts": step_counts,
              "resolution": resolution, "components": COMPONENTS, "seconds": time.perf_counter() - start,
              "summary": {name: summarise(rows) for name, rows in groups.items()}, "cases": cases}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for name, s in report["summary"].items():
            if s["holdouts"]:
                print(f"{name}: {s['holdouts']} hold-outs, warped >= linear on PSNR {s['psnr_not_worse']} "
                      f"({s['psnr_not_worse_share']:.0%}), on SSIM {s['ssim_not_worse']} "
                      f"({s['ssim_not_worse_share']:.0%}); median gain {s['median_gain_db']:+.2f} dB, "
                      f"worst {s['worst_gain_db']:+.2f} dB, {s['below_half_db']} below -0.5 dB")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
