"""Stack colde-reconstruct pictures one above the other, each under a label, into one PNG.

    .venv/bin/python scripts/stack_pictures.py docs/oblique-depth.png \
        "ground-truth depth and poses=out/gt/picture.png" "shipped model=out/model/picture.png"
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", help="PNG to write")
    p.add_argument("pictures", nargs="+", help="LABEL=PATH, top to bottom")
    p.add_argument("--scale", type=float, default=0.8)
    args = p.parse_args(argv)
    rows = []
    for item in args.pictures:
        label, sep, path = item.rpartition("=")
        image = cv2.imread(path)
        if not sep or image is None:
            p.error(f"{item!r}: expected LABEL=PATH of a readable image")
        if rows and image.shape[1] != rows[-1].shape[1]:
            image = cv2.resize(image, (rows[-1].shape[1], round(image.shape[0] * rows[-1].shape[1] / image.shape[1])))
        band = np.full((30, image.shape[1], 3), 255, np.uint8)
        cv2.putText(band, label, (10, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        rows += [band, image]
    stacked = cv2.resize(np.vstack(rows), None, fx=args.scale, fy=args.scale, interpolation=cv2.INTER_AREA)
    cv2.imwrite(args.out, stacked, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"{args.out}: {stacked.shape[1]} x {stacked.shape[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
