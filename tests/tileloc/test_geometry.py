"""Tile parameters and the corrected equivalence (tile-math.md)."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from tileloc.geometry import (
    HALF_PI,
    QUARTER_PI,
    apply_symmetry,
    canonicalize,
    equivalent,
    symmetry_between,
    tile_function,
    view_distance,
)

coord = st.floats(-50.0, 50.0, allow_nan=False)
# Headings with extra weight near the special angles ±π/4, ±π/2, π where branches change.
special = st.sampled_from([0.0, QUARTER_PI, -QUARTER_PI, HALF_PI, -HALF_PI, math.pi, -math.pi])
heading = st.one_of(
    st.floats(-4 * math.pi, 4 * math.pi, allow_nan=False),
    st.builds(lambda a, d: a + d, special, st.floats(-1e-6, 1e-6)),
)
pose = st.tuples(coord, coord, heading)
sym_j = st.integers(0, 3)
sym_k = st.tuples(st.integers(-20, 20), st.integers(-20, 20))


@settings(max_examples=1000, deadline=None)
@given(pose, sym_j, sym_k)
def test_equivalent_pairs_hold(y, j, k):
    z = apply_symmetry(y, j, k)
    assert equivalent(y, z, tol=1e-7)
    assert equivalent(z, y, tol=1e-7)
    assert equivalent(canonicalize(y), z, tol=1e-7)


@settings(max_examples=1000, deadline=None)
@given(pose, sym_j, sym_k, st.integers(0, 2), st.floats(1e-4, 0.49))
def test_perturbed_pairs_fail(y, j, k, axis, delta):
    z = list(apply_symmetry(y, j, k))
    if axis == 2:
        delta *= HALF_PI  # a heading perturbation below a quarter turn breaks every branch
    z[axis] += delta
    assert not equivalent(y, tuple(z), tol=1e-5)


@settings(max_examples=500, deadline=None)
@given(pose)
def test_canonical_domain_and_class(x):
    y = canonicalize(x)
    assert -0.5 <= y[0] < 0.5 and -0.5 <= y[1] < 0.5
    assert -QUARTER_PI <= y[2] < QUARTER_PI
    assert symmetry_between(x, y, tol=1e-7) is not None


@settings(max_examples=300, deadline=None)
@given(pose, sym_j, sym_k, st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_equivalent_views_see_the_same_grout(y, j, k, a1, a2):
    """y ~ z means T_y and T_z vanish on the same points (the definition the relation encodes)."""
    z = apply_symmetry(y, j, k)
    # Same value up to sign: the symmetries map the grid function onto ±itself.
    assert abs(abs(tile_function(y, (a1, a2))) - abs(tile_function(z, (a1, a2)))) < 1e-6


def test_report_relation_misses_the_sign_change():
    """tile-math.md: the report's swapped branch (x1 − y2, x2 − y1 ∈ Z) has no sign change; the
    corrected one (x1 + y2 ∈ Z for j = 1) is what a quarter turn actually does."""
    x = (0.3, 0.2, HALF_PI + 0.1)
    y = canonicalize(x)
    assert symmetry_between(y, x) == (1, (0, 0))
    frac = lambda v: abs(v - round(v))  # noqa: E731
    assert frac(x[0] - y[1]) > 0.1 and frac(x[0] - y[0]) > 0.05  # neither report branch holds


def test_view_distance_is_zero_on_the_class_and_positive_off_it():
    y = (0.1, -0.2, 0.3)
    d_pos, d_ang = view_distance(y, apply_symmetry(y, 3, (4, -2)))
    assert d_pos < 1e-9 and d_ang < 1e-9
    d_pos, d_ang = view_distance(y, (0.15, -0.2, 0.3))
    assert abs(d_pos - 0.05) < 1e-9 and d_ang < 1e-9
