"""estimate_readout: the vertex of the frames' summed misfit over the readout grid, and its interval."""

from __future__ import annotations

import numpy as np
import pytest

from tileloc.readout import MIN_FRAMES, estimate_readout, frame_misfit, is_moving, readout_grid_s, vertex_s


def _misfits(
    truth_s: float, n: int, rng: np.random.Generator, spread_s: float = 0.004
) -> tuple[np.ndarray, np.ndarray]:
    """Frames whose scale split and residual are linear in the readout left over (τ_true − τ),
    each with its own sensitivity (its speed, turn, heading), a noise floor and a frame-own offset."""
    grid = readout_grid_s(30.0)
    gain = rng.uniform(0.05, 0.4, size=(n, 1))  # per second of readout left
    offset = rng.normal(truth_s, spread_s, size=(n, 1))  # the frame's own best τ (its lines, its noise)
    split = gain * (offset - grid[None, :])
    residual = np.hypot(2e-4, 0.5 * gain * (offset - grid[None, :]))
    return grid, frame_misfit(residual, split)


@pytest.mark.parametrize("truth_s", [0.0, 0.012, 0.03, -0.01])
def test_the_estimate_is_the_truth_within_its_interval(truth_s: float) -> None:
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(40):
        grid, m = _misfits(truth_s, 60, rng)
        fit = estimate_readout(grid, m)
        assert fit is not None and fit.n == 60
        assert fit.low_s < fit.readout_s < fit.high_s
        hits += fit.low_s <= truth_s <= fit.high_s
        # The interval is about what the frames' spread allows: 0.004/√60 s a standard error.
        assert 0.5 * 0.004 / 60**0.5 < fit.se_s < 3 * 0.004 / 60**0.5
    assert hits >= 34  # a 95 % interval: 38 of 40 expected


def test_frames_unreadable_far_from_the_minimum_still_count() -> None:
    rng = np.random.default_rng(3)
    grid, m = _misfits(0.03, 60, rng)
    m[:30, grid < -0.02] = np.nan  # unrolled the wrong way, half the frames no longer read
    fit = estimate_readout(grid, m)
    assert fit is not None and fit.n == 60
    assert fit.low_s <= 0.03 <= fit.high_s
    m[5, np.argmin(np.abs(grid - 0.03))] = np.nan  # unreadable at the minimum: left out
    fit = estimate_readout(grid, m)
    assert fit is not None and fit.n == 59


def test_too_few_frames_or_a_wrong_shape() -> None:
    rng = np.random.default_rng(1)
    grid, m = _misfits(0.02, MIN_FRAMES - 1, rng)
    assert estimate_readout(grid, m) is None
    assert estimate_readout(grid, np.full((40, grid.size), np.nan)) is None
    assert estimate_readout(grid, np.zeros((0, grid.size))) is None
    with pytest.raises(ValueError):
        estimate_readout(grid, m[:, :-1])
    with pytest.raises(ValueError):
        estimate_readout(grid[::-1], m)


def test_the_vertex_is_the_parabola_s_between_grid_points_and_stays_within_them() -> None:
    grid = np.arange(-12, 13) * 0.005
    assert vertex_s(grid, (grid - 0.0137) ** 2 + 1.0) == pytest.approx(0.0137, abs=1e-9)
    # Monotone to the grid's edge: the edge, not an extrapolation beyond it.
    assert vertex_s(grid, -grid) == pytest.approx(grid[-1])
    assert vertex_s(grid, np.abs(grid - 0.02)) == pytest.approx(0.02, abs=0.005)


def test_the_grid_covers_a_frame_period_and_rest_is_not_motion() -> None:
    assert readout_grid_s(30.0)[-1] >= 0.06 and readout_grid_s(10.0)[-1] >= 0.1
    assert not is_moving(0.0, 0.0) and is_moving(0.2, 0.0) and is_moving(0.0, -0.5)
