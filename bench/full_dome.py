"""The full 151-direction dome at R x R texels, one aging step: each stage's wall time, peak RAM
and throughput against floors measured in the same run, extrapolated to 768 x 768.

Default mode: rectified images come straight from the rust material model (no camera
simulation: a 22,801-shot camera simulation at 256 x 256 texels would need ~300 GB of raws);
assembly and compression then run as the pipeline runs them, each in its own process (peak RSS
from the kernel's accounting). Floors, measured here before the stages:

- disk write bandwidth: 8 MiB writes of one file, fsync'd (assemble's reference: it writes
  the three matrices and the clipped mask, uncompressed);
- disk read bandwidth of the same file after its pages are dropped from the page cache;
- EXR decoding: a sample of the rectified images decoded by the pipeline's reader, one thread
  (what assembly must do for every image before it can write);
- matmul rate: torch float32 products of a row block with the subspace basis, the shapes and
  thread count compress uses.

compress is compared with the larger of its compute floor (the flops of its passes at the
matmul rate) and its disk floor (the bytes its passes read at the read bandwidth), at each
--memory-budget given (default 4G and 512M).

`--footage` instead simulates a whole dome at 64 x 64 texels with 2 exposures (plus the dark
level: 3 raws per (view, light), 22,801 x 3 per step), and times every stage of `process` on
it, one command per stage.

    python bench/full_dome.py [--quick] [--json] [--resolution 256] [--device cpu] [--keep DIR]
    python bench/full_dome.py --footage [--resolution 64] [--json]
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
from tvbtf.common.images import read_rgba, write_rgba  # noqa: E402
from tvbtf.simulation.materials import Rust, reflectance, shadow_map  # noqa: E402
from tvbtf.acquisition.rectify import RECTIFIED_NAME, image_name  # noqa: E402

MIB = 2 ** 20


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


class Refused(Exception):
    """A tvbtf command exited with its usage status (2): refused input, e.g. a budget too small."""


def timed(args: list[str]) -> dict:
    """Run a tvbtf command in its own process: wall time, peak RSS, and its --json output if any.
    A refusal (exit status 2, such as a --memory-budget too small) raises Refused with its message."""
    code = ("import sys, time; from tvbtf.cli import main; from tvbtf.compression.memory import peak_resident_bytes; "
            "t = time.perf_counter(); rc = main(sys.argv[1:]); "
            "print('FIGURES', time.perf_counter() - t, peak_resident_bytes() / 2 ** 20); sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "backend")})
    if proc.returncode == 2:
        raise Refused(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "exit status 2")
    if proc.returncode != 0:
        raise SystemExit(f"tvbtf {' '.join(args)} failed:\n{proc.stderr}")
    lines = proc.stdout.strip().splitlines()
    _, seconds, rss = lines[-1].split()
    out = {"seconds": float(seconds), "peak_rss_mb": float(rss)}
    if "--json" in args:
        out["report"] = json.loads("\n".join(lines[:-1]))
    return out


def _megabytes(text: str) -> float:
    units = {"m": 1, "g": 1024, "t": 1 << 20}
    t = text.strip().lower().rstrip("b")
    return float(t[:-1]) * units[t[-1]]


# ----------------------------------------------------------------------------- floors


def disk_floors(folder: Path, nbytes: int) -> dict:
    """Write bandwidth (8 MiB writes, fsync included) and cold read bandwidth of one file."""
    path = folder / "bandwidth.bin"
    block = np.random.default_rng(0).integers(0, 255, 8 * MIB, dtype=np.uint8).tobytes()
    count = max(1, nbytes // len(block))
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        for _ in range(count):
            f.write(block)
        f.flush()
        os.fsync(f.fileno())
    write_s = time.perf_counter() - t0
    with open(path, "rb") as f:  # drop the file's pages, so the read comes from the disk
        os.posix_fadvise(f.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
    t0 = time.perf_counter()
    with open(path, "rb", buffering=0) as f:
        while f.read(8 * MIB):
            pass
    read_s = time.perf_counter() - t0
    path.unlink()
    total = count * len(block)
    return {"bytes": total, "write_mb_s": total / write_s / 1e6, "read_mb_s": total / read_s / 1e6}


def exr_decode_floor(rect: Path, n_v: int, n_l: int, sample: int = 400) -> dict:
    """Seconds per image to read (file bytes) and decode (the pipeline's reader), one thread."""
    rng = np.random.default_rng(1)
    picks = [(int(v), int(l)) for v, l in zip(rng.integers(0, n_v, sample), rng.integers(0, n_l, sample))]
    paths = [rect / image_name(0, v, l) for v, l in picks]
    t0 = time.perf_counter()
    data = [p.read_bytes() for p in paths]
    read_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for p, d in zip(paths, data):
        read_rgba(d, str(p))
    decode_s = time.perf_counter() - t0
    return {"sample": sample, "read_s_per_image": read_s / sample, "decode_s_per_image": decode_s / sample,
            "file_mb_mean": sum(len(d) for d in data) / sample / 1e6}


def decode_floor(footage: Path, raws: list[Path], sample: int = 1500) -> dict:
    """Seconds per raw file to decode it with tvbtf's reader (LibRaw), one thread, on a sample."""
    from tvbtf.acquisition.footage import load_footage, read_raw

    sensor = load_footage(footage).sensor
    picks = [raws[i] for i in np.random.default_rng(2).choice(len(raws), min(sample, len(raws)), replace=False)]
    for p in picks[:20]:  # the first reads load LibRaw
        read_raw(p, sensor)
    t0 = time.perf_counter()
    for p in picks:
        read_raw(p, sensor)
    return {"sample": len(picks), "s_per_raw": (time.perf_counter() - t0) / len(picks)}


def matmul_rate(block_rows: int, cols: int, k: int, repeats: int = 3) -> dict:
    """GFLOP/s of the subspace pass's two products on one row block, float32, compress's threads."""
    import torch

    from tvbtf.compression.pca import set_threads

    set_threads()
    gen = torch.Generator().manual_seed(0)
    B = torch.rand((block_rows, cols), generator=gen)
    Q = torch.randn((cols, k), generator=gen)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _ = B.T @ (B @ Q)
        best = min(best, time.perf_counter() - t0)
    return {"block": [block_rows, cols], "k": k, "threads": torch.get_num_threads(),
            "gflop_s": 4 * block_rows * cols * k / best / 1e9}


def compress_floors(report: dict, rows: int, cols: int, rate: dict, disk: dict) -> dict:
    """The compute and disk floors of the passes the compression report says it made."""
    flops = nbytes = 0.0
    for step in report["steps"]:
        for ch in step["channels"].values():
            passes, c = ch["passes"], ch["components"]
            if ch["method"] == "gram":
                flops += 2 * rows * cols * cols + 2 * rows * cols * c
            else:  # subspace / empca: passes - 1 fused products C^T (C Q), then Y = C Q
                k = min(c + c // 2 + 10, rows, cols) if ch["method"] == "subspace" else c
                flops += (passes - 1) * 4 * rows * cols * k + 2 * rows * cols * k
            nbytes += passes * rows * cols * 4
    compute_s = flops / (rate["gflop_s"] * 1e9)
    disk_s = nbytes / (disk["read_mb_s"] * 1e6)
    return {"gflop": flops / 1e9, "bytes_read_gb": nbytes / 1e9, "compute_floor_s": compute_s, "disk_floor_s": disk_s,
            "floor_s": max(compute_s, disk_s), "bound": "compute" if compute_s >= disk_s else "disk"}


# ----------------------------------------------------------------------------- modes


def run_matrices(args) -> dict:
    dome, r = ("small", 64) if args.quick else ("full", args.resolution)
    tmp = Path(tempfile.mkdtemp(dir=args.keep.parent if args.keep else None))
    try:
        t0 = time.perf_counter()
        n = write_rectified(tmp / "rect", dome, r)
        make = time.perf_counter() - t0
        rows, cols = r * r, n * n
        written = rows * cols * (3 * 4 + 1)  # three float32 matrices and the byte mask
        disk = disk_floors(tmp, min(written, 2 << 30))
        decode = exr_decode_floor(tmp / "rect", n, n)
        a = timed(["assemble", str(tmp / "rect"), str(tmp / "m"), "--memory-budget",
                   args.assemble_budget or args.budgets[0]])
        a["memory_budget_mb"] = _megabytes(args.assemble_budget or args.budgets[0])
        a["written_gb"] = written / 1e9
        a["write_mb_s"] = written / a["seconds"] / 1e6
        a["share_of_disk_write"] = a["write_mb_s"] / disk["write_mb_s"]
        a["decode_floor_s"] = (decode["read_s_per_image"] + decode["decode_s_per_image"]) * cols
        a["share_decoding_one_thread"] = a["decode_floor_s"] / a["seconds"]
        compress_runs = []
        rate = None
        for budget in args.budgets:
            try:
                c = timed(["compress", str(tmp / "m"), str(tmp / f"p{budget}.tvbtf"), "--components",
                           str(args.components), "--device", args.device, "--memory-budget", budget, "--json"])
            except Refused as e:  # recorded, and the other budgets' figures kept
                compress_runs.append({"memory_budget": budget, "refused": str(e)})
                continue
            report = c.pop("report")
            if rate is None:
                k = args.components + args.components // 2 + 10
                rate = matmul_rate(min(rows, 8192), cols, k)
            c.update(memory_budget=budget, memory_budget_mb=_megabytes(budget),
                     peak_over_budget=c["peak_rss_mb"] / _megabytes(budget),
                     methods=sorted({ch["method"] for s in report["steps"] for ch in s["channels"].values()}),
                     passes=sorted({ch["passes"] for s in report["steps"] for ch in s["channels"].values()}),
                     rel_error_rgb=report["steps"][0]["rel_error_rgb"])
            c["floors"] = compress_floors(report, rows, cols, rate, disk)
            c["time_over_floor"] = c["seconds"] / c["floors"]["floor_s"]
            compress_runs.append(c)
            shutil.rmtree(tmp / f"p{budget}.tvbtf", ignore_errors=True)
            if (tmp / f"p{budget}.tvbtf").is_file():
                (tmp / f"p{budget}.tvbtf").unlink()
        matrix_gb = rows * cols * 4 * 3 / 1e9
        scale = (768 * 768) / rows
        return {
            "bench": "full_dome", "mode": "matrices", "quick": args.quick, "dome": dome, "views_lights": [n, n],
            "resolution": r, "components": args.components, "device": args.device, "cpu_count": os.cpu_count(),
            "matrix_gb_3_channels": matrix_gb, "make_rectified_s": make,
            "floors": {"disk": disk, "exr": decode, "matmul": rate},
            "assemble": a, "compress": compress_runs,
            "extrapolated_768": {
                "note": "an extrapolation, not a measurement: time scales with rows (texels) at fixed columns, "
                        "t768 = t_R * (768^2 / R^2); assemble reads 768^2 * 22801 * 16 B of EXR and writes "
                        "13 B per sample, compress makes the same passes over 3 * 768^2 * 22801 * 4 B",
                "assemble_s": a["seconds"] * scale,
                "compress_s": [c["seconds"] * scale for c in compress_runs if "seconds" in c],
                "matrix_gb_3_channels": 768 * 768 * cols * 4 * 3 / 1e9,
                "compress_peak_rss_mb_note": "compress holds every step's factors (texels x c) and Y = C Q (texels x 1.5c + 10) "
                                             "besides its row blocks: at 768^2 texels plan for ~"
                                             f"{(768 * 768) * (args.components * 2.5 + 10) * 20 / MIB:.0f} MB over the libraries",
            },
        }
    finally:
        if args.keep:
            shutil.move(str(tmp), str(args.keep))
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def run_footage(args) -> dict:
    """simulate -> calibrate -> register -> rectify -> assemble -> compress, each timed."""
    r = args.resolution
    dome = "small" if args.quick else "full"
    tmp = Path(tempfile.mkdtemp(dir=args.keep.parent if args.keep else None))
    try:
        foot, rect, mats, pkg = tmp / "footage", tmp / "rectified", tmp / "matrices", tmp / "p.tvbtf"
        stages = {}
        stages["simulate"] = timed(["simulate", str(foot), "--material", "rust", "--dome", dome, "--resolution", str(r),
                                    "--exposures", "2", "--steps", "1", "--seed", str(args.seed)])
        raws = sorted((foot / "steps").rglob("*.dng"))
        decode = decode_floor(foot, raws)
        stages["calibrate"] = timed(["calibrate", str(foot)])
        stages["register"] = timed(["register", str(foot), "--resolution", str(r)])
        stages["rectify"] = timed(["rectify", str(foot), str(rect), "--resolution", str(r)])
        stages["assemble"] = timed(["assemble", str(rect), str(mats), "--memory-budget", args.budgets[0]])
        c = timed(["compress", str(mats), str(pkg), "--components", str(args.components), "--device", args.device,
                   "--memory-budget", args.budgets[0], "--json"])
        c["rel_error_rgb"] = c.pop("report")["steps"][0]["rel_error_rgb"]
        stages["compress"] = c
        n = len(dome_subset(dome))
        shots = n * n
        return {"bench": "full_dome", "mode": "footage", "quick": args.quick, "dome": dome, "views_lights": [n, n],
                "resolution": r, "exposures": "2 + 1 dark level", "shots": shots, "raw_files_of_the_step": len(raws),
                "raw_gb": sum(p.stat().st_size for p in raws) / 1e9, "cpu_count": os.cpu_count(),
                "stages": stages, "total_s": sum(s["seconds"] for s in stages.values()),
                "rectify_shots_per_s": shots / stages["rectify"]["seconds"], "decode": decode,
                "rectify_time_over_decode_only": stages["rectify"]["seconds"]
                / (decode["s_per_raw"] * len(raws) / max(1, os.cpu_count() or 1)),
                "rectify_time_over_decode_note": "rectify's wall time (all cores) over decoding every raw of the "
                                                 "step on all cores at the sampled one-thread rate"}
    finally:
        if args.keep:
            shutil.move(str(tmp), str(args.keep))
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small dome (52 directions), 64 texels (footage: 16)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--footage", action="store_true", help="simulate and process a whole dome of footage")
    ap.add_argument("--resolution", type=int, help="texels per side [256; --footage: 64]")
    ap.add_argument("--components", type=int, default=32)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=10, help="--footage: the simulated dome's seed")
    ap.add_argument("--memory-budget", dest="budgets", action="append",
                    help="--memory-budget of compress, once per run [4G and 512M]; the first is assemble's too")
    ap.add_argument("--assemble-budget", help="--memory-budget of assemble [default: the first --memory-budget]")
    ap.add_argument("--keep", type=Path, help="keep the data here (for a GPU run of the same)")
    args = ap.parse_args()
    args.budgets = args.budgets or ["4G", "512M"]
    if args.footage:
        args.resolution = args.resolution or (16 if args.quick else 64)
        report = run_footage(args)
    else:
        args.resolution = args.resolution or 256
        report = run_matrices(args)
    print(json.dumps(report, indent=1) if args.json else report)


if __name__ == "__main__":
    main()
