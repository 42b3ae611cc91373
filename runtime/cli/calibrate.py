"""`tileloc calibrate IMAGES...`: px_per_tile from the grid period, without a ruler.
`tileloc calibrate --latency RUN.mcap`: the camera's latency from a recording.
`tileloc calibrate --tilt RUN.mcap`: the camera's tilt from a recording's frames.
`tileloc calibrate --readout RUN.mcap`: a rolling shutter's readout time from a recording's frames.
`tileloc calibrate --intrinsics --pattern 9x6 IMAGE...`: the lens (fx, fy, cx, cy, distortion)
from chessboard photos, `--write FILE` as a ROS camera_info YAML for `camera.intrinsics_file`.

Each image (any format OpenCV reads; colour is converted to grey) gives one estimate
(`tileloc.vision.estimate_px_per_tile`); the command prints each and their median, with the
`--set` line to use it. Take the images with the camera as mounted, straight down, at a few poses.

With `--latency`, the recording's `state/observation` headings (the vision's) are matched against
its `sensors/odometry` turn rates (`tileloc.latency`): record a run that turns often (a
figure of eight, a slalom), at least a minute. The figure is the latency on the odometry's time
line, which is what the localizer needs (`camera.latency_s`); give `camera.latency_tol_s` at least
the frames' jitter plus the fit's own few ms.

With `--tilt`, the vision's fit measures each recorded frame's perspective and `tileloc.tilt`
averages it into the camera's tilt, with a tolerance from batch means. Record with images (the
recording's default every 10th frame is enough), a few minutes over varied headings and places: a
frame's figure also holds its own grout lines' offsets, which only many views average out. Add to
the printed tolerance whatever the mount may move in use (a camera on a sprung bracket).

With `--readout`, each recorded frame taken while the robot moves is unrolled (`Unroll`) with
every readout of a grid, using the odometry's speed and turn rate at the frame, and the vision fits
each; `tileloc.readout` takes the readout whose frames fit best, with a 95 % interval. Record with
images, a run that drives and turns (the default figure of eight, a minute), with
`camera.latency_s` calibrated first (the frame's instant on the odometry's time line).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from tileloc.runtime.cli import Command
from tileloc.runtime.cli.progress import Progress, StatusLine

if TYPE_CHECKING:
    import numpy as np

    from tileloc.intrinsics import Calibration

# OpenCV, NumPy and the vision (numba) load when the command runs, not when `tileloc` builds its
# parser: every `tileloc ...` and every Tab of the shell completion would pay for them.


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="*", metavar="IMAGE", help="images of the tiled floor")
    parser.add_argument(
        "--latency",
        metavar="RUN.mcap",
        default=None,
        help="estimate camera.latency_s from a recording (vision's heading against odometry's turn)",
    )
    parser.add_argument(
        "--tilt",
        metavar="RUN.mcap",
        default=None,
        help="estimate camera.tilt_rad/tilt_axis_rad/tilt_tol_rad from a recording's frames",
    )
    parser.add_argument(
        "--readout",
        metavar="RUN.mcap",
        default=None,
        help="estimate camera.readout_s/readout_tol_s (rolling shutter) from a recording's frames",
    )
    parser.add_argument(
        "--intrinsics",
        action="store_true",
        help="the lens from chessboard IMAGEs (OpenCV calibrateCamera): fx, fy, cx, cy, distortion",
    )
    parser.add_argument(
        "--pattern", default="9x6", help="--intrinsics: the board's inner corners COLSxROWS (default 9x6)"
    )
    parser.add_argument(
        "--square-m", type=float, default=0.025, help="--intrinsics: the board's square size (m)"
    )
    parser.add_argument(
        "--write", metavar="FILE", default=None, help="--intrinsics: write a ROS camera_info YAML"
    )
    parser.add_argument(
        "--live",
        action="store_true",
        help="--intrinsics: views from the running camera (camera/image) instead of IMAGE files",
    )
    parser.add_argument(
        "--views", type=int, default=15, help="--live: stop once this many views cover the frame (default 15)"
    )
    parser.add_argument(
        "--duration", type=float, default=120.0, help="--live: stop after this many seconds (default 120)"
    )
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


def _run_latency(args: argparse.Namespace) -> int:
    import numpy as np

    from tileloc.latency import estimate_latency
    from tileloc.runtime.bridges.recording import read_messages

    wanted = ("state/observation", "sensors/odometry")
    ft: list[int] = []
    fh: list[float] = []
    ot: list[int] = []
    ow: list[float] = []
    try:
        for rec in read_messages(args.latency, wanted):
            msg = rec.msg
            if rec.path == "state/observation":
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


def _run_tilt(args: argparse.Namespace) -> int:
    import math

    import numpy as np

    from tileloc.runtime.bridges.recording import inspect_mcap, key_path, read_messages
    from tileloc.runtime.framework.config import config_from_args
    from tileloc.runtime.framework.models import camera_model, tile_observer
    from tileloc.tilt import MIN_FRAMES, estimate_tilt

    config = config_from_args(args)
    camera = camera_model(config)
    # Never the calibrated tilt itself: the fit must measure the perspective, not assume it.
    observer = tile_observer(config, plain=True)
    tu: list[float] = []
    tv: list[float] = []
    scale: list[float] = []
    counts = {"frames": 0, "unreadable": 0, "mismatch": 0, "bad": 0}
    bar = Progress("calibrate", None, StatusLine(enabled=args.quiet <= 0))
    try:
        with bar:
            info = inspect_mcap(args.tilt)
            keys = {k for k in info.keys if key_path(k) == "camera/image"}
            bar.start(sum(info.keys[k].count for k in keys))
            for rec in read_messages(args.tilt, ("camera/image",), strict=False):
                counts["frames"] += 1
                bar.advance()
                msg = rec.msg
                if msg is None:
                    counts["bad"] += 1
                    continue
                if msg.pixels.shape != (camera.height, camera.width):
                    counts["bad"] += 1
                    continue
                obs = observer.observe(msg.pixels)
                if obs is None:
                    counts["unreadable"] += 1
                    continue
                q = obs.quality
                if obs.mismatch:
                    counts["mismatch"] += 1
                    continue
                tu.append(float(q["perspective_u"]))
                tv.append(float(q["perspective_v"]))
                scale.append(float(q["scale_px_per_tile"]))
    except (OSError, ValueError) as exc:
        print(f"tileloc calibrate: {args.tilt}: {exc}", file=sys.stderr)
        return 2
    fit = estimate_tilt(np.array(tu), np.array(tv), np.array(scale), camera.focal_px[0])
    if fit is None:
        print(
            f"tileloc calibrate: {args.tilt}: {len(tu)} frames measured of {counts['frames']} "
            f"({counts['unreadable']} unreadable, {counts['mismatch']} outside the model, {counts['bad']} bad): "
            f"the tilt needs at least {MIN_FRAMES}; record longer, with images",
            file=sys.stderr,
        )
        return 1
    tilt = fit.tilt
    if args.json:
        print(
            json.dumps(
                {
                    "tilt_rad": tilt.tilt_rad,
                    "tilt_axis_rad": tilt.axis_rad,
                    "tilt_tol_rad": tilt.tol_rad,
                    "se_rad": fit.se_rad,
                    "frame_rms_rad": fit.frame_rms_rad,
                    "frames": fit.n,
                    "counts": counts,
                }
            )
        )
    else:
        print(
            f"tilt = {math.degrees(tilt.tilt_rad):.3f}° about the image axis at "
            f"{math.degrees(tilt.axis_rad):.1f}°, ± {math.degrees(tilt.tol_rad):.3f}° "
            f"(frames {fit.n} of {counts['frames']}, one frame's spread {math.degrees(fit.frame_rms_rad):.3f}°)"
        )
        print(
            f"use: --set camera.tilt_rad={tilt.tilt_rad:.5f} --set camera.tilt_axis_rad={tilt.axis_rad:.4f} "
            f"--set camera.tilt_tol_rad={tilt.tol_rad:.5f}"
        )
    return 0


def _run_readout(args: argparse.Namespace) -> int:
    import numpy as np

    from tileloc.readout import MIN_FRAMES, ReadoutGrid, estimate_readout, frame_misfit, is_moving
    from tileloc.runtime.bridges.recording import inspect_mcap, key_path, read_messages
    from tileloc.runtime.framework.config import config_from_args
    from tileloc.runtime.framework.models import camera_model, tile_observer
    from tileloc.vision import warmup as vision_kernels

    config = config_from_args(args)
    camera = camera_model(config)
    observer = tile_observer(config)
    grid = ReadoutGrid(camera, config.camera.fps)
    size_m = config.tiles.size_m
    counts = {"frames": 0, "moving": 0, "unreadable": 0, "bad": 0, "outside_odometry": 0}
    rows: list[list[float]] = []
    bar = Progress("calibrate", None, StatusLine(enabled=args.quiet <= 0))
    try:
        with bar:
            info = inspect_mcap(args.readout)
            n_images = sum(v.count for k, v in info.keys.items() if key_path(k) == "camera/image")
            if not n_images:
                bar.close()
                print(
                    f"tileloc calibrate: {args.readout}: no camera/image frames in the recording: "
                    "record with images (`tileloc record --image-every N`, `tileloc sim --record-images-every N`)",
                    file=sys.stderr,
                )
                return 1
            odo = [(r.msg.stamp_ns, r.msg.speed_m_s, r.msg.turn_rate_rad_s)
                   for r in read_messages(args.readout, ("sensors/odometry",), strict=False) if r.msg is not None]  # fmt: skip
            if len(odo) < 2:
                bar.close()
                print(
                    f"tileloc calibrate: {args.readout}: no sensors/odometry in the recording: the unroll "
                    "needs the speed and turn rate at each frame",
                    file=sys.stderr,
                )
                return 1
            ot, ov, ow = (np.array(a) for a in zip(*sorted(odo), strict=True))
            latency_ns = config.camera.latency_s * 1e9
            if vision_kernels.cache_is_cold():  # said, not a status line stuck at frame 1
                bar.line.note(
                    f"tileloc calibrate: compiling the vision's kernels, once, ~{vision_kernels.COMPILE_ESTIMATE_S} s"
                )
            bar.start(n_images)
            for rec in read_messages(args.readout, ("camera/image",), strict=False):
                counts["frames"] += 1
                bar.advance()
                msg = rec.msg
                if msg is None or msg.pixels.shape != (camera.height, camera.width):
                    counts["bad"] += 1
                    continue
                t_ns = msg.stamp_ns - latency_ns
                if not ot[0] <= t_ns <= ot[-1]:
                    counts["outside_odometry"] += 1
                    continue
                speed_m_s, turn = float(np.interp(t_ns, ot, ov)), float(np.interp(t_ns, ot, ow))
                if not is_moving(speed_m_s, turn):
                    continue
                counts["moving"] += 1
                row = []
                for img in grid.frames(msg.pixels, speed_m_s / size_m, turn):
                    obs = observer.observe(img)
                    q = None if obs is None else obs.quality
                    row.append(math.nan if q is None else frame_misfit(q["residual_tiles"], q["scale_split"]))
                if all(math.isnan(x) for x in row):
                    counts["unreadable"] += 1
                rows.append(row)
    except (OSError, ValueError) as exc:
        print(f"tileloc calibrate: {args.readout}: {exc}", file=sys.stderr)
        return 2
    fit = estimate_readout(grid.grid_s, np.array(rows).reshape(len(rows), grid.grid_s.size))
    if fit is None:
        why = (
            "the robot never moved: record a run that drives (and turns)"
            if not counts["moving"]
            else f"the readout needs at least {MIN_FRAMES} readable ones: record longer, or more images"
        )
        print(
            f"tileloc calibrate: {args.readout}: {counts['moving']} moving frames of {counts['frames']} "
            f"({counts['unreadable']} unreadable, {counts['bad']} bad, {counts['outside_odometry']} outside the "
            f"odometry): {why}",
            file=sys.stderr,
        )
        return 1
    # The model's readout runs from the top row (camera.readout_s ≥ 0). An interval that holds 0 is
    # a global shutter's, whose frames the localizer then need not unroll; one below 0, a sensor
    # read from the bottom row (an image turned over), which the model cannot take.
    global_shutter = fit.low_s <= 0.0 <= fit.high_s
    readout_s = 0.0 if global_shutter else max(fit.readout_s, 0.0)
    tol_s = max(fit.high_s, 0.0) if global_shutter else fit.tol_s
    if args.json:
        print(
            json.dumps(
                {
                    "readout_s": readout_s,
                    "readout_tol_s": tol_s,
                    "global_shutter": global_shutter,
                    "estimate_s": fit.readout_s,
                    "low_s": fit.low_s,
                    "high_s": fit.high_s,
                    "se_s": fit.se_s,
                    "frames": fit.n,
                    "counts": counts,
                }
            )
        )
    else:
        print(
            f"readout = {fit.readout_s * 1e3:.1f} ms, 95 % interval {fit.low_s * 1e3:.1f} … {fit.high_s * 1e3:.1f} ms "
            f"(frames {fit.n} of {counts['moving']} moving, {counts['frames']} recorded)"
        )
        if fit.high_s < 0:
            print(
                "warning: the rows are read from the bottom up (or the image is turned over): camera.readout_s "
                "counts from the top row; turn the image (camera.mount_yaw_rad) or the sensor's readout"
            )
        elif global_shutter:
            print("a global shutter (readout 0) is within the interval")
        print(f"use: --set camera.readout_s={readout_s:.4f} --set camera.readout_tol_s={tol_s:.4f}")
    return 0


def _print_calibration(cal: Calibration, args: argparse.Namespace) -> None:
    i = cal.intrinsics
    if args.json:
        out = {
            "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy, "dist": list(i.dist),
            "rms_px": cal.rms_px, "images_used": len(cal.used), "width": i.width, "height": i.height,
            "residual_px": cal.residual_px, "unusable": cal.unusable,
            "missing_coverage": cal.missing_coverage, "warnings": cal.warnings,
        }  # fmt: skip
        print(json.dumps(out))
        return
    for name in cal.unusable:
        print(f"{name}: no complete {args.pattern} board found (skipped)")
    for name, res in cal.residual_px.items():
        print(f"{name}: residual {res:.3f} px")
    print(f"image {i.width}x{i.height}, {len(cal.used)} views used, reprojection rms {cal.rms_px:.3f} px")
    print(f"fx {i.fx:.2f}  fy {i.fy:.2f}  cx {i.cx:.2f}  cy {i.cy:.2f} px")
    print("dist (k1, k2, p1, p2, k3) " + ", ".join(f"{d:.5f}" for d in i.dist))
    grid = "  ".join("".join("#" if n else "." for n in row) for row in cal.coverage)
    missing = ", ".join(cal.missing_coverage) or "none"
    print(f"coverage (3x3, rows top to bottom; # = corners seen): {grid}   missing: {missing}")
    for w in cal.warnings:
        print(f"warning: {w}")


def _run_intrinsics(args: argparse.Namespace) -> int:
    from tileloc.intrinsics import calibrate_intrinsics, parse_pattern

    try:
        pattern = parse_pattern(args.pattern)
    except ValueError as exc:
        print(f"tileloc calibrate: {exc}", file=sys.stderr)
        return 2
    if args.live:
        from tileloc.runtime.cli.calibrate_live import run_live

        return run_live(args, pattern, _print_calibration, _write_camera_info)
    if not args.images:
        print("tileloc calibrate --intrinsics: give chessboard images (or --live)", file=sys.stderr)
        return 2
    try:
        views = {path: _load(path) for path in args.images}
        cal = calibrate_intrinsics(views, pattern, args.square_m)
    except (FileNotFoundError, ValueError) as exc:
        print(f"tileloc calibrate: {exc}", file=sys.stderr)
        return 1
    _print_calibration(cal, args)
    if args.write:
        _write_camera_info(cal, args.write, quiet=args.json)
    return 0


def _write_camera_info(cal: Calibration, path: str, quiet: bool = False) -> None:
    import yaml

    from tileloc.intrinsics import camera_info_dict

    Path(path).write_text(yaml.safe_dump(camera_info_dict(cal.intrinsics), sort_keys=False))
    if not quiet:
        print(f"wrote {path}; use: --set camera.intrinsics_file={path}")


def _run(args: argparse.Namespace) -> int:
    if sum(bool(x) for x in (args.latency, args.tilt, args.readout)) > 1:
        print(
            "tileloc calibrate: --latency, --tilt and --readout are separate runs: give one", file=sys.stderr
        )
        return 2
    if args.intrinsics:
        return _run_intrinsics(args)
    if args.latency:
        return _run_latency(args)
    if args.tilt:
        return _run_tilt(args)
    if args.readout:
        return _run_readout(args)
    if not args.images:
        print(
            "tileloc calibrate: give images of the floor, --latency RUN.mcap, --tilt RUN.mcap or --readout RUN.mcap",
            file=sys.stderr,
        )
        return 2
    import numpy as np

    from tileloc.vision import estimate_px_per_tile

    estimates: dict[str, float | None] = {}
    # A status line for many images (one image is quick; its line would only flicker).
    bar = Progress(
        "calibrate", len(args.images), StatusLine(enabled=args.quiet <= 0 and len(args.images) > 1)
    )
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
    help="estimate camera px_per_tile from images of the floor, or camera latency, tilt or readout from a recording",
    run=_run,
    add_arguments=_add_arguments,
)
