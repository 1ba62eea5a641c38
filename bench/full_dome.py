"""The full 151-direction dome at R x R texels, one aging step: assemble + compress wall time
and peak RAM on this machine, extrapolated to 768 x 768.

Rectified images come straight from the rust material model (no camera simulation: a
22,801-shot camera simulation at this size would need ~300 GB of raws); assembly and
compression then run as the pipeline runs them, each in its own process (peak RSS from the
kernel's accounting).

    python bench/full_dome.py [--quick] [--json] [--resolution 256] [--device cpu] [--keep DIR]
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))

from tvbtf.common.directions import dome_subset  # noqa: E402
from tvbtf.common.images import write_rgba  # noqa: E402
from tvbtf.simulation.materials import Rust, reflectance, shadow_map  # noqa: E402
from tvbtf.acquisition.rectify import RECTIFIED_NAME, image_name  # noqa: E402


def write_rectified(folder: Path, dome: str, r: int) -> int:
    d = dome_subset(dome)
    m = Rust(r, seed=0)
    state = m.state(40.0)
    shadows = np.stack([shadow_map(state, l) for l in d.vectors])
    n = len(d)
    for v in range(n):
        imgs = reflectance(state, d.vectors[v], d.vectors, shadows)
        for l in range(n):
            p = folder / image_name(0, v, l)
            p.parent.mkdir(parents=True, exist_ok=True)
            write_rgba(p, np.concatenate([imgs[l], np.ones((r, r, 1), np.float32)], -1))
    a = d.angles_deg().tolist()
    (folder / RECTIFIED_NAME).write_text(json.dumps({
        "format": "tvbtf-rectified", "format_version": 1, "resolution": [r, r], "size_mm": [50, 50],
        "views": d.vectors.tolist(), "lights": d.vectors.tolist(), "views_deg": a, "lights_deg": a,
        "time": {"unit": "min", "steps": [{"age": 40.0, "label": "40 min"}]},
        "shots": {"total": n * n, "done": n * n, "skipped": 0}, "skipped": [], "registration": []}))
    return n


def timed(args: list[str]) -> dict:
    code = ("import sys, time; from tvbtf.cli import main; from tvbtf.compression.memory import peak_resident_bytes; "
            "t = time.perf_counter(); rc = main(sys.argv[1:]); "
            "print('FIGURES', time.perf_counter() - t, peak_resident_bytes() / 2 ** 20); sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "backend")})
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    _, seconds, rss = proc.stdout.strip().splitlines()[-1].split()
    return {"seconds": float(seconds), "peak_rss_mb": float(rss)}


def _megabytes(text: str) -> float:
    units = {"m": 1, "g": 1024, "t": 1 << 20}
    t = text.strip().lower().rstrip("b")
    return float(t[:-1]) * units[t[-1]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small dome (52), 64 texels")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--components", type=int, default=32)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--memory-budget", default="4G", help="--memory-budget of compress (and of assemble)")
    ap.add_argument("--assemble-budget", help="--memory-budget of assemble [default: --memory-budget]")
    ap.add_argument("--keep", type=Path, help="keep the data here (for a GPU run of the same)")
    args = ap.parse_args()
    dome, r = ("small", 64) if args.quick else ("full", args.resolution)
    tmp = Path(tempfile.mkdtemp(dir=args.keep.parent if args.keep else None))
    try:
        t0 = time.perf_counter()
        n = write_rectified(tmp / "rect", dome, r)
        make = time.perf_counter() - t0
        a = timed(["assemble", str(tmp / "rect"), str(tmp / "m"), "--memory-budget",
                   args.assemble_budget or args.memory_budget])
        c = timed(["compress", str(tmp / "m"), str(tmp / "p.tvbtf"), "--components", str(args.components),
                   "--device", args.device, "--memory-budget", args.memory_budget])
        for stage, budget in ((a, args.assemble_budget or args.memory_budget), (c, args.memory_budget)):
            # the budget bounds the whole process (docs/guarantees.md: within + 10 %)
            stage["memory_budget_mb"] = _megabytes(budget)
            stage["peak_over_budget"] = stage["peak_rss_mb"] / stage["memory_budget_mb"]
        rows, cols = r * r, n * n
        matrix_gb = rows * cols * 4 * 3 / 1e9
        scale = (768 * 768) / rows
        report = {
            "bench": "full_dome", "quick": args.quick, "dome": dome, "views_lights": [n, n], "resolution": r,
            "components": args.components, "device": args.device, "matrix_gb_3_channels": matrix_gb,
            "make_rectified_s": make, "assemble": a, "compress": c,
            "extrapolated_768": {
                "formula": "time scales with rows (texels) at fixed columns: t768 = t_R * (768^2 / R^2); "
                           "assemble is I/O-bound (reads 768^2 * 22801 * 16 B of EXR, writes 3 * 768^2 * 22801 * 4 B), "
                           "compress is 3 channels x 3 passes x 2 * rows * cols * (c + c/2 + 10) flops plus 3 reads "
                           "of the matrices; peak RAM of assemble is the --memory-budget, of compress ~ "
                           "(block_rows + cols + rows) x (c + c/2 + 10) x 4 B per channel",
                "assemble_s": a["seconds"] * scale, "compress_s": c["seconds"] * scale,
                "matrix_gb_3_channels": 768 * 768 * cols * 4 * 3 / 1e9,
                "compress_peak_rss_mb_note": "compress holds every step's factors (texels x c) and Y = C Q (texels x 1.5c + 10) "
                                             "besides its row blocks: at 768^2 texels plan for ~"
                                             f"{(768 * 768) * (args.components * 2.5 + 10) * 20 / 2 ** 20:.0f} MB over the libraries",
            },
        }
    finally:
        if args.keep:
            shutil.move(str(tmp), str(args.keep))
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(report, indent=1) if args.json else report)


if __name__ == "__main__":
    main()
