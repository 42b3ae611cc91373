"""The camera's tilt from many frames' perspectives (tileloc.tilt)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tileloc.camera import CameraTilt
from tileloc.tilt import MIN_FRAMES, estimate_tilt

S_PX, F_PX = 120.0, 640.0


def _frames(tilt: CameraTilt, n: int, rng: np.random.Generator, run: int) -> tuple[np.ndarray, ...]:
    """Per-frame perspectives of a camera with this tilt: each view's lines add a bias that stays
    for `run` consecutive frames (the robot sees the same lines a while), plus the fit's noise."""
    tu0, tv0 = tilt.perspective_per_tile(S_PX, F_PX)
    k = S_PX / F_PX
    views = rng.normal(0.0, math.radians(0.15) * k, (n // run + 1, 2)).repeat(run, axis=0)[:n]
    noise = rng.normal(0.0, math.radians(0.05) * k, (n, 2))
    s = S_PX * (1.0 + rng.uniform(-0.01, 0.01, n))  # the camera's height drifting: t scales with s
    return tu0 * s / S_PX + views[:, 0] + noise[:, 0], tv0 * s / S_PX + views[:, 1] + noise[:, 1], s


def test_the_tolerance_covers_the_true_tilt_however_strongly_neighbouring_frames_correlate() -> None:
    true = CameraTilt(math.radians(1.1), 2.2)
    rng = np.random.default_rng(0)
    missed, naive_missed = 0, 0
    for _ in range(200):
        tu, tv, s = _frames(true, 600, rng, run=20)
        fit = estimate_tilt(tu, tv, s, F_PX)
        assert fit is not None and fit.n == 600
        t = fit.tilt
        err = math.dist(t.vector_rad, true.vector_rad)
        missed += err > t.tol_rad
        # What a tolerance from the frames' own spread (as if independent) would have said.
        naive_missed += err > 5.0 * fit.frame_rms_rad / math.sqrt(fit.n)
    assert missed == 0
    assert naive_missed > 20  # the correlation is real: independent frames would be far too sure


def test_too_few_frames_or_frames_that_do_not_match_are_refused() -> None:
    rng = np.random.default_rng(1)
    tu, tv, s = _frames(CameraTilt(0.01), MIN_FRAMES - 1, rng, run=1)
    assert estimate_tilt(tu, tv, s, F_PX) is None
    tu, tv, s = _frames(CameraTilt(0.01), MIN_FRAMES + 5, rng, run=1)
    tu[:10] = np.nan  # frames whose fit gave nothing are left out, not averaged
    assert estimate_tilt(tu, tv, s, F_PX) is None
    with pytest.raises(ValueError, match="one value per frame"):
        estimate_tilt(tu[:-1], tv, s, F_PX)


def test_from_perspective_inverts_perspective_per_tile() -> None:
    for tilt, axis in ((0.02, 0.3), (0.005, -2.9), (0.0, 0.0)):
        t = CameraTilt(tilt, axis, 0.001)
        back = CameraTilt.from_perspective(*t.perspective_per_tile(S_PX, F_PX), S_PX, F_PX, 0.001)
        assert back.tilt_rad == pytest.approx(tilt, abs=1e-15)
        if tilt:
            assert back.axis_rad == pytest.approx(axis, abs=1e-12)
