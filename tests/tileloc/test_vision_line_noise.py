"""The bound counts a floor's line offsets once: through G·ε, not again in the fit's noise.

On a laid floor (every grout line up to `line_offset_m` off the lattice) the fit's residuals hold
the offsets as well as the noise; the bound's K·se used to scale with both, on top of G·ε for the
same offsets. Its noise is now the residuals less what offsets within ε can explain, or the blocks'
spread within their own fold band (a band holds one line), whichever is larger.
"""

from __future__ import annotations

import math

import numpy as np

from tileloc.camera import CameraModel
from tileloc.floor import FloorSpec
from tileloc.geometry import canonicalize
from tileloc.render import Effects, FloorModel, render
from tileloc.vision import TileObserver, component_errors

CAM = CameraModel(width=640, height=480, px_per_tile=120.0)
SIZE_M = 0.166


def _poses(seed: int, n: int) -> list[tuple[float, float, float]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(0, 2 * math.pi)) for _ in range(n)]


def _errors(obs: object, pose: tuple[float, float, float]) -> tuple[float, float, float]:
    return component_errors(obs.y, canonicalize(pose))  # type: ignore[attr-defined]


def test_on_a_laid_floor_the_bound_is_narrower_than_the_fits_noise_would_make_it_and_still_encloses() -> None:
    spec = FloorSpec(size_m=SIZE_M, grout_m=0.004, texture="marble", line_offset_m=0.001, seed=3)
    eps = 0.0012 / (SIZE_M - 0.0001)
    observer = TileObserver(CAM, line_tol_tiles=eps)
    rng = np.random.default_rng(4)
    factors, widths, old_widths = [], [], []
    for pose in _poses(5, 16):
        obs = observer.observe(
            render(pose, CAM, spec.model(), Effects(noise_sigma=3.0, blur_sigma_px=0.7), rng)
        )
        assert obs is not None
        e = _errors(obs, pose)
        assert all(abs(e[i]) <= obs.bound[i] for i in range(3))
        f = float(obs.quality["noise_factor"])
        assert 0.0 < f <= 1.0
        factors.append(f)
        # What the bound was with the noise taken from every residual (offsets included); summed
        # over both axes, which a quarter turn of the view swaps.
        se = float(obs.quality["se1_tiles"]) + float(obs.quality["se2_tiles"])
        widths.append(obs.bound[0] + obs.bound[1])
        old_widths.append(widths[-1] + 8.0 * se * (1.0 - f))
    # Where the view's offsets happen to be large they are most of the residuals (up to 1 mm
    # against a pixel noise of ~0.1 mm a block): those frames had the widest bounds. (A view with a
    # family in few fold bands is refolded mid-tile, whose bands may leave the factor at 1.)
    assert sum(f < 0.8 for f in factors) >= len(factors) // 3, factors
    assert max(widths) < 0.95 * max(old_widths)


def test_without_a_line_tolerance_or_offsets_the_noise_is_the_fits_own() -> None:
    floor = FloorModel.with_grout_px(5.0, 120.0)
    rng = np.random.default_rng(6)
    for pose in _poses(7, 4):
        img = render(pose, CAM, floor, Effects(noise_sigma=3.0), rng)
        plain = TileObserver(CAM).observe(img)
        assert plain is not None and plain.quality["noise_factor"] == 1.0
        # With a tolerance on an exact floor, the noise may only be cut to the within-band spread:
        # the bound still grows by at least ε (a whole floor shifted by ε moves every view by ε).
        eps = 0.004
        wide = TileObserver(CAM, line_tol_tiles=eps).observe(img)
        assert wide is not None
        e = _errors(wide, pose)
        assert all(abs(e[i]) <= wide.bound[i] for i in range(3))
        assert wide.bound[0] - plain.bound[0] >= eps * (1 - 1e-9)
