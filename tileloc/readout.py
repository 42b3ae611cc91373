"""A rolling shutter's readout time from recorded frames: the τ whose unrolled frames fit best.

A frame taken while the robot moves is, for a readout τ, a stretch and shear of the floor (the
rows' positions differ by speed·τ top to bottom) and, in a turn, a bend (the rows rotated by
turn·τ): none of it is in the vision's model of a frame (one lattice, one scale, one perspective).
Unrolled with the true τ (`Unroll`), the frame is a global shutter's again and fits the model;
with any other τ it is left distorted by (τ_true − τ)·motion, and the fit shows it: the two
families' scales part (quality["scale_split"], the stretch along the lattice's axes) and the lines
leave the model (quality["residual_tiles"], the shear and the bend). Both are linear in the distortion
for the small ones a readout makes, so the sum of their squares over the frames is a parabola in τ
whose vertex is the estimate.

A negative τ is the same unroll with the motion reversed, which is a sensor read bottom row first:
the grid is symmetric about 0, so a global shutter's estimate is ≈ 0 with an interval that spans
it rather than a minimum pinned at the grid's edge.

The interval is from the delete-one-batch jackknife over batches of consecutive frames: frames
close in time see the same grout lines and the same motion, so they are not independent, and
batches far apart are (the same reasoning as `tileloc.tilt`'s batch means).

Pure: `ReadoutGrid` gives a frame unrolled with each readout of the grid, the caller observes
them (`frame_misfit` of each fit's quality) and passes the misfits to `estimate_readout`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from tileloc.camera import CameraModel
from tileloc.rolling_shutter import Unroll

#: The grid's half-span and step. A sensor streaming at f fps reads its rows within the frame
#: period (the next frame's readout starts after it), so the span covers 1/fps with room to see
#: the parabola's far side; the step is a few times finer than the parabola's width over a
#: typical run, and the vertex is interpolated from the points about the minimum.
MIN_SPAN_S = 0.06
STEP_S = 0.005
#: Grid points either side of the minimum the parabola is fitted through.
VERTEX_HALF_WIDTH = 3
N_BATCHES = 10
#: Student's t for a two-sided 95 % interval with N_BATCHES − 1 degrees of freedom.
T_95 = 2.262
MIN_FRAMES = 20
#: A frame is used when the robot moves at least this much (odometry): a frame at rest is the same
#: for every τ, so it tells nothing and costs a grid's worth of fits.
MIN_SPEED_M_S = 0.05
MIN_TURN_RATE_RAD_S = 0.1


@dataclass(frozen=True)
class ReadoutFit:
    """The estimate and its 95 % interval (s); `n` frames used; `grid_s`, `misfit`: the readouts
    about the minimum the vertex was fitted on, and the frames' summed misfit there."""

    readout_s: float
    low_s: float
    high_s: float
    se_s: float
    n: int
    grid_s: np.ndarray
    misfit: np.ndarray

    @property
    def tol_s(self) -> float:
        """The interval's half-width about the estimate (what camera.readout_tol_s takes)."""
        return max(self.readout_s - self.low_s, self.high_s - self.readout_s)


def readout_grid_s(fps: float) -> np.ndarray:
    """The readouts each frame is unrolled with: symmetric about 0, at least ± one frame period."""
    span = max(MIN_SPAN_S, 1.2 / fps)
    k = math.ceil(span / STEP_S - 1e-9)
    return np.arange(-k, k + 1) * STEP_S


def is_moving(speed_m_s: float, turn_rate_rad_s: float) -> bool:
    return abs(speed_m_s) >= MIN_SPEED_M_S or abs(turn_rate_rad_s) >= MIN_TURN_RATE_RAD_S


class ReadoutGrid:
    """A frame unrolled with every readout of the grid (`readout_grid_s`), 0 being the frame itself.

    A negative τ is the unroll of |τ| with the motion reversed: row v's delay τ·(…) times the speed
    and the turn rate is all the unroll uses of either."""

    def __init__(self, camera: CameraModel, fps: float) -> None:
        self.grid_s = readout_grid_s(fps)
        self._unroll = {abs(t): Unroll(camera, abs(t)) for t in self.grid_s.tolist() if t != 0.0}

    def frames(self, gray: np.ndarray, speed_tiles_s: float, turn_rate_rad_s: float) -> Iterator[np.ndarray]:
        for t in self.grid_s.tolist():
            if t == 0.0:
                yield gray
            else:
                sign = 1.0 if t > 0 else -1.0
                yield self._unroll[abs(t)].apply(gray, sign * speed_tiles_s, sign * turn_rate_rad_s)


def frame_misfit(residual_tiles: float, scale_split: float) -> float:
    """One frame's departure from the vision's model: its lines' residual and its families' scale
    split, both dimensionless (tiles; a relative scale) and each linear in the distortion left."""
    return residual_tiles * residual_tiles + scale_split * scale_split


def vertex_s(grid_s: np.ndarray, total: np.ndarray) -> float:
    """The minimum of a sampled curve: the vertex of the parabola through the points about its
    lowest sample, kept within them (the lowest sample itself where the points are not convex)."""
    k = int(np.argmin(total))
    lo, hi = max(0, k - VERTEX_HALF_WIDTH), min(len(grid_s), k + VERTEX_HALF_WIDTH + 1)
    x, y = grid_s[lo:hi], total[lo:hi]
    if x.size < 3:
        return float(grid_s[k])
    a, b, _ = np.polyfit(x - grid_s[k], y, 2)
    if not a > 0:
        return float(grid_s[k])
    return float(np.clip(grid_s[k] - b / (2.0 * a), x[0], x[-1]))


def estimate_readout(grid_s: np.ndarray, misfit: np.ndarray) -> ReadoutFit | None:
    """The readout from per-frame misfits (frames in time order × grid points), or None with fewer
    than MIN_FRAMES frames.

    Rows with a non-finite value (a frame some unroll made unreadable) are left out.
    """
    grid_s = np.asarray(grid_s, dtype=float)
    m = np.asarray(misfit, dtype=float)
    if m.ndim != 2 or m.shape[1] != grid_s.size:
        raise ValueError(f"misfit must be frames × {grid_s.size} grid points, got {m.shape}")
    if grid_s.size < 3 or np.any(np.diff(grid_s) <= 0):
        raise ValueError("grid_s must be at least 3 increasing readouts")
    if not np.any(np.isfinite(m)):
        return None
    # The window about the minimum (located by the mean over the frames readable there): a frame
    # an unroll far from the truth made unreadable is still used where it reads.
    k = int(np.nanargmin(np.nanmean(np.where(np.isfinite(m), m, np.nan), axis=0)))
    lo, hi = max(0, k - VERTEX_HALF_WIDTH), min(grid_s.size, k + VERTEX_HALF_WIDTH + 1)
    grid_s, m = grid_s[lo:hi], m[:, lo:hi]
    m = m[np.all(np.isfinite(m), axis=1)]
    n = m.shape[0]
    if n < MIN_FRAMES:
        return None
    total = m.sum(axis=0)
    tau = vertex_s(grid_s, total)
    batches = np.array([m[b].sum(axis=0) for b in np.array_split(np.arange(n), N_BATCHES)])
    left_out = np.array([vertex_s(grid_s, total - b) for b in batches])
    se = math.sqrt((N_BATCHES - 1) / N_BATCHES * float(np.sum((left_out - left_out.mean()) ** 2)))
    # Never narrower than the grid's interpolation can tell apart (a fraction of a step).
    half = max(T_95 * se, 0.1 * float(grid_s[1] - grid_s[0]))
    return ReadoutFit(
        readout_s=tau, low_s=tau - half, high_s=tau + half, se_s=se, n=n, grid_s=grid_s, misfit=total
    )
