"""Issue 22's stretch experiment: a texel's in-between state taken from states the data show,
instead of the blend of its two end states (the appearance-manifold idea, Wang et al. 2006).

For every hold-out (as `tvbtf eval --holdout K`: step K predicted from K - 1 and K + 1), the
warped prediction is computed as today, and then, for the texels caught in the middle of their
ramp (texels the warp finds changing, weight between LOW and 1 - LOW), the blend is replaced by the nearest measured state, over
all (view, light) columns the hold-out samples:
- `global`: among every texel's state at K - 1 and at K + 1;
- `local`: among the states at K - 1 and K + 1 of the texels within RADIUS texels.
A blend of two states is a state no texel was seen in (a rim half rust, half paint); the
nearest seen state is one that exists. The texel's own texture is lost where another texel's
state stands in for it. Scores are those of `tvbtf eval --holdout` (PSNR, SSIM on the frontal
columns).

    python tools/inbetween_states.py [--seeds 0-2] [--cache DIR] [--json]

Tuning seeds only by default: this is an experiment to decide whether the idea is worth
building into the format and the shaders, not a figure for the validation set.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "backend"))
sys.path.insert(0, str(ROOT / "bench"))

LOW = 0.15
RADIUS = 3


def nearest_states(query: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """For each row of query (n, d), the row of pool (m, d) nearest it (Euclidean)."""
    q2 = np.sum(query ** 2, axis=1)[:, None]
    p2 = np.sum(pool ** 2, axis=1)[None, :]
    d2 = q2 + p2 - 2.0 * query @ pool.T
    return pool[np.argmin(d2, axis=1)]


def predictions(a: np.ndarray, b: np.ndarray, weight: np.ndarray, changed: np.ndarray) -> dict:
    from tvbtf.compression.warp import blend

    h, w = weight.shape
    warped = blend(a, b, weight)
    middle = changed & (weight > LOW) & (weight < 1 - LOW)
    flat = lambda x: x.reshape(h * w, -1)  # noqa: E731
    out = {"warped": warped}
    glob = flat(warped.copy())
    idx = np.flatnonzero(middle.ravel())
    if len(idx):
        pool = np.concatenate([flat(a), flat(b)])
        glob[idx] = nearest_states(glob[idx], pool)
    out["global"] = glob.reshape(warped.shape)
    local = flat(warped.copy())
    for i in idx:
        y, x = divmod(int(i), w)
        ys, xs = slice(max(0, y - RADIUS), y + RADIUS + 1), slice(max(0, x - RADIUS), x + RADIUS + 1)
        pool = np.concatenate([a[ys, xs].reshape(-1, local.shape[1]), b[ys, xs].reshape(-1, local.shape[1])])
        local[i] = nearest_states(local[i:i + 1], pool)[0]
    out["local"] = local.reshape(warped.shape)
    out["middle_fraction"] = float(middle.mean())
    return out


def run_holdout(package: Path, k: int) -> dict:
    from tvbtf.compression.warp import blend
    from tvbtf.quality.holdout import HeldOut

    held = HeldOut(package, k)
    h, w = held.a.shape[:2]
    weight = held.warp.weight(held.tau)
    preds = predictions(held.a, held.b, weight, held.warp.changed)
    row = {"holdout": k, "middle_fraction": preds.pop("middle_fraction")}
    linear = np.full((h, w), held.tau)
    row["linear"] = held.scores(blend(held.a, held.b, linear), linear)
    for name, pred in preds.items():
        row[name] = held.scores(pred, weight)
    return row


def main() -> None:
    from holdout import MATERIALS, STEP_COUNTS, RESOLUTION, parse_seeds, synth_package

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-2")
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cache = args.cache or Path(tempfile.mkdtemp(prefix="tvbtf-inbetween-"))
    rows = []
    for seed in parse_seeds(args.seeds):
        for material in MATERIALS:
            for n in STEP_COUNTS:
                pkg = synth_package(cache, material, seed, n, RESOLUTION)
                for k in range(1, n - 1):
                    row = run_holdout(pkg, k)
                    row.update(seed=seed, material=material, steps=n)
                    rows.append(row)
                    print(f"{material:8s} s{seed} n{n} k{k}: middle {row['middle_fraction']:.2f}; PSNR linear "
                          f"{row['linear']['psnr_db']:.2f} warped {row['warped']['psnr_db']:.2f} global "
                          f"{row['global']['psnr_db']:.2f} local {row['local']['psnr_db']:.2f}; SSIM warped "
                          f"{row['warped']['ssim']:.4f} global {row['global']['ssim']:.4f} local {row['local']['ssim']:.4f}",
                          file=sys.stderr)
    summary = {}
    for name in ("global", "local"):
        gain = np.array([r[name]["psnr_db"] - r["warped"]["psnr_db"] for r in rows])
        sgain = np.array([r[name]["ssim"] - r["warped"]["ssim"] for r in rows])
        summary[name] = {"psnr_gain_over_warped_median_db": float(np.median(gain)), "worst_db": float(gain.min()),
                         "best_db": float(gain.max()), "psnr_not_worse": int((gain >= 0).sum()),
                         "ssim_gain_median": float(np.median(sgain)), "ssim_not_worse": int((sgain >= 0).sum()),
                         "holdouts": len(rows)}
    print(json.dumps({"summary": summary, "rows": rows} if args.json else summary, indent=1))


if __name__ == "__main__":
    main()
