"""Stack contact sheets (PNG) vertically into one, padding narrower ones; optional width.

    python tools/stack_sheets.py OUT.png SHEET.png [SHEET.png ...] [--width 900]
"""

import argparse

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("sheets", nargs="+")
    ap.add_argument("--width", type=int, default=0, help="Scale the result to this width (0: keep).")
    args = ap.parse_args()
    images = []
    for path in args.sheets:
        im = cv2.imread(path)
        if im is None:
            raise SystemExit(f"stack_sheets: {path}: not a readable image")
        images.append(im)
    width = max(im.shape[1] for im in images)
    rows = [np.pad(im, ((0, 0), (0, width - im.shape[1]), (0, 0))) for im in images]
    sheet = np.concatenate(rows, axis=0)
    if args.width and args.width < width:
        sheet = cv2.resize(sheet, (args.width, sheet.shape[0] * args.width // width), interpolation=cv2.INTER_AREA)
    if not cv2.imwrite(args.out, sheet):
        raise SystemExit(f"stack_sheets: {args.out}: could not be written")


if __name__ == "__main__":
    main()
