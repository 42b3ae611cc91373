"""`tileloc bench vision`: speed, accuracy, acceptance and bound honesty of the vision.

Both methods run on the same frames: the robustness set of `tileloc.robustness.sample_case` (every
condition, every heading, every offset) on a fixed seed, 640×480 (the texel floor 256×384), observed
at the default tolerances (robustness.DEFAULT_*). Timing is of `observe()` alone,
on one core (cv2.setNumThreads(1)); rendering is not timed. Errors are modulo the symmetries
(`tileloc.vision.component_errors`), position in pixels (tile units × px_per_tile), heading in
degrees (the position error is the Euclidean norm of both components). A bound violation is a
frame where any component of the true error exceeds its bound. Each frame is timed as the best of
3 runs, for both methods alike, so that a busy machine does not pass for a slow method.
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import cv2
import numpy as np

from tileloc.camera import CameraModel, CameraTilt
from tileloc.geometry import canonicalize
from tileloc.render import render
from tileloc.robustness import (
    IDEAL_CONDITIONS,
    ROBUSTNESS_CONDITIONS,
    ModelTolerances,
    sample_case,
)
from tileloc.runtime.cli.bench import Bench, progress_of
from tileloc.runtime.cli.progress import Progress
from tileloc.runtime.framework.config import config_from_args
from tileloc.runtime.framework.models import model_tolerances
from tileloc.vision import Observation, TileObserver, component_errors

_REPEATS = 3


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=150, help="primary: frames per condition (default 150)")
    parser.add_argument(
        "--hough-frames", type=int, default=15, help="hough: frames per condition (it is much slower)"
    )
    parser.add_argument(
        "--real",
        action="store_true",
        help="also the real photographs of tests/data/real (per class and degradation)",
    )


def _timed_observe(observer: TileObserver, img: np.ndarray) -> tuple[Observation | None, float]:
    """The observation of `img` and the best of _REPEATS timings of it (s): the machine may be
    shared, and contention only ever adds time (as timeit does)."""
    best = math.inf
    obs = None
    for _ in range(_REPEATS):
        t0 = time.perf_counter()
        obs = observer.observe(img)
        best = min(best, time.perf_counter() - t0)
    return obs, best


def _summary(rows: list[dict[str, Any]], times_s: list[float], frames: int) -> dict[str, Any]:
    # A flagged frame (obs.mismatch) is an outlier to the localizer: its bound is not
    # promised, so violations count the unflagged ones only. The flags' precision is the share
    # of flagged frames whose world is truly outside the tolerances.
    flagged = [r for r in rows if r["accepted"] and r["flagged"]]
    accepted = [r for r in rows if r["accepted"] and not r["flagged"]]
    ideal = [t for t, r in zip(times_s, rows, strict=True) if r["condition"] in IDEAL_CONDITIONS]
    out: dict[str, Any] = {
        "frames": frames,
        "median_ms": 1e3 * float(np.median(times_s)),
        "median_ms_ideal_conditions": 1e3 * float(np.median(ideal)) if ideal else float("nan"),
        "p99_ms": 1e3 * float(np.percentile(times_s, 99)),
        "acceptance": (len(accepted) + len(flagged)) / max(frames, 1),
        "flagged": len(flagged),
        "flag_precision": sum(r["outside"] for r in flagged) / len(flagged) if flagged else float("nan"),
        "outside_frames": sum(r["outside"] for r in rows),
    }
    if not accepted:
        return out | {"bound_violation_rate": float("nan")}
    pos = np.array([r["pos_err_px"] for r in accepted])
    head = np.array([r["heading_err_deg"] for r in accepted])
    bpos = np.array([r["bound_pos_px"] for r in accepted])
    bhead = np.array([r["bound_heading_deg"] for r in accepted])
    viol = np.array([r["violation"] for r in accepted])
    out["bound_violations_outside_tolerances"] = int(sum(r["violation"] and r["outside"] for r in accepted))
    out |= {
        "median_pos_err_px": float(np.median(pos)),
        "p99_pos_err_px": float(np.percentile(pos, 99)),
        "max_pos_err_px": float(pos.max()),
        "median_heading_err_deg": float(np.median(head)),
        "p99_heading_err_deg": float(np.percentile(head, 99)),
        "bound_violation_rate": float(viol.mean()),
        "bound_violations": int(viol.sum()),
        "median_bound_pos_px": float(np.median(bpos)),
        "p99_bound_pos_px": float(np.percentile(bpos, 99)),
        "median_bound_heading_deg": float(np.median(bhead)),
    }
    per: dict[str, Any] = {}
    for cond in ROBUSTNESS_CONDITIONS:
        sel = [r for r in rows if r["condition"] == cond]
        acc = [r for r in sel if r["accepted"] and not r["flagged"]]
        if not sel:
            continue
        per[cond] = {
            "acceptance": len(acc) / len(sel),
            "flagged": sum(bool(r.get("flagged")) for r in sel),
            "median_pos_err_px": float(np.median([r["pos_err_px"] for r in acc])) if acc else float("nan"),
            "violations": int(sum(r["violation"] for r in acc)),
        }
    out["per_condition"] = per
    return out


def _measure(
    method: str, per_condition: int, seed: int, tol: ModelTolerances, progress: Progress | None = None
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    observers: dict[tuple[CameraModel, CameraTilt | None], TileObserver] = {}
    rows: list[dict[str, Any]] = []
    times: list[float] = []
    for cond in ROBUSTNESS_CONDITIONS:
        for _ in range(per_condition):
            case = sample_case(cond, rng, tol)
            img = render(case.pose, case.render_camera, case.floor, case.effects, rng)
            obs_ = observers.get((case.model_camera, case.model_tilt))
            if obs_ is None:
                obs_ = observers[(case.model_camera, case.model_tilt)] = TileObserver(
                    case.model_camera,
                    method=method,
                    line_tol_tiles=tol.line_tol_tiles,
                    scale_tol=tol.scale_tol,
                    tilt=case.model_tilt,
                )
                obs_.observe(img)  # warm-up (first-call allocations are not the steady state)
            obs, best = _timed_observe(obs_, img)
            times.append(best)
            row: dict[str, Any] = {
                "condition": cond,
                "accepted": obs is not None,
                "outside": case.outside_tolerances(),
                "flagged": bool(obs is not None and obs.mismatch),
            }
            if obs is not None:
                s = case.render_camera.px_per_tile  # errors in the true image's pixels
                e = component_errors(obs.y, canonicalize(case.pose))
                row |= {
                    "pos_err_px": math.hypot(e[0], e[1]) * s,
                    "heading_err_deg": abs(math.degrees(e[2])),
                    "bound_pos_px": max(obs.bound[0], obs.bound[1]) * s,
                    "bound_heading_deg": math.degrees(obs.bound[2]),
                    "violation": bool(
                        abs(e[0]) > obs.bound[0] or abs(e[1]) > obs.bound[1] or abs(e[2]) > obs.bound[2]
                    ),
                }
            rows.append(row)
        if progress is not None:
            progress.advance(detail=f"{method}: {cond}")
    return _summary(rows, times, len(rows))


def _measure_real() -> dict[str, Any]:
    """The real corpus (tileloc.sim.real_corpus): per view class and degradation, how many frames
    were read, flagged (Observation.mismatch) and unreadable (with the vision's reasons), the silent
    violations (read, not flagged, an error beyond its bound plus the truth's own tolerance, and
    how many are beyond the bound alone), the error/bound ratio's percentiles (the error against
    the truth as it is) and ms per frame (best of _REPEATS)."""
    from tileloc.sim.real_corpus import DEGRADATIONS, load_views
    from tileloc.sim.real_corpus import degrade as degrade_view

    views = load_views()
    observers: dict[CameraModel, TileObserver] = {}
    out: dict[str, Any] = {}
    for kind in ("rectified", "raw", "grid"):
        sel = [(i, v) for i, v in enumerate(views) if v.kind == kind]
        for deg in DEGRADATIONS:
            read = flagged = violations = beyond_plain = 0
            reasons: dict[str, int] = {}
            appearances: dict[str, int] = {}
            ratios: list[float] = []
            times: list[float] = []
            for i, v in sel:
                img = degrade_view(v.gray, deg, seed=i)
                obs_ = observers.get(v.camera)
                if obs_ is None:
                    obs_ = observers[v.camera] = TileObserver(v.camera)
                    obs_.observe(img)
                obs, best = _timed_observe(obs_, img)
                times.append(best)
                if obs is None:
                    reasons[obs_.unreadable_reason] = reasons.get(obs_.unreadable_reason, 0) + 1
                    continue
                app = str(obs.quality.get("appearance", ""))
                appearances[app] = appearances.get(app, 0) + 1
                if obs.mismatch:
                    flagged += 1
                    continue
                read += 1
                e = component_errors(obs.y, v.y_true)
                tol = v.truth_tol_tiles
                ratio = max(
                    max(abs(e[0]) - tol, 0.0) / obs.bound[0],
                    max(abs(e[1]) - tol, 0.0) / obs.bound[1],
                    max(abs(e[2]) - v.truth_tol_rad, 0.0) / obs.bound[2],
                )
                plain = max(abs(e[j]) / obs.bound[j] for j in range(3))
                ratios.append(plain)
                beyond_plain += plain > 1.0
                violations += ratio > 1.0
            pct = np.percentile(ratios, [50, 95, 100]).tolist() if ratios else [math.nan] * 3
            out[f"{kind}/{deg}"] = {
                "frames": len(sel),
                "read": read,
                "flagged": flagged,
                "unreadable": len(sel) - read - flagged,
                "unreadable_reasons": reasons,
                "appearances": appearances,
                "silent_violations": int(violations),
                "beyond_bound_before_truth_tol": int(beyond_plain),
                "error_bound_ratio_p50": pct[0],
                "error_bound_ratio_p95": pct[1],
                "error_bound_ratio_max": pct[2],
                "median_ms": 1e3 * float(np.median(times)) if times else math.nan,
            }
    return out


def _run(args: argparse.Namespace) -> dict[str, Any]:
    cv2.setNumThreads(1)
    frames = 8 if args.quick else args.frames
    hough_frames = 3 if args.quick else args.hough_frames
    progress = progress_of(args)
    progress.total = 2 * len(ROBUSTNESS_CONDITIONS)
    # The set is drawn around the config's tolerances (tiles.*, camera.scale_tol; --set changes them).
    tol = model_tolerances(config_from_args(args))
    primary = _measure("primary", frames, args.seed, tol, progress)
    hough = _measure("hough", hough_frames, args.seed, tol, progress)
    real = {"real": _measure_real()} if getattr(args, "real", False) else {}
    return real | {
        "primary": primary,
        "hough": hough,
        "speed_ratio": hough["median_ms"] / primary["median_ms"],
        "seed": args.seed,
        "image": "640x480",
        "conditions": list(ROBUSTNESS_CONDITIONS),
    }


BENCH = Bench(
    help="vision: ms/frame, errors, acceptance and bound violations, primary vs hough",
    run=_run,
    add_arguments=_add_arguments,
    uses_config=True,
)
