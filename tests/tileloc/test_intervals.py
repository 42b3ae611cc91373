"""Outward-rounded float intervals: enclosures checked against exact arithmetic (mpmath, fractions)."""

from __future__ import annotations

import math
from fractions import Fraction

import mpmath
from hypothesis import given, settings
from hypothesis import strategies as st

from tileloc.intervals import (
    PI_HI,
    PI_LO,
    add,
    arc_meet,
    cos_iv,
    half_pi_multiple,
    heading_in,
    mul,
    normalize_heading,
    sin_iv,
)

mpmath.mp.prec = 200
finite = st.floats(-1e6, 1e6, allow_nan=False)
angle = st.floats(-20.0, 20.0, allow_nan=False)
special = st.sampled_from([k * math.pi / 2 for k in range(-8, 9)])
near_special = st.builds(lambda a, d: a + d, special, st.floats(-1e-9, 1e-9))


def test_pi_constants_bracket_pi():
    assert mpmath.mpf(PI_LO) < mpmath.pi < mpmath.mpf(PI_HI)
    for n in range(-9, 10):
        lo, hi = half_pi_multiple(n)
        assert mpmath.mpf(lo) <= n * mpmath.pi / 2 <= mpmath.mpf(hi)


@settings(max_examples=500, deadline=None)
@given(finite, finite, finite, finite)
def test_add_mul_enclose_the_exact_result(a, b, c, d):
    alo, ahi = sorted((a, b))
    blo, bhi = sorted((c, d))
    s = add(alo, ahi, blo, bhi)
    assert Fraction(s[0]) <= Fraction(alo) + Fraction(blo) and Fraction(ahi) + Fraction(bhi) <= Fraction(s[1])
    p = mul(alo, ahi, blo, bhi)
    prods = [Fraction(u) * Fraction(v) for u in (alo, ahi) for v in (blo, bhi)]
    assert Fraction(p[0]) <= min(prods) and max(prods) <= Fraction(p[1])


@settings(max_examples=1000, deadline=None)
@given(st.one_of(angle, near_special), st.one_of(st.floats(0.0, 7.0), st.floats(0.0, 1e-6)))
def test_cos_sin_enclose_the_range(lo, width):
    hi = lo + width
    c = cos_iv(lo, hi)
    s = sin_iv(lo, hi)
    # Exact values at the ends, at interior samples and at every interior extremum.
    pts = [mpmath.mpf(lo), mpmath.mpf(hi)]
    pts += [mpmath.mpf(lo) + (mpmath.mpf(hi) - mpmath.mpf(lo)) * i / 16 for i in range(1, 16)]
    k0 = math.floor(lo / (math.pi / 2)) - 1
    for k in range(k0, k0 + int(width / (math.pi / 2)) + 4):
        e = k * mpmath.pi / 2
        if mpmath.mpf(lo) <= e <= mpmath.mpf(hi):
            pts.append(e)
    for t in pts:
        assert c[0] <= mpmath.cos(t) <= c[1]
        assert s[0] <= mpmath.sin(t) <= s[1]
    assert -1.0 <= c[0] <= c[1] <= 1.0 and -1.0 <= s[0] <= s[1] <= 1.0


def test_cos_is_tight_away_from_extrema():
    c = cos_iv(0.5, 0.6)
    assert abs(c[0] - math.cos(0.6)) < 1e-14 and abs(c[1] - math.cos(0.5)) < 1e-14


@settings(max_examples=1000, deadline=None)
@given(angle, st.floats(0.0, 7.0), angle, st.floats(0.0, 3.0), st.floats(0.0, 1.0), st.integers(-3, 3))
def test_arc_meet_keeps_every_common_angle(h_lo, h_w, a_lo, a_w, frac, m):
    """A heading in both arcs (mod 2π) is in the result (mod 2π); the result is within [a] or [h]."""
    h_hi, a_hi = h_lo + h_w, a_lo + a_w
    theta = a_lo + frac * a_w  # an angle of [a]
    r = arc_meet(h_lo, h_hi, a_lo, a_hi)
    # heading_in is a float check (θ mod 2π rounds), so only decide strictly inside / with slack.
    if h_w > 2e-9 and heading_in(theta, h_lo + 1e-9, h_hi - 1e-9):
        assert r is not None and heading_in(theta, r[0], r[1], tol=1e-9)
    if r is not None:
        assert (a_lo <= r[0] and r[1] <= a_hi) or (r == (h_lo, h_hi))


@settings(max_examples=500, deadline=None)
@given(st.floats(-100.0, 100.0), st.floats(0.0, 8.0), st.floats(0.0, 1.0))
def test_normalize_heading_keeps_the_set(lo, w, frac):
    hi = lo + w
    n_lo, n_hi = normalize_heading(lo, hi)
    assert -math.pi <= n_lo < math.pi or n_hi - n_lo >= 2 * math.pi
    theta = lo + frac * w
    assert heading_in(theta, n_lo, n_hi, tol=1e-9)
