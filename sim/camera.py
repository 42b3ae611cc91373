"""The sim camera: config → the vision issue's CameraModel and the renderer's floor and effects.

There is one renderer in the project (tileloc.render); this module only translates config
(metres, tiles.*, camera.*, sim.camera.*) into its terms (tile units, FloorModel, Effects) and
adds what depends on the motion: motion blur along the direction of travel.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tileloc.floor import FloorSpec
from tileloc.render import Effects, FloorModel, FloorRenderer, renderer_for
from tileloc.runtime.config import Config
from tileloc.runtime.models import camera_model  # the same camera the localizer assumes


def floor_spec(config: Config) -> FloorSpec:
    """The floor the sim lays, from tiles.* (the world's own keys, when there are any, go here)."""
    t = config.tiles
    if not 0.0 < t.grout_m / t.size_m < 0.5:
        raise ValueError(f"tiles.grout_m={t.grout_m} must be in (0, tiles.size_m/2) for the sim floor")
    return FloorSpec(
        size_m=t.size_m,
        grout_m=t.grout_m,
        grout_dark=t.grout_dark,
        texture=t.texture,
        stains=t.stains,
        seed=config.sim.seed,
    )


def floor_model(config: Config) -> FloorModel:
    return floor_spec(config).model()


def base_effects(config: Config) -> Effects:
    c, s = config.camera, config.sim.camera
    return Effects(
        noise_sigma=c.noise_std,
        blur_sigma_px=c.blur_px,
        gradient=s.gradient,
        vignetting=s.vignetting,
        shadow_fraction=s.shadow_fraction,
        shadow_level=s.shadow_level,
        exposure=s.exposure,
        jpeg_quality=s.jpeg_quality,
    )


class SimCamera:
    """Renders frames from true poses (metres) with the config's floor and effects."""

    def __init__(self, config: Config, rng: np.random.Generator) -> None:
        self.size_m = config.tiles.size_m
        self.model = camera_model(config)
        self.floor = floor_model(config)
        self.effects = base_effects(config)
        self.exposure_time_s = config.sim.camera.exposure_time_s
        self.renderer: FloorRenderer = renderer_for(self.model, self.floor)
        self._rng = rng

    def render(self, x_m: float, y_m: float, heading_rad: float, speed_m_s: float = 0.0) -> np.ndarray:
        """HxW uint8 frame seen from the pose; `speed_m_s` (signed) sets the motion blur."""
        fx = self.effects
        blur_px = abs(speed_m_s) * self.exposure_time_s / self.size_m * self.model.px_per_tile
        if blur_px > 1.0:
            fx = replace(fx, motion_blur_px=blur_px, motion_angle_rad=0.0 if speed_m_s >= 0 else np.pi)
        pose = (x_m / self.size_m, y_m / self.size_m, heading_rad)
        return self.renderer.render(pose, fx, self._rng, defocus_in_texture=True)
