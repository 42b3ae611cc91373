"""`tileloc sim` and `tileloc eval` (entry points of the `tileloc.commands` group)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from tileloc.runtime.cli import Command

# OpenCV's own thread pool (its pthreads backend, the one opencv-python ships) reads this once, when
# cv2 loads: how many times a worker thread polls for the next parallel loop before it sleeps.
_OPENCV_SPIN = ("OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER", "1000000")


def spin_opencv_workers() -> bool:
    """Keep OpenCV's worker thread polling between parallel loops: for `--fast`, before cv2 loads.

    The lockstep runs every node on one thread, so OpenCV's second thread is idle between two of
    its calls (the render's warp, the vision's) and had fallen asleep by the next one; waking it
    cost more than the polling does (docs/performance.md). Only the fast mode, which has the machine to itself: in real
    time the nodes share the cores and run one OpenCV thread each (one_opencv_thread). False, and
    nothing done, when cv2 was already loaded; the setting is not passed on to child processes.
    """
    if "cv2" in sys.modules:
        return False
    name, value = _OPENCV_SPIN
    added = name not in os.environ
    os.environ.setdefault(name, value)
    import cv2  # noqa: F401  (the pool reads the setting now)

    if added:
        del os.environ[name]
    return True


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fast", action="store_true", help="lockstep: one process, simulated clock, deterministic"
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="NAME|FILE",
        help="preset (default, seed, harsh) or YAML file (default: default)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="seconds to run (--fast: default sim.duration_s; real time: until Ctrl-C)",
    )
    p.add_argument("--seed", type=int, default=None, help="random seed (sim.seed)")
    p.add_argument("--record", default=None, metavar="FILE.mcap", help="record every key, truth included")
    p.add_argument(
        "--record-images-every",
        type=int,
        default=10,
        metavar="N",
        help="keep every Nth camera frame in the recording (1: all, 0: none; default 10, i.e. 3 fps at "
        "30 fps: a PNG frame is ~200 kB, all frames of 600 s would be ~3.5 GB)",
    )
    p.add_argument(
        "--record-image-format",
        choices=["png", "jpeg", "raw"],
        default="png",
        help="png: lossless (default); jpeg: ~10x smaller, lossy; raw: no encoding cost, largest",
    )
    p.add_argument("--sensors", choices=["can", "direct"], default=None, help="override sim.sensors")
    p.add_argument(
        "--no-router",
        action="store_true",
        help="real time: connect to a running router (`tileloc router`, at zenoh.connect) instead of hosting one",
    )
    p.add_argument("--json", action="store_true", help="print the run's metrics as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def fast_figures(
    config: Any, record: str | None = None, *, names: list[Any] | None = None, **run_kwargs: Any
) -> tuple[dict[str, Any], Any, Any]:
    """One `tileloc sim --fast` run: (its figures as `--json` prints them, the FastResult, its
    scored frames `eval.frames`). `tileloc sweep` runs exactly this, so a sweep's row and the
    rerun command it gives agree figure for figure.
    """
    from tileloc.sim import eval as ev
    from tileloc.sim.run import run_fast

    log = ev.Log()
    result = run_fast(config, record, tap=log.tap, names=names, **run_kwargs)
    scored = ev.frames(log)
    figures: dict[str, Any] = ev.metrics(log, scored=scored)
    figures["real_time_factor"] = round(result.real_time_factor, 2)
    figures["nodes"] = ",".join(result.nodes)
    loc = result.health.get("localizer")
    if loc is not None:
        # What the robot itself says about the model (health), beside what the truth says.
        figures["localizer_status"] = loc.status
        for key in ("model_mismatch", "model_mismatch_last", "compass_bias_rad", "compass", "period_m"):
            if key in loc.detail:
                figures[key] = loc.detail[key]
    return figures, result, scored


def _run_sim(args: argparse.Namespace) -> int:
    if args.fast:
        spin_opencv_workers()
    from tileloc.sim import eval as ev
    from tileloc.sim.run import node_set, print_progress, run_realtime
    from tileloc.sim.scenario import sim_config

    overrides = list(args.overrides or [])
    if args.sensors:
        overrides.append(f"sim.sensors={args.sensors}")
    config = sim_config(
        args.scenario or "default", args.config, overrides, duration_s=args.duration, seed=args.seed
    )
    names, notes = node_set(config)
    for note in notes:
        print(f"tileloc sim: {note}", file=sys.stderr)
    from tileloc.sim.model_check import outside_model

    outside = outside_model(config)
    for note in outside:
        print(f"tileloc sim: the world is outside the model: {note}", file=sys.stderr)
    progress = None if args.quiet else print_progress
    rec_kwargs: dict[str, Any] = {
        "image_every": args.record_images_every,
        "image_format": args.record_image_format,
    }
    if args.fast:
        figures, _result, _frames = fast_figures(
            config, args.record, progress=progress, names=names, **rec_kwargs
        )
    else:
        # Real time is interactive: without --duration it runs until Ctrl-C.
        rc = run_realtime(
            config,
            args.record,
            progress=progress,
            verbose=args.verbose,
            names=names,
            duration_s=args.duration,
            router=not args.no_router,
            **rec_kwargs,
        )
        if rc:
            return rc
        if not args.record:
            return 0
        figures = ev.metrics(ev.load_log(args.record))
        figures["nodes"] = ",".join(names)
    figures["scenario"] = config.sim.scenario
    figures["seed"] = config.sim.seed
    figures["world_outside_model"] = outside
    print(json.dumps(figures) if args.json else ev.format_table(figures))
    return 0


SIM = Command(
    help="simulate the robot on a tiled floor (real time over Zenoh, or --fast lockstep)",
    run=_run_sim,
    add_arguments=_sim_args,
    description=(
        "Run the simulated Saturn with the real nodes (sim, can, localizer, controller). Real time: every "
        "node its own process over Zenoh. --fast: the same handlers in one process on a simulated clock, "
        "deterministic for a seed. Prints the accuracy figures at the end (real time: with --record)."
    ),
)


def _eval_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE.mcap", help="a recording with sim/truth and state/estimate")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="OUT.png", default=None, help="draw path, truth, boxes and errors")


def _run_eval(args: argparse.Namespace) -> int:
    from tileloc.sim import eval as ev

    try:
        log = ev.load_log(args.file)
    except (OSError, ValueError) as exc:
        print(f"tileloc eval: cannot read {args.file}: {exc}", file=sys.stderr)
        return 2
    if not log.truth:
        print(f"tileloc eval: {args.file} has no sim/truth: nothing to compare against", file=sys.stderr)
        return 2
    figures = ev.metrics(log)
    print(json.dumps(figures) if args.json else ev.format_table(figures))
    if args.plot:
        ev.plot(log, args.plot)
    return 0


EVAL = Command(
    help="accuracy of a recorded sim run against ground truth", run=_run_eval, add_arguments=_eval_args
)
