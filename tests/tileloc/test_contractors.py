"""Observation contraction and prediction of boxes: guarantees, tightness against codac, the report's bug."""

from __future__ import annotations

import math
import random

from hypothesis import given, settings
from hypothesis import strategies as st

from tileloc.contractors import (
    Box6,
    box_contains_pose,
    contract_heading,
    contract_observation,
    predict_box,
)
from tileloc.geometry import HALF_PI, QUARTER_PI, apply_symmetry, canonicalize
from tileloc.intervals import mul
from tileloc.reference import contract, equivalence_contractor, original_contractor, pave_equivalence

TOL = 1e-12  # float slack of the *check* (heading taken mod 2π in floats), not of the enclosure

special = st.sampled_from(
    [0.0, QUARTER_PI, -QUARTER_PI, HALF_PI, -HALF_PI, math.pi, -math.pi, 3 * QUARTER_PI]
)
heading = st.one_of(
    st.floats(-2 * math.pi, 2 * math.pi),
    st.builds(lambda a, d: a + d, special, st.floats(-1e-3, 1e-3)),
    special,
)
position = st.floats(-30.0, 30.0)
unit = st.floats(0.0, 1.0)


def _obs_box(y, b_pos, b_ang):
    return (y[0] - b_pos, y[0] + b_pos, y[1] - b_pos, y[1] + b_pos, y[2] - b_ang, y[2] + b_ang)


def _prior_around(x, widths, fracs) -> Box6:
    lo = [x[i] - fracs[i] * widths[i] for i in range(3)]
    return (lo[0], lo[0] + widths[0], lo[1], lo[1] + widths[1], lo[2], lo[2] + widths[2])


@settings(max_examples=500, deadline=None)
@given(
    st.tuples(position, position, heading),
    st.tuples(st.floats(0.0, 3.5), st.floats(0.0, 3.5), st.floats(0.0, 2 * math.pi + 0.5)),
    st.tuples(unit, unit, unit),
    # Noise strictly inside the bound, so that the test's own float rounding cannot cross it.
    st.tuples(st.floats(-0.999, 0.999), st.floats(-0.999, 0.999), st.floats(-0.999, 0.999)),
    # Bounds ≥ 1e-9: canonicalize itself rounds (|x| up to 30 tiles), the bound must cover that.
    st.floats(1e-9, 0.2),
    st.floats(1e-9, 0.3),
    st.integers(0, 3),
    st.tuples(st.integers(-3, 3), st.integers(-3, 3)),
)
def test_contraction_never_removes_the_true_pose(x, widths, fracs, noise, b_pos, b_ang, j, k):
    """Random poses (headings near ±π/4, ±π/2, π included), priors spanning several tiles and any
    heading, observations equal to any representative of the view, within their bound."""
    y0 = canonicalize(x)
    y_noisy = (y0[0] + noise[0] * b_pos, y0[1] + noise[1] * b_pos, y0[2] + noise[2] * b_ang)
    y = apply_symmetry(y_noisy, j, k)  # vision may return any representative (equal bounds on y1, y2)
    prior = _prior_around(x, widths, fracs)
    pieces = contract_observation(prior, *_obs_box(y, b_pos, b_ang))
    assert any(box_contains_pose(p, *x, tol=TOL) for p in pieces)
    for p in pieces:  # pieces stay inside the prior (heading mod 2π)
        assert prior[0] <= p[0] <= p[1] <= prior[1] and prior[2] <= p[2] <= p[3] <= prior[3]


def test_contraction_never_removes_the_true_pose_sweep():
    """The same property on 20 000 seeded random cases (hypothesis explores, this sweeps in bulk)."""
    rng = random.Random(20240603)
    specials = [0.0, QUARTER_PI, -QUARTER_PI, HALF_PI, -HALF_PI, math.pi, -math.pi]
    for _ in range(20_000):
        if rng.random() < 0.5:
            h = rng.choice(specials) + rng.choice([-1, 1]) * 10 ** rng.uniform(-12, -2)
        else:
            h = rng.uniform(-2 * math.pi, 2 * math.pi)
        x = (rng.uniform(-30, 30), rng.uniform(-30, 30), h)
        widths = (rng.uniform(0, 3.5), rng.uniform(0, 3.5), rng.uniform(0, 2 * math.pi + 0.5))
        fracs = (rng.random(), rng.random(), rng.random())
        b_pos, b_ang = rng.uniform(1e-9, 0.2), rng.uniform(1e-9, 0.3)
        y0 = canonicalize(x)
        y = (
            y0[0] + rng.uniform(-0.999, 0.999) * b_pos,
            y0[1] + rng.uniform(-0.999, 0.999) * b_pos,
            y0[2] + rng.uniform(-0.999, 0.999) * b_ang,
        )
        y = apply_symmetry(y, rng.randrange(4), (rng.randrange(-3, 4), rng.randrange(-3, 4)))
        pieces = contract_observation(_prior_around(x, widths, fracs), *_obs_box(y, b_pos, b_ang))
        assert any(box_contains_pose(p, *x, tol=TOL) for p in pieces), (x, widths, fracs, y, b_pos, b_ang)


@settings(max_examples=300, deadline=None)
@given(st.tuples(position, position, heading), st.floats(0.0, 3.0), st.floats(0.0, 1.0), st.floats(0.0, 0.5))
def test_heading_contraction_keeps_the_true_heading(x, width, frac, b):
    prior = _prior_around(x, (0.5, 0.5, width), (0.5, 0.5, frac))
    out = contract_heading(prior, x[2] + 2 * math.pi - b * 0.7, x[2] + 2 * math.pi + b)
    assert out is not None and box_contains_pose(out, *x, tol=TOL)


def test_pieces_are_separate_boxes_not_a_hull():
    """A prior of 3×2 tiles and any heading gives one piece per (j, k): 4 branches × 6 shifts."""
    prior = (0.0, 3.0, 0.0, 2.0, -math.pi, math.pi)
    y = (0.1, -0.2, 0.3)
    pieces = contract_observation(prior, *_obs_box(y, 0.02, 0.02))
    assert len(pieces) == 24
    assert all(p[1] - p[0] <= 0.04 + 1e-9 and p[5] - p[4] <= 0.04 + 1e-9 for p in pieces)


def test_piece_cap_hulls_instead_of_exploding():
    prior = (0.0, 30.0, 0.0, 30.0, -math.pi, math.pi)
    pieces = contract_observation(prior, *_obs_box((0.1, -0.2, 0.3), 0.02, 0.02), max_pieces=16)
    assert 4 <= len(pieces) <= 16
    x = (7.1, 12.8, 0.3)
    assert any(box_contains_pose(p, *x, tol=TOL) for p in pieces)


# -- brute force: codac paving of the same constraint ------------------------------------------


def _shifts(a: tuple[float, float, float, float, float, float]):
    for m in (-1, 0, 1):
        yield (a[0], a[1], a[2], a[3], a[4] + 2 * math.pi * m, a[5] + 2 * math.pi * m)


def _directly_inside(s, piece, tol):
    return (
        piece[0] - tol <= s[0]
        and s[1] <= piece[1] + tol
        and piece[2] - tol <= s[2]
        and s[3] <= piece[3] + tol
        and piece[4] - tol <= s[4]
        and s[5] <= piece[5] + tol
    )


def _inside(leaf, piece, tol):
    """leaf ⊆ piece up to tol, the heading of the leaf taken modulo 2π."""
    return any(_directly_inside(s, piece, tol) for s in _shifts(leaf))


@settings(max_examples=60, deadline=None)
@given(
    st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-math.pi, math.pi)),
    st.tuples(st.floats(0.05, 2.2), st.floats(0.05, 2.2), st.floats(0.1, 2 * math.pi)),
    st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-QUARTER_PI, QUARTER_PI)),
    st.floats(0.03, 0.15),
    st.floats(0.03, 0.3),
)
def test_contraction_matches_a_codac_paving(corner, widths, y, b_pos, b_ang):
    """Our pieces contain every leaf of codac's outer paving and are not wider than the hull of the
    leaves they contain by more than 1e-9 (per face)."""
    prior6 = (
        corner[0],
        corner[0] + widths[0],
        corner[1],
        corner[1] + widths[1],
        corner[2],
        corner[2] + widths[2],
    )
    yb = _obs_box(y, b_pos, b_ang)
    pieces = contract_observation(prior6, *yb)
    prior = ((prior6[0], prior6[1]), (prior6[2], prior6[3]), (prior6[4], prior6[5]))
    ybox = ((yb[0], yb[1]), (yb[2], yb[3]), (yb[4], yb[5]))
    leaves = [
        (b[0][0], b[0][1], b[1][0], b[1][1], b[2][0], b[2][1]) for b in pave_equivalence(prior, ybox, 0.05)
    ]
    owner: list[list[tuple]] = [[] for _ in pieces]
    for leaf in leaves:
        homes = [i for i, p in enumerate(pieces) if _inside(leaf, p, 1e-9)]
        assert homes, f"paving leaf {leaf} is outside every piece"
        owner[homes[0]].append(leaf)
    for piece, mine in zip(pieces, owner, strict=True):
        assert mine, f"piece {piece} holds no paving leaf"
        # Align the leaves' headings with the piece, then compare faces with the leaves' hull.
        aligned = [next(s for s in _shifts(leaf) if _directly_inside(s, piece, 1e-9)) for leaf in mine]
        hull = [min(a[0] for a in aligned), max(a[1] for a in aligned)]
        hull += [min(a[2] for a in aligned), max(a[3] for a in aligned)]
        hull += [min(a[4] for a in aligned), max(a[5] for a in aligned)]
        for i in range(0, 6, 2):
            assert piece[i] >= hull[i] - 1e-9 and piece[i + 1] <= hull[i + 1] + 1e-9


# -- the original report's relation -------------------------------------------------------------


def test_original_relation_empties_the_set_near_quarter_turns_and_the_corrected_one_does_not():
    """The report's relation holds only for branch j = 0: near heading π/2 (and π) it contracts a
    box around the true pose to the empty set, which is why the original robot was "always lost"."""
    b = 0.02
    for x3 in (HALF_PI + 0.1, HALF_PI - 0.05, -HALF_PI + 0.2, math.pi - 0.1):
        x = (0.3, 0.2, x3)
        y = canonicalize(x)
        ybox = ((y[0] - b, y[0] + b), (y[1] - b, y[1] + b), (y[2] - b, y[2] + b))
        prior = ((0.2, 0.4), (0.1, 0.3), (x3 - 0.1, x3 + 0.1))
        assert contract(original_contractor(ybox), prior) is None
        corrected = contract(equivalence_contractor(ybox), prior)
        assert corrected is not None
        assert all(corrected[i][0] <= x[i] <= corrected[i][1] for i in range(3))
        ours = contract_observation((0.2, 0.4, 0.1, 0.3, x3 - 0.1, x3 + 0.1), *_obs_box(y, b, b))
        assert len(ours) == 1 and box_contains_pose(ours[0], *x, tol=TOL)
    # Near heading 0 (branch j = 0) the original relation does work: it is not wrong everywhere.
    x = (0.3, 0.2, 0.1)
    y = canonicalize(x)
    ybox = ((y[0] - b, y[0] + b), (y[1] - b, y[1] + b), (y[2] - b, y[2] + b))
    assert contract(original_contractor(ybox), ((0.2, 0.4), (0.1, 0.3), (0.0, 0.2))) is not None


# -- prediction ------------------------------------------------------------------------------


def _arc(x, v, w, tau):
    """Exact unicycle motion with constant speed v (tile units/s) and turn rate w over tau."""
    x1, x2, th = x
    if abs(w) < 1e-12:
        return x1 + v * tau * math.cos(th), x2 + v * tau * math.sin(th), th
    th2 = th + w * tau
    return x1 + v / w * (math.sin(th2) - math.sin(th)), x2 - v / w * (math.cos(th2) - math.cos(th)), th2


@settings(max_examples=400, deadline=None)
@given(
    st.tuples(position, position, heading),
    st.tuples(st.floats(0.0, 0.3), st.floats(0.0, 0.3), st.floats(0.0, 0.5)),
    st.tuples(unit, unit, unit),
    st.floats(-2.0, 2.0),
    st.floats(1e-3, 0.3),
    st.floats(-3.0, 3.0),
    st.floats(1e-3, 0.5),
    st.floats(1e-3, 0.5),
    st.lists(st.tuples(unit, unit, unit), min_size=1, max_size=5),
)
def test_prediction_encloses_the_motion(x0, widths, fracs, u1, b1, u2, b2, dt, pieces):
    """Inputs varying (piecewise constant) inside [u1 ± b1], [u2 ± b2] over dt: the predicted box
    contains the true final pose, with no discretisation term needed."""
    size_m = 0.3
    box = _prior_around(x0, widths, fracs)
    s = mul(u1 - b1, u1 + b1, dt, dt)
    s = (s[0] / size_m - 1e-15, s[1] / size_m + 1e-15)
    w = mul(u2 - b2, u2 + b2, dt, dt)
    out = predict_box(box, s[0], s[1], w[0], w[1], 0.0)
    total = sum(p[0] + 0.01 for p in pieces)
    x = x0
    for f, a, c in pieces:
        x = _arc(x, (u1 + (2 * a - 1) * b1) / size_m, u2 + (2 * c - 1) * b2, dt * (f + 0.01) / total)
    assert box_contains_pose(out, *x, tol=1e-9)


def test_codac_leaves_the_process_rounding_mode_alone():
    """codac switches the FPU to round-upward on import; tileloc.reference gives the process its
    mode back, so floats parse and compute the same with or without codac loaded."""
    b = ((0.1, 0.2), (0.3, 0.4), (0.0, 0.1))
    contract(equivalence_contractor(b), ((0.0, 1.0), (0.0, 1.0), (-1.0, 1.0)))
    assert float("0.3") == 3 / 10 and repr(float("0.3")) == "0.3"
    one, three = float("1"), float("3")
    assert one / three == 0.3333333333333333  # round to nearest (upward would give ...37)
