"""Peak memory of one simulator task as the dome grows: tiny (25) -> small (52) -> full (151).

A simulator worker renders one (step, camera) task at a time: every flash and exposure of
that camera. Each task runs in a fresh process (peak RSS = the kernel's VmHWM), so the figure
is what one worker needs; the whole simulation needs workers x that, whatever the number of
cameras or steps. Baseline in the same command: the same process importing the simulator and
building the dome without rendering.

    python bench/bench_memory.py [--quick] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

TASK = """
import sys
from pathlib import Path
import numpy as np
from tvbtf.compression.memory import peak_resident_bytes
from tvbtf.simulation.simulate import SimConfig, TRUTH_DIR, _Worker
dome, r, out, render = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3]), sys.argv[4] == "1"
config = SimConfig(material="rust", dome=dome, resolution=r, workers=1)
w = _Worker(config, out)
n, f = len(w.footage.cameras), w.footage
(out / TRUTH_DIR).mkdir(parents=True, exist_ok=True)
np.lib.format.open_memmap(out / TRUTH_DIR / "btf_S00.npy", mode="w+", dtype=np.float32,
                          shape=(n, len(f.flashes), r, r, 3)).flush()
np.lib.format.open_memmap(out / TRUTH_DIR / "exposure_S00.npy", mode="w+", dtype=np.float64,
                          shape=(n, len(f.flashes), len(f.exposures))).flush()
shots = w.step_camera(0, n // 2) if render else 0
print("FIGURES", n, len(f.flashes), shots, peak_resident_bytes() / 2 ** 20)
"""


def run(dome: str, r: int, render: bool, tmp: Path) -> dict:
    out = Path(tempfile.mkdtemp(dir=tmp))
    proc = subprocess.run([sys.executable, "-c", TASK, dome, str(r), str(out), "1" if render else "0"],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "backend")})
    if proc.returncode != 0:
        raise SystemExit(proc.stderr)
    _, cams, flashes, shots, peak = proc.stdout.strip().splitlines()[-1].split()
    return {"dome": dome, "resolution": r, "cameras": int(cams), "flashes": int(flashes), "shots": int(shots),
            "peak_rss_mb": float(peak)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="R = 32 only")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    resolutions = [32] if args.quick else [32, 96]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in resolutions:
            base = run("tiny", r, False, Path(tmp))
            for dome in ("tiny", "small", "full"):
                row = run(dome, r, True, Path(tmp))
                row["over_baseline_mb"] = row["peak_rss_mb"] - base["peak_rss_mb"]
                row["baseline_rss_mb"] = base["peak_rss_mb"]
                rows.append(row)
    report = {"bench": "memory", "quick": args.quick, "simulator_task": rows,
              "note": "one task holds the shadow maps and reflectance of every flash for one camera: "
                      "memory grows with flashes x texels, not with cameras, steps or shots written"}
    print(json.dumps(report, indent=1) if args.json else report)


if __name__ == "__main__":
    main()
