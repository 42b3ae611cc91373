"""The vision robustness set: random frames of every condition, with their truth (pure).

`sample_case(condition, rng)` draws one frame: pose, floor, effects, the true camera (what renders)
and the camera model given to the observer; `ROBUSTNESS_CONDITIONS` lists the conditions. Tests and
`tileloc bench vision` both use it, so the figures of one are the figures of the other.
Conditions are drawn from small discrete sets of floors so the renderer's texture cache stays
useful; poses cover every heading in [0, 2π) and every offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from tileloc.camera import CameraModel
from tileloc.render import Effects, FloorModel, Pose

ROBUSTNESS_CONDITIONS: tuple[str, ...] = (
    "clean",
    "noise",
    "blur",
    "lighting",
    "grout_thin",
    "grout_thick",
    "light_grout",
    "marble",
    "stains",
    "shadow",
    "jpeg",
    "tilt",
    "distortion_known",
    "distortion_unknown",
    "motion_blur",
    "combined",
)

DEFAULT_CAMERA = CameraModel(width=640, height=480, px_per_tile=103.0)
_DISTORTED = dict(fx=560.0, fy=560.0, dist=(-0.12, 0.03, 0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Case:
    """One frame of the robustness set: render with `render_camera`, observe with `model_camera`."""

    condition: str
    pose: Pose
    floor: FloorModel
    effects: Effects
    render_camera: CameraModel
    model_camera: CameraModel
    extras: dict[str, float] = field(default_factory=dict)


def _floor(
    rng: np.random.Generator,
    px_per_tile: float,
    grout_px: float | None = None,
    light: bool = False,
    marble: bool = False,
    stains: bool = False,
) -> FloorModel:
    grout_px = grout_px if grout_px is not None else float(rng.choice([3.0, 5.0, 8.0]))
    levels = dict(tile_level=120.0, grout_level=215.0) if light else dict(tile_level=175.0, grout_level=75.0)
    return FloorModel.with_grout_px(
        grout_px,
        px_per_tile,
        marble_amplitude=18.0 if marble else 0.0,
        stains_per_tile=0.6 if stains else 0.0,
        dirt_per_tile=3.0 if stains else 0.0,
        seed=int(rng.integers(0, 3)),
        **levels,
    )


def sample_case(condition: str, rng: np.random.Generator, camera: CameraModel = DEFAULT_CAMERA) -> Case:
    """One random frame of robustness condition `condition` (see ROBUSTNESS_CONDITIONS)."""
    if condition not in ROBUSTNESS_CONDITIONS:
        raise ValueError(
            f"unknown robustness condition {condition!r}; known: {', '.join(ROBUSTNESS_CONDITIONS)}"
        )
    s = camera.px_per_tile
    pose = (float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)), float(rng.uniform(0, 2 * math.pi)))
    base_noise = float(rng.uniform(1.0, 3.0))  # every real sensor has some
    fx = Effects(noise_sigma=base_noise)
    floor = _floor(rng, s)
    render_cam = model_cam = camera
    ang = float(rng.uniform(0, 2 * math.pi))
    if condition == "noise":
        fx = replace(fx, noise_sigma=float(rng.uniform(5.0, 20.0)))
    elif condition == "blur":
        fx = replace(fx, blur_sigma_px=float(rng.uniform(0.5, 2.0)))
    elif condition == "lighting":
        fx = replace(
            fx,
            gradient=float(rng.uniform(0.2, 0.6)),
            gradient_angle_rad=ang,
            vignetting=float(rng.uniform(0.2, 0.5)),
        )
    elif condition == "grout_thin":
        floor = _floor(rng, s, grout_px=2.0)
    elif condition == "grout_thick":
        floor = _floor(rng, s, grout_px=15.0)
    elif condition == "light_grout":
        floor = _floor(rng, s, light=True)
    elif condition == "marble":
        floor = _floor(rng, s, marble=True)
    elif condition == "stains":
        floor = _floor(rng, s, stains=True)
    elif condition == "shadow":
        fx = replace(
            fx,
            shadow_fraction=float(rng.uniform(0.1, 0.3)),
            shadow_angle_rad=ang,
            shadow_level=float(rng.uniform(0.3, 0.6)),
            shadow_edge_px=float(rng.uniform(2.0, 20.0)),
        )
    elif condition == "jpeg":
        fx = replace(fx, jpeg_quality=int(rng.integers(25, 75)))
    elif condition == "tilt":
        fx = replace(fx, tilt_rad=math.radians(float(rng.uniform(0.5, 3.0))), tilt_axis_rad=ang)
    elif condition == "distortion_known":
        render_cam = model_cam = replace(camera, **_DISTORTED)  # type: ignore[arg-type]
    elif condition == "distortion_unknown":
        k1 = float(rng.uniform(-0.04, 0.04))
        render_cam = replace(camera, fx=640.0, fy=640.0, dist=(k1, 0.0, 0.0, 0.0, 0.0))
    elif condition == "motion_blur":
        fx = replace(
            fx,
            motion_blur_px=float(rng.uniform(2.0, 10.0)),
            motion_angle_rad=float(rng.choice([0.0, math.pi])) + float(rng.normal(0, 0.1)),
        )
    elif condition == "combined":
        floor = _floor(
            rng,
            s,
            grout_px=float(rng.choice([2.0, 4.0, 8.0, 15.0])),
            light=bool(rng.integers(0, 2)),
            marble=bool(rng.integers(0, 2)),
            stains=bool(rng.integers(0, 2)),
        )
        fx = Effects(
            noise_sigma=float(rng.uniform(2.0, 10.0)),
            blur_sigma_px=float(rng.uniform(0.0, 1.2)),
            gradient=float(rng.uniform(0.0, 0.4)),
            gradient_angle_rad=ang,
            vignetting=float(rng.uniform(0.0, 0.3)),
            shadow_fraction=float(rng.choice([0.0, rng.uniform(0.05, 0.2)])),
            shadow_angle_rad=float(rng.uniform(0, 2 * math.pi)),
            tilt_rad=math.radians(float(rng.uniform(0.0, 1.5))),
            tilt_axis_rad=float(rng.uniform(0, 2 * math.pi)),
            motion_blur_px=float(rng.uniform(0.0, 4.0)),
            jpeg_quality=int(rng.choice([40, 60, 90])),
        )
    return Case(condition, pose, floor, fx, render_cam, model_cam)
