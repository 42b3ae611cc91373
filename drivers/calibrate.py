"""`tileloc calibrate IMAGES...`: px_per_tile from the grid period, without a ruler.

Each image (any format OpenCV reads; colour is converted to grey) gives one estimate
(`tileloc.vision.estimate_px_per_tile`); the command prints each and their median, with the
`--set` line to use it. Take the images with the camera as mounted, straight down, at a few poses.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from tileloc.runtime.cli import Command
from tileloc.runtime.progress import Progress, StatusLine

if TYPE_CHECKING:
    import numpy as np

# OpenCV, NumPy and the vision (numba) load when the command runs, not when `tileloc` builds its
# parser: every `tileloc ...` and every Tab of the shell completion would pay for them.


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="+", metavar="IMAGE", help="images of the tiled floor")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--min-period-px", type=float, default=8.0, help="smallest grid period searched (default 8 px)"
    )


def _load(path: str) -> np.ndarray:
    import cv2
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:  # 16-bit sensors: keep the range, drop the precision
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def _run(args: argparse.Namespace) -> int:
    import numpy as np

    from tileloc.vision import estimate_px_per_tile

    estimates: dict[str, float | None] = {}
    # A status line for many images (one image is quick; its line would only flicker).
    bar = Progress("calibrate", len(args.images), StatusLine(enabled=args.quiet <= 0 and len(args.images) > 1))
    with bar:
        for path in args.images:
            try:
                img = _load(path)
            except (FileNotFoundError, ValueError) as exc:
                bar.close()
                print(f"tileloc calibrate: {exc}", file=sys.stderr)
                return 2
            estimates[path] = estimate_px_per_tile(img, min_period_px=args.min_period_px)
            bar.advance(detail=path)
    found = [v for v in estimates.values() if v is not None]
    median = float(np.median(found)) if found else None
    spread = float(np.max(found) - np.min(found)) if len(found) > 1 else 0.0
    if args.json:
        print(json.dumps({"px_per_tile": median, "spread_px": spread, "images": estimates}))
    else:
        for path, value in estimates.items():
            print(f"{path}: {'no tile grid found' if value is None else f'{value:.3f} px per tile'}")
        if median is not None:
            print(f"px_per_tile = {median:.3f} (median of {len(found)}, spread {spread:.3f} px)")
            print(f"use: --set camera.px_per_tile={median:.3f}")
    if median is None:
        print("tileloc calibrate: no tile grid found in any image", file=sys.stderr)
        return 1
    return 0


CALIBRATE = Command(
    help="estimate camera px_per_tile from images of the tiled floor (grid period)",
    run=_run,
    add_arguments=_add_arguments,
)
