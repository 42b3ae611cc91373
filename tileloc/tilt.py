"""The camera's tilt from many frames: the perspective every frame's fit measures, averaged.

A frame's fit measures the perspective t (tile-math.md, "Why 1.5"; `TileObserver` reports it in
the image frame as quality["perspective_u"], ["perspective_v"]) to a fraction of a degree of tilt,
but each frame's figure also holds what its own grout lines put there (a line off the lattice at
the view's edge reads as perspective) and these repeat while the view shows the same lines. The
tilt is a property of the mount, the same in every frame, so it is the mean of the frames'
tilt vectors θ = t·f/s (each at its own measured scale s); its uncertainty comes from batch means
(consecutive frames in one batch, so frames that share lines share a batch), which holds however
strongly neighbouring frames correlate, as long as batches far apart do not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tileloc.camera import CameraTilt

#: Batches of consecutive frames, and the standard errors of their mean the tolerance allows:
#: 5 is beyond Student's t for 9 degrees of freedom at 99.9 % two-sided (4.78).
N_BATCHES = 10
TOL_SE = 5.0
#: What a frame's fit of the perspective may be off by whatever the floor (the fit's own model error:
#: radial lens distortion left after undistortion, a tilt's second-order terms).
TOL_FLOOR_RAD = math.radians(0.02)
MIN_FRAMES = 50


@dataclass(frozen=True)
class TiltFit:
    tilt: CameraTilt
    #: Frames used, and the batch means' standard error of the mean tilt vector (rad, each axis).
    n: int
    se_rad: float
    #: The frames' own spread (rad, RMS about the mean, per axis): what one frame's fit knows.
    frame_rms_rad: float


def estimate_tilt(
    t_u: np.ndarray, t_v: np.ndarray, px_per_tile: np.ndarray, focal_px: float
) -> TiltFit | None:
    """The tilt (CameraTilt, its tolerance from batch means) of frames in time order, or None with
    fewer than MIN_FRAMES usable ones.

    `t_u`, `t_v`: each frame's perspective per tile (image frame), `px_per_tile` its measured scale.
    """
    t_u, t_v, s = (np.asarray(a, dtype=float) for a in (t_u, t_v, px_per_tile))
    if not t_u.shape == t_v.shape == s.shape:
        raise ValueError("t_u, t_v and px_per_tile must have one value per frame")
    ok = np.isfinite(t_u) & np.isfinite(t_v) & np.isfinite(s) & (s > 0)
    t_u, t_v, s = t_u[ok], t_v[ok], s[ok]
    n = t_u.size
    if n < MIN_FRAMES:
        return None
    th_u, th_v = t_u * focal_px / s, t_v * focal_px / s
    batches = np.array_split(np.arange(n), N_BATCHES)
    mu = np.array([th_u[b].mean() for b in batches])
    mv = np.array([th_v[b].mean() for b in batches])
    se = max(float(mu.std(ddof=1)), float(mv.std(ddof=1))) / math.sqrt(N_BATCHES)
    mean_u, mean_v = float(th_u.mean()), float(th_v.mean())
    rms = math.sqrt(0.5 * (float(np.mean((th_u - mean_u) ** 2)) + float(np.mean((th_v - mean_v) ** 2))))
    # The tolerance is a radius (CameraTilt.tol_rad): both axes' bounds, as a disc around the mean.
    tol = math.sqrt(2.0) * TOL_SE * se + TOL_FLOOR_RAD
    tilt = CameraTilt.from_perspective(mean_u, mean_v, 1.0, 1.0, tol)
    return TiltFit(tilt=tilt, n=n, se_rad=se, frame_rms_rad=rms)
