"""Linear against warped interpolation in one strip (docs/images/rust_linear_vs_warped.png).

Frontal view, one light: the package at step K, half-way to step K + 1 linearly and warped,
and at step K + 1; the reference decoder's images, tone-mapped the same way, nearest-neighbour
enlarged so that texels stay texels.

    python tools/warp_figure.py PACKAGE OUT.png [--step 1] [--light-theta 30] [--scale 6]
"""

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "backend"))

from tvbtf.common.directions import spherical_to_vectors  # noqa: E402
from tvbtf.package.decode import Decoder  # noqa: E402
from tvbtf.package.io import open_package  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("package")
    ap.add_argument("out")
    ap.add_argument("--step", type=int, default=1, help="The earlier of the two measured steps.")
    ap.add_argument("--light-theta", type=float, default=30.0)
    ap.add_argument("--scale", type=int, default=6)
    args = ap.parse_args()
    with open_package(args.package) as pkg:
        ages = pkg.manifest.ages
        if not 0 <= args.step < len(ages) - 1:
            raise SystemExit(f"warp_figure: --step {args.step}: the package has steps 0 to {len(ages) - 1}")
        t0, t1 = ages[args.step], ages[args.step + 1]
        view = spherical_to_vectors(0.0, 0.0)[0]
        light = spherical_to_vectors(args.light_theta, 0.0)[0]
        linear, warped = Decoder(pkg, mode="linear"), Decoder(pkg, mode="warped")
        mid = 0.5 * (t0 + t1)
        panels = [linear.decode_image(view, light, t0), linear.decode_image(view, light, mid),
                  warped.decode_image(view, light, mid), linear.decode_image(view, light, t1)]
        unit = pkg.manifest.time_unit
    peak = max(float(np.percentile(p, 99.5)) for p in panels) or 1.0
    tiles = []
    for p in panels:
        srgb = np.clip(p[..., :3] / peak, 0, 1) ** (1 / 2.2)
        tile = (srgb[..., ::-1] * 255).round().astype(np.uint8)  # RGB -> BGR for OpenCV
        tiles.append(cv2.resize(tile, None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_NEAREST))
    gap = np.full((tiles[0].shape[0], 6, 3), 255, np.uint8)
    strip = np.concatenate([x for t in tiles for x in (t, gap)][:-1], axis=1)
    labels = [f"{t0:g} {unit}", f"{mid:g} {unit} linear", f"{mid:g} {unit} warped", f"{t1:g} {unit}"]
    band = np.full((28, strip.shape[1], 3), 255, np.uint8)
    for i, text in enumerate(labels):
        x = i * (tiles[0].shape[1] + gap.shape[1]) + 4
        cv2.putText(band, text, (x, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    if not cv2.imwrite(args.out, np.concatenate([band, strip], axis=0)):
        raise SystemExit(f"warp_figure: {args.out}: could not be written")


if __name__ == "__main__":
    main()
