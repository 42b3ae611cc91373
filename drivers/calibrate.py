"""`tileloc calibrate IMAGES...`: px_per_tile from the grid period, without a ruler.
`tileloc calibrate --latency RUN.mcap`: the camera's latency from a recording.

Each image (any format OpenCV reads; colour is converted to grey) gives one estimate
(`tileloc.vision.estimate_px_per_tile`); the command prints each and their median, with the
`--set` line to use it. Take the images with the camera as mounted, straight down, at a few poses.

With `--latency`, the recording's `state/observation` headings (the vision's) are matched against
its `sensors/odometry` turn rates (`tileloc.latency`): record a run that turns often (a
figure of eight, a slalom), at least a minute. The figure is the latency on the odometry's time
line, which is what the localizer needs (`camera.latency_s`); give `camera.latency_tol_s` at least
the frames' jitter plus the fit's own few ms.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from tileloc.runtime.cli import Command
from tileloc.vision import estimate_px_per_tile


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="*", metavar="IMAGE", help="images of the tiled floor")
    parser.add_argument(
        "--latency",
        metavar="RUN.mcap",
        default=None,
        help="estimate camera.latency_s from a recording (vision's heading against odometry's turn)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument(
        "--min-period-px", type=float, default=8.0, help="smallest grid period searched (default 8 px)"
    )


def _load(path: str) -> np.ndarray:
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


def _run_latency(args: argparse.Namespace) -> int:
    from tileloc.latency import estimate_latency
    from tileloc.runtime.keys import message_type
    from tileloc.runtime.messages import decode
    from tileloc.runtime.recording import key_path, read_mcap

    wanted = ("state/observation", "sensors/odometry")
    ft: list[int] = []
    fh: list[float] = []
    ot: list[int] = []
    ow: list[float] = []
    try:
        for rec in read_mcap(args.latency, images=False):
            p = key_path(rec.key)
            if p not in wanted:
                continue
            msg = decode(rec.payload, message_type(p))
            if p == "state/observation":
                ft.append(msg.stamp_ns)
                fh.append(msg.y[2])
            else:
                ot.append(msg.stamp_ns)
                ow.append(msg.turn_rate_rad_s)
    except (OSError, ValueError) as exc:
        print(f"tileloc calibrate: {args.latency}: {exc}", file=sys.stderr)
        return 2
    fit = estimate_latency(np.array(ft), np.array(fh), np.array(ot), np.array(ow))
    if fit is None:
        print(
            f"tileloc calibrate: {args.latency}: too few observations ({len(ft)}) or odometry samples "
            f"({len(ot)}), or the robot never turned: record a run that turns",
            file=sys.stderr,
        )
        return 1
    if args.json:
        print(
            json.dumps(
                {
                    "latency_s": fit.latency_s,
                    "turn_scale": fit.scale,
                    "rms_rad": fit.rms_rad,
                    "windows": fit.n,
                }
            )
        )
    else:
        print(
            f"latency = {fit.latency_s * 1e3:.1f} ms (frames {len(ft)}, windows {fit.n}, "
            f"odometry turn scale {fit.scale:.3f}, residual {fit.rms_rad * 1e3:.2f} mrad)"
        )
        print(f"use: --set camera.latency_s={fit.latency_s:.4f}")
    return 0


def _run(args: argparse.Namespace) -> int:
    if args.latency:
        return _run_latency(args)
    if not args.images:
        print("tileloc calibrate: give images of the floor, or --latency RUN.mcap", file=sys.stderr)
        return 2
    estimates: dict[str, float | None] = {}
    for path in args.images:
        try:
            img = _load(path)
        except (FileNotFoundError, ValueError) as exc:
            print(f"tileloc calibrate: {exc}", file=sys.stderr)
            return 2
        estimates[path] = estimate_px_per_tile(img, min_period_px=args.min_period_px)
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
    help="estimate camera px_per_tile from images of the floor, or camera latency from a recording",
    run=_run,
    add_arguments=_add_arguments,
)
