"""The vision's inner loops, compiled (numba): orientation sums, the fold of the gradient energy
and the robust fit.

Why compiled: written with NumPy and OpenCV, steps 1 and 3–4 of the primary method were ~70 calls
on small arrays a frame, each paying NumPy's dispatch, and ~15 passes over the rotated frame. Run
once a frame period in real time, after the other nodes had the core, every call and every array
came in cold and the vision took twice its back-to-back time. Here the fold reads the rotated frame once
(taking the Sobel derivatives itself) and writes only the block sums, and the fit is one call.
Same arithmetic as the array version it replaced (sums in float64): on 1100 simulated frames the
observations agree to 1.3e-8 tile and the bounds to 8e-6 of themselves.

Compiled on first use and cached (beside this file, or in NUMBA_CACHE_DIR, or the user's cache
directory): the first process after an install spends ~5 s compiling, later ones ~0.3 s loading.
`warm_up()` does it on purpose, at a node's start rather than on its first frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit


def _kernel(fn: Callable[..., Any]) -> Any:
    """Compiled, without the GIL, cached where numba can keep a cache.

    Where it cannot (a read-only install and no writable home or NUMBA_CACHE_DIR: numba refuses
    `cache=True` then, at import), compiled again in every process instead, seconds at its start.
    """
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available for file ..."
        return njit(cache=False, nogil=True)(fn)


@_kernel
def fold_families(
    rot: np.ndarray,
    rc: int,
    cc: int,
    p: int,
    row_fold1: np.ndarray,
    row_phase1: np.ndarray,
    row_tan2: np.ndarray,
    col_tan1: np.ndarray,
    col_fold2: np.ndarray,
    col_phase2: np.ndarray,
    nf1: int,
    nt1: int,
    nf2: int,
    nt2: int,
    same: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Both families' blocks from the rotated frame `rot` (float32, NaN: no data).

    The derivatives are OpenCV's 3×3 Sobel (float32, its default border, BORDER_REFLECT_101),
    taken where they are summed: g1 = d/dq1 (down the rows), g2 = d/dq2 (along them); a NaN
    within a derivative's reach makes it NaN. Family 1 folds rows: a pixel's bin is (fold band of
    its row, (row − rc) mod P, tangent band of its column), family 2 the same with rows and columns
    swapped. A pixel counts where both
    derivatives are numbers; its energy g² enters wherever its own derivative is a number (as the
    NaN-patched energy images did). The geometric moments Σ q_r^i·q_c^j (i, j ≤ 2) per block are
    taken on every other row and column: smooth quantities. Returns two (8, fold bands, tangent
    bands) arrays: phase (tiles), amplitude, pixel count, then for family 1 E[q1], E[q2], E[q1²],
    E[q1·q2], E[q2²] and for family 2 E[q2], E[q1], E[q2²], E[q1·q2], E[q1²] (pixels).
    """
    hr, wr = rot.shape
    s1 = np.zeros((nf1, p, nt1))
    c1 = np.zeros((nf1, p, nt1))
    # Family 2 bins by column: sums per (its tangent band, column) first, folded at the end.
    s2c = np.zeros((nt2, wr))
    c2c = np.zeros((nt2, wr))
    # Moments per layout: [i, j, row band, column band]. Layout 1: row bands = family 1's fold
    # bands, column bands = its tangent bands; layout 2: row bands = family 2's tangent bands,
    # column bands = its fold bands. Per row first (Σ q_c^j per column band), then × q_r^i.
    m1 = np.zeros((3, 3, nf1, nt1))
    m2 = np.zeros((3, 3, nt2, nf2))
    row1 = np.zeros((nt1, 3))
    row2 = np.zeros((nf2, 3))
    # Family 1's tangent bands and family 2's fold bands are runs of columns: where each starts.
    starts = np.zeros(nt1 + 1, dtype=np.int64)
    starts2 = np.zeros(nf2 + 1, dtype=np.int64)
    for c in range(wr):
        starts[col_tan1[c] + 1] = c + 1
        starts2[col_fold2[c] + 1] = c + 1
    # This row's derivatives, from OpenCV's two passes (the row pass of rows r − 1, r, r + 1), and
    # from them its energies (0 where NaN) and which pixels count (1.0 where both are numbers).
    g1r = np.empty(wr, dtype=np.float32)
    g2r = np.empty(wr, dtype=np.float32)
    e1r = np.empty(wr)
    valid = np.empty(wr)
    for r in range(hr):
        _sobel_row(rot, r, g1r, g2r)
        f1 = row_fold1[r]
        ph1 = row_phase1[r]
        t2 = row_tan2[r]
        for c in range(wr):
            a = np.float64(g1r[c])  # squared in float64, as summed
            b = np.float64(g2r[c])
            ea = a * a
            eb = b * b
            a_ok = ea == ea
            b_ok = eb == eb
            e1r[c] = ea if a_ok else 0.0
            both = 1.0 if (a_ok and b_ok) else 0.0
            valid[c] = both
            s2c[t2, c] += eb if b_ok else 0.0
            c2c[t2, c] += both
        for t1 in range(nt1):
            sa, ca = _band_sums(e1r, valid, starts[t1], starts[t1 + 1])
            s1[f1, ph1, t1] += sa
            c1[f1, ph1, t1] += ca
        even_r = r % 2 == 0
        if even_r:
            for t1 in range(nt1):
                _moment_sums(valid, starts[t1], starts[t1 + 1], cc, row1[t1])
            for f2 in range(nf2):
                _moment_sums(valid, starts2[f2], starts2[f2 + 1], cc, row2[f2])
        if even_r:
            qr = float(r - rc)
            for i in range(3):
                qi = qr**i
                for j in range(3):
                    for t1 in range(nt1):
                        m1[i, j, f1, t1] += qi * row1[t1, j]
                    if not same:
                        for f2 in range(nf2):
                            m2[i, j, t2, f2] += qi * row2[f2, j]
    s2 = np.zeros((nf2, p, nt2))
    c2 = np.zeros((nf2, p, nt2))
    for t2 in range(nt2):
        for c in range(wr):
            s2[col_fold2[c], col_phase2[c], t2] += s2c[t2, c]
            c2[col_fold2[c], col_phase2[c], t2] += c2c[t2, c]
    out1 = _blocks(s1, c1, p)
    out2 = _blocks(s2, c2, p)
    for fb in range(nf1):
        for tb in range(nt1):
            m0 = max(m1[0, 0, fb, tb], 1e-9)
            out1[3, fb, tb] = m1[1, 0, fb, tb] / m0  # E[q_n] (rows)
            out1[4, fb, tb] = m1[0, 1, fb, tb] / m0  # E[q_t] (columns)
            out1[5, fb, tb] = m1[2, 0, fb, tb] / m0
            out1[6, fb, tb] = m1[1, 1, fb, tb] / m0
            out1[7, fb, tb] = m1[0, 2, fb, tb] / m0
    for fb in range(nf2):
        for tb in range(nt2):
            # Family 2's block (fold band fb = column band, tangent band tb = row band).
            if same:
                mm = m1[:, :, tb, fb]
            else:
                mm = m2[:, :, tb, fb]
            m0 = max(mm[0, 0], 1e-9)
            out2[3, fb, tb] = mm[0, 1] / m0  # E[q_n] (columns)
            out2[4, fb, tb] = mm[1, 0] / m0  # E[q_t] (rows)
            out2[5, fb, tb] = mm[0, 2] / m0
            out2[6, fb, tb] = mm[1, 1] / m0
            out2[7, fb, tb] = mm[2, 0] / m0
    return out1, out2


@_kernel
def _band_sums(e: np.ndarray, valid: np.ndarray, lo: int, hi: int) -> tuple[float, float]:
    """(Σ e, Σ valid) over [lo, hi)."""
    se = 0.0
    n = 0.0
    for c in range(lo, hi):
        se += e[c]
        n += valid[c]
    return se, n


@_kernel
def _moment_sums(valid: np.ndarray, lo: int, hi: int, cc: int, out: np.ndarray) -> None:
    """out = (Σ v, Σ v·q, Σ v·q²) over the even columns of [lo, hi), q = column − cc, v = valid.

    Summed as integers (exact in any order), returned as floats."""
    n = 0
    m1 = 0
    m2 = 0
    for c in range(lo + (lo & 1), hi, 2):
        v = 1 if valid[c] != 0.0 else 0
        q = c - cc
        n += v
        m1 += v * q
        m2 += v * q * q
    out[0] = n
    out[1] = m1
    out[2] = m2


@_kernel
def _sobel_row(rot: np.ndarray, r: int, g1: np.ndarray, g2: np.ndarray) -> None:
    """Row r of OpenCV's 3×3 Sobel d/dy (g1) and d/dx (g2) of a float32 image, as OpenCV
    evaluates them (the row pass, then the column pass, float32) at BORDER_REFLECT_101."""
    h, w = rot.shape
    xm = rot[_reflect101(r - 1, h)]
    x0 = rot[r]
    xp = rot[_reflect101(r + 1, h)]
    two = np.float32(2.0)
    for c in range(1, w - 1):  # the interior without a branch, so that it vectorises
        smooth_m = (xm[c - 1] + xm[c + 1]) + two * xm[c]
        smooth_p = (xp[c - 1] + xp[c + 1]) + two * xp[c]
        g1[c] = smooth_p - smooth_m
        g2[c] = ((xm[c + 1] - xm[c - 1]) + (xp[c + 1] - xp[c - 1])) + two * (x0[c + 1] - x0[c - 1])
    for c in (0, w - 1):
        cm = _reflect101(c - 1, w)
        cp = _reflect101(c + 1, w)
        smooth_m = (xm[cm] + xm[cp]) + two * xm[c]
        smooth_p = (xp[cm] + xp[cp]) + two * xp[c]
        g1[c] = smooth_p - smooth_m
        g2[c] = ((xm[cp] - xm[cm]) + (xp[cp] - xp[cm])) + two * (x0[cp] - x0[cm])


@_kernel
def _reflect101(i: int, n: int) -> int:
    """OpenCV's default border (BORDER_REFLECT_101): -1 → 1, n → n − 2."""
    if i < 0:
        return -i
    if i >= n:
        return 2 * n - 2 - i
    return i


@_kernel
def orientation_sums(jf: np.ndarray) -> np.ndarray:
    """[Re, Im, energy, NaN pixels] of Σ (gu + i·gv)⁴/|g|² over every other pixel and row.

    gu, gv: Scharr derivatives (OpenCV's kernels and border), taken only where they are summed;
    a derivative that sees a NaN counts as 0. The NaN count is over every pixel.

    Per row, three loops: the derivatives over the whole row (a contiguous loop that vectorises;
    half of them are not used), the terms of every other pixel (into a buffer: the divisions
    pipeline), and their sums in pixel order. The result is bit for bit that of one loop summing
    as it goes, in two thirds of its time (docs/performance.md).
    """
    h, w = jf.shape
    nan_px = 0
    for r in range(h):
        row = jf[r]
        n = 0
        for c in range(w):
            n += row[c] != row[c]
        nan_px += n
    nk = (w + 1) // 2
    gu = np.empty(w)
    gv = np.empty(w)
    t_re = np.empty(nk)
    t_im = np.empty(nk)
    t_e = np.empty(nk)
    re4 = 0.0
    im4 = 0.0
    e4 = 0.0
    for r in range(0, h, 2):
        xm = jf[_reflect101(r - 1, h)]
        x0 = jf[r]
        xp = jf[_reflect101(r + 1, h)]
        for c in range(1, w - 1):
            gu[c] = (
                3.0 * (xm[c + 1] - xm[c - 1]) + 10.0 * (x0[c + 1] - x0[c - 1]) + 3.0 * (xp[c + 1] - xp[c - 1])
            )
            gv[c] = 3.0 * (xp[c - 1] - xm[c - 1]) + 10.0 * (xp[c] - xm[c]) + 3.0 * (xp[c + 1] - xm[c + 1])
        for c in (0, w - 1):
            cm = _reflect101(c - 1, w)
            cp = _reflect101(c + 1, w)
            gu[c] = 3.0 * (xm[cp] - xm[cm]) + 10.0 * (x0[cp] - x0[cm]) + 3.0 * (xp[cp] - xp[cm])
            gv[c] = 3.0 * (xp[cm] - xm[cm]) + 10.0 * (xp[c] - xm[c]) + 3.0 * (xp[cp] - xm[cp])
        for k in range(nk):
            u = gu[2 * k]
            v = gv[2 * k]
            if u != u:
                u = 0.0
            if v != v:
                v = 0.0
            guu = u * u
            gvv = v * v
            a = guu - gvv
            b = 2.0 * u * v
            inv = 1.0 / (guu + gvv + 1e-3)
            t_re[k] = (a * a - b * b) * inv
            t_im[k] = 2.0 * a * b * inv
            t_e[k] = guu + gvv
        for k in range(nk):
            re4 += t_re[k]
            im4 += t_im[k]
            e4 += t_e[k]
    out = np.empty(4)
    out[0] = re4
    out[1] = im4
    out[2] = e4
    out[3] = nan_px
    return out


@_kernel
def _blocks(s: np.ndarray, c: np.ndarray, p: int) -> np.ndarray:
    """Per block the mean profile's fundamental: phase (tiles) and amplitude × √pixels.

    Sums divided by pixel counts per bin make the fold exact for any block size (no leakage from
    the harmonics of a thin line). A block needs every phase bin covered and 4 pixels a bin.
    """
    nf, _, nt = s.shape
    out = np.zeros((8, nf, nt))
    cos_k = np.empty(p)  # the carrier e^(−2πik/P), once for every block
    sin_k = np.empty(p)
    for k in range(p):
        ang = -2.0 * math.pi * k / p
        cos_k[k] = math.cos(ang)
        sin_k[k] = math.sin(ang)
    for fb in range(nf):
        for tb in range(nt):
            count = 0.0
            covered = 0
            re = 0.0
            im = 0.0
            for k in range(p):
                ck = c[fb, k, tb]
                count += ck
                if ck > 0.5:
                    covered += 1
                prof = s[fb, k, tb] / max(ck, 1e-9)
                re += prof * cos_k[k]
                im += prof * sin_k[k]
            out[2, fb, tb] = count
            if covered == p and count >= 4 * p:
                out[0, fb, tb] = math.atan2(im, re) / (2.0 * math.pi)
                out[1, fb, tb] = math.hypot(re, im) / p * math.sqrt(count)
    return out


FIT_SIZE = 33  # robust_fit's output length


@_kernel
def robust_fit(
    f1: np.ndarray,
    f2: np.ndarray,
    p: float,
    min_blocks: int,
    min_blocks_total: int,
    nt1: int = 1,
    nt2: int = 1,
    tie: int = 0,
    g_known: int = 0,
    g1_known: float = 0.0,
    g2_known: float = 0.0,
) -> np.ndarray:
    """Weighted robust least squares of both families' block phases (see TileObserver._fit).

    Returns FIT_SIZE values: [status, Y1, Y2, δ, se(Y1), se(Y2), se(δ), σ², Σw/n, α1, α2,
    se(α1), se(α2), G1, G2, G3, line residual, its band's blocks, within-band noise, Gα1, Gα2,
    σ²_band, Σw]: status 0 is a fit; 1: too few
    blocks; 2: no usable weight; 3: singular normal equations. α: the families' scale errors (the
    phase drifts α·q: the true period is P/(1 + α) working pixels). G: the worst-case gains
    Σ_i |∂Y1/∂φ_i|, Σ_i |∂Y2/∂φ_i|, Σ_i |∂δ/∂φ_i| (Gα1, Gα2: of α1, α2) of the linear estimator at the final weights:
    block phases φ_i each off by at most ε move Y1 by at most G1·ε (line offsets of a laid
    floor). Line residual: the largest |weighted median residual| over the fold bands with at
    least two fitted blocks (a fold band holds one grout line; the median over its tangent bands
    is that line's offset from the fitted lattice, which a stain in one block does not make):
    `nt1`, `nt2` tangent bands a fold band (blocks i·nt .. i·nt + nt − 1 share fold band i).
    Within-band noise: the robust scale (1.4826 × weighted median) of the blocks' residuals about
    their band's median (the median block itself left out), which a line offset does not inflate
    (σ² does). σ²_band: σ²'s counterpart about each band's weighted mean residual (final weights, a
    band's mean and two of the fit's parameters being the degrees of freedom it takes), and Σw the
    final weights' sum: with them the caller can tell the noise in σ² from what line offsets within
    a tolerance put there.
    `tie` 1 (2): family 1's (2's) phase drift is the other family's scale error, one α for both
    (square pixels), for a family whose blocks lie in one fold band and so cannot measure its
    own; its α slot then holds 0 (its Gα too) and the other's the shared scale error.
    `g_known` 1: the perspective (g1, g2) is the calibrated camera's, given in the grid frame, and
    is not fitted: its terms are taken off the phases. Slots 23–24 hold the perspective the frame
    shows and 31–32 its standard errors: the fitted g, or with g given, the given g plus what the
    residuals still hold (the free fit's g at the same weights), so a camera tilted off its
    calibration shows. 25–30: the responses ∂Y1/∂g1, ∂Y1/∂g2, ∂Y2/∂g1, ∂Y2/∂g2, ∂δ/∂g1, ∂δ/∂g2 of
    the estimator at its final weights with g given (0 when g is fitted: it absorbs any g), so a
    given g off by Δg moves Y1 by ∂Y1/∂g·Δg.
    """
    out = np.zeros(FIT_SIZE)
    k1 = f1.shape[1]
    k2 = f2.shape[1]
    n = k1 + k2
    nb1 = 0
    nb2 = 0
    for i in range(k1):
        if f1[1, i] > 0:
            nb1 += 1
    for i in range(k2):
        if f2[1, i] > 0:
            nb2 += 1
    if min(nb1, nb2) < min_blocks or nb1 + nb2 < min_blocks_total:
        out[0] = 1
        return out
    w = np.empty(n)
    for i in range(k1):
        w[i] = f1[1, i] * f1[1, i]
    for i in range(k2):
        w[k1 + i] = f2[1, i] * f2[1, i]
    w_sum = w.sum()
    if not (math.isfinite(w_sum) and w_sum > 0):
        out[0] = 2
        return out
    ref1 = _circ_mean(f1[0], w[:k1])
    ref2 = _circ_mean(f2[0], w[k1:])
    # Design: family 1 Y1 + α1·E[q1] − δ·E[q2] − g1·E[q1²] − g2·E[q1·q2];
    #         family 2 Y2 + α2·E[q2] + δ·E[q1] − g1·E[q1·q2] − g2·E[q2²]  (q in tiles: /P).
    d = np.zeros((n, 7))
    obs = np.empty(n)
    p2 = p * p
    a1_col = 3 if tie == 1 else 1  # the column of family 1's scale error
    a2_col = 1 if tie == 2 else 3
    # Parameters no row uses (bit k: column k), solved to 0: the tied family's own α, a known g.
    fixed = 2 if tie == 1 else (8 if tie == 2 else 0)
    if g_known:
        fixed |= 96
    for i in range(k1):
        d[i, 0] = 1.0
        d[i, a1_col] = f1[3, i] / p
        d[i, 4] = -f1[4, i] / p
        d[i, 5] = -f1[5, i] / p2
        d[i, 6] = -f1[6, i] / p2
        obs[i] = _wrap_half(f1[0, i] - ref1)
    for i in range(k2):
        j = k1 + i
        d[j, 2] = 1.0
        d[j, a2_col] = f2[3, i] / p
        d[j, 4] = f2[4, i] / p
        d[j, 5] = -f2[6, i] / p2
        d[j, 6] = -f2[5, i] / p2
        obs[j] = _wrap_half(f2[0, i] - ref2)
    dg = np.zeros((n, 2))
    if g_known:
        for i in range(n):
            dg[i, 0] = d[i, 5]
            dg[i, 1] = d[i, 6]
            obs[i] -= d[i, 5] * g1_known + d[i, 6] * g2_known
            d[i, 5] = 0.0
            d[i, 6] = 0.0
    w_max = w.max()
    base = w / w_max
    weights = base.copy()
    sol = np.zeros(7)
    resid = np.empty(n)
    for _ in range(3):
        ok = _solve_normal(d, weights, obs, sol, fixed)
        if not ok:
            out[0] = 3
            return out
        for i in range(n):
            acc = 0.0
            for k in range(7):
                acc += d[i, k] * sol[k]
            resid[i] = obs[i] - acc
        # Robust reweighting (Cauchy) against blocks spoiled by a shadow edge or a stain.
        scale = max(_weighted_median(np.abs(resid), base) * 1.4826, 1e-4)
        inv = 1.0 / (2.5 * scale)
        for i in range(n):
            u = resid[i] * inv
            weights[i] = base[i] / (1.0 + u * u)
    inv = np.empty((7, 7))
    if not _normal_inverse(d, weights, inv, fixed):
        out[0] = 3
        return out
    dof = max(n - 7, 1)
    sigma2 = 0.0
    for i in range(n):
        sigma2 += weights[i] * resid[i] * resid[i]
    sigma2 /= dof
    out[1] = ref1 + sol[0]
    out[2] = ref2 + sol[2]
    out[3] = sol[4]
    out[4] = math.sqrt(max(inv[0, 0] * sigma2, 0.0))
    out[5] = math.sqrt(max(inv[2, 2] * sigma2, 0.0))
    out[6] = math.sqrt(max(inv[4, 4] * sigma2, 0.0))
    out[7] = sigma2
    out[8] = w_sum / n
    out[9] = sol[1]
    out[10] = sol[3]
    out[11] = math.sqrt(max(inv[1, 1] * sigma2, 0.0))
    out[12] = math.sqrt(max(inv[3, 3] * sigma2, 0.0))
    # Each estimate's coefficients c_i on the block phases: G = Σ|c_i| and, with g given, its
    # response to g, h = Σ c_i·∂φ_i/∂g (the given g's terms were taken off the phases, so a given g
    # too large by Δg moves the estimate by −h·Δg).
    for slot, r, h_slot in ((13, 0, 25), (14, 2, 27), (15, 4, 29), (19, 1, -1), (20, 3, -1)):
        g = 0.0
        h1 = 0.0
        h2 = 0.0
        for i in range(n):
            acc = 0.0
            for k in range(7):
                acc += inv[r, k] * d[i, k]
            acc *= weights[i]
            g += abs(acc)
            h1 += acc * dg[i, 0]
            h2 += acc * dg[i, 1]
        out[slot] = g
        if g_known and h_slot >= 0:
            out[h_slot] = -h1
            out[h_slot + 1] = -h2
    if g_known:
        # What perspective the residuals still hold (the free fit's g less the given one, at these
        # weights, Frisch–Waugh): with the residuals orthogonal to the fitted columns, Δg solves
        # (GᵀWG − PᵀA⁻¹P)·Δg = GᵀW·r, P = DᵀWG, G the perspective's columns.
        gwg = np.zeros((2, 2))
        gwr = np.zeros(2)
        pm = np.zeros((7, 2))
        for i in range(n):
            wi = weights[i]
            for a in range(2):
                gwr[a] += dg[i, a] * wi * resid[i]
                for b in range(2):
                    gwg[a, b] += dg[i, a] * wi * dg[i, b]
                for k in range(7):
                    pm[k, a] += d[i, k] * wi * dg[i, a]
        for a in range(2):
            for b in range(2):
                acc = 0.0
                for k in range(7):
                    for k2 in range(7):
                        acc += pm[k, a] * inv[k, k2] * pm[k2, b]
                gwg[a, b] -= acc
        det = gwg[0, 0] * gwg[1, 1] - gwg[0, 1] * gwg[1, 0]
        if det > 0.0 and math.isfinite(det):
            i00, i11, i01 = gwg[1, 1] / det, gwg[0, 0] / det, -gwg[0, 1] / det
            dg1 = i00 * gwr[0] + i01 * gwr[1]
            dg2 = i01 * gwr[0] + i11 * gwr[1]
            out[23] = g1_known + dg1
            out[24] = g2_known + dg2
            # The free fit's residual mean square: σ² less what Δg explains (a tilt off its
            # calibration inflates σ², and with it the very standard errors that should show it).
            s2 = max((sigma2 * dof - (dg1 * gwr[0] + dg2 * gwr[1])) / max(dof - 2, 1), 0.0)
            out[31] = math.sqrt(max(i00 * s2, 0.0))
            out[32] = math.sqrt(max(i11 * s2, 0.0))
        else:
            out[23] = g1_known
            out[24] = g2_known
            out[31] = math.inf
            out[32] = math.inf
    else:
        out[23] = sol[5]
        out[24] = sol[6]
        out[31] = math.sqrt(max(inv[5, 5] * sigma2, 0.0))
        out[32] = math.sqrt(max(inv[6, 6] * sigma2, 0.0))
    worst = 0.0
    worst_n = 0.0
    # Each fitted block's residual about its band's median: noise and texture, not line offsets.
    spread = np.zeros(n)
    spread_w = np.zeros(n)
    band_ss = 0.0
    band_used = 0
    band_n = 0
    for fam in range(2):
        k0 = 0 if fam == 0 else k1
        kf = k1 if fam == 0 else k2
        nt = max(nt1 if fam == 0 else nt2, 1)
        for b0 in range(0, kf, nt):
            m = 0
            for i in range(b0, min(b0 + nt, kf)):
                if base[k0 + i] > 0:
                    m += 1
            if m < 2:
                continue
            vals = np.empty(m)
            wts = np.empty(m)
            m = 0
            for i in range(b0, min(b0 + nt, kf)):
                if base[k0 + i] > 0:
                    vals[m] = resid[k0 + i]
                    wts[m] = base[k0 + i]
                    m += 1
            med = _weighted_median(vals, wts)
            # The band's weighted mean residual (final weights) and the spread about it.
            sw = 0.0
            swr = 0.0
            for i in range(b0, min(b0 + nt, kf)):
                if base[k0 + i] > 0:
                    sw += weights[k0 + i]
                    swr += weights[k0 + i] * resid[k0 + i]
            if sw > 0:
                mean_r = swr / sw
                for i in range(b0, min(b0 + nt, kf)):
                    if base[k0 + i] > 0:
                        dv = resid[k0 + i] - mean_r
                        band_ss += weights[k0 + i] * dv * dv
                band_used += m
                band_n += 1
            # The block that is the median deviates from it by exactly 0: counted, a band of two or
            # three blocks gives the spread a zero for every one or two deviations, and its median
            # says the noise is far below what the blocks show (a line then seems far off the
            # lattice). In a band of four or more the zero is a quarter or less, as in a median's own
            # sampling, and the deviations the fit's response to an offset line spreads over the
            # other bands stay out of the figure.
            at_median = m <= 3
            for i in range(b0, min(b0 + nt, kf)):
                if base[k0 + i] > 0:
                    if at_median and resid[k0 + i] == med:
                        at_median = False
                        continue
                    spread[k0 + i] = abs(resid[k0 + i] - med)
                    spread_w[k0 + i] = base[k0 + i]
            # The line's offset as evidence: the median, which one spoiled block (a stain, an
            # unmasked shadow edge) cannot move in a band of three or more; in a band of two it is
            # one block's figure, so there both blocks must show the offset (the smaller of two of
            # one sign, else none).
            line = med
            if m == 2:
                line = 0.0 if vals[0] * vals[1] <= 0.0 else min(abs(vals[0]), abs(vals[1]))
            if abs(line) > worst:
                worst = abs(line)
                worst_n = m
    out[16] = worst
    out[17] = worst_n
    out[18] = 1.4826 * _weighted_median(spread, spread_w) if spread_w.sum() > 0 else math.sqrt(sigma2)
    band_dof = band_used - band_n - 2
    out[21] = band_ss / band_dof if band_dof > 0 else sigma2
    out[22] = weights.sum()
    return out


@_kernel
def _normal_matrix(d: np.ndarray, weights: np.ndarray, fixed: int) -> np.ndarray:
    """DᵀWD; the parameters in bit mask `fixed` (robust_fit's tied scale and known perspective,
    which no row uses) get a unit diagonal, so that they solve to 0."""
    n, m = d.shape
    a = np.zeros((m, m))
    for i in range(n):
        wi = weights[i]
        for r in range(m):
            v = wi * d[i, r]
            if v != 0.0:
                for c in range(m):
                    a[r, c] += v * d[i, c]
    for k in range(m):
        if (fixed >> k) & 1:
            a[k, k] = 1.0
    return a


@_kernel
def _lu(a: np.ndarray, perm: np.ndarray) -> bool:
    """In-place LU with partial pivoting (LAPACK's getrf, unblocked); False if singular."""
    m = a.shape[0]
    for k in range(m):
        perm[k] = k
    for k in range(m):
        piv = k
        big = abs(a[k, k])
        for r in range(k + 1, m):
            if abs(a[r, k]) > big:
                big = abs(a[r, k])
                piv = r
        if big == 0.0 or not math.isfinite(big):
            return False
        if piv != k:
            for c in range(m):
                tmp = a[k, c]
                a[k, c] = a[piv, c]
                a[piv, c] = tmp
            tmp_i = perm[k]
            perm[k] = perm[piv]
            perm[piv] = tmp_i
        for r in range(k + 1, m):
            a[r, k] /= a[k, k]
            f = a[r, k]
            if f != 0.0:
                for c in range(k + 1, m):
                    a[r, c] -= f * a[k, c]
    return True


@_kernel
def _lu_solve(lu: np.ndarray, perm: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:
    m = lu.shape[0]
    for r in range(m):
        x[r] = b[perm[r]]
    for r in range(m):
        for c in range(r):
            x[r] -= lu[r, c] * x[c]
    for r in range(m - 1, -1, -1):
        for c in range(r + 1, m):
            x[r] -= lu[r, c] * x[c]
        x[r] /= lu[r, r]


@_kernel
def _solve_normal(d: np.ndarray, weights: np.ndarray, obs: np.ndarray, sol: np.ndarray, fixed: int) -> bool:
    """sol = (DᵀWD)⁻¹ DᵀW obs; False if the normal matrix is singular."""
    n, m = d.shape
    a = _normal_matrix(d, weights, fixed)
    rhs = np.zeros(m)
    for i in range(n):
        v = weights[i] * obs[i]
        for r in range(m):
            rhs[r] += d[i, r] * v
    perm = np.empty(m, dtype=np.int64)
    if not _lu(a, perm):
        return False
    _lu_solve(a, perm, rhs, sol)
    for k in range(m):
        if not math.isfinite(sol[k]):
            return False
    return True


@_kernel
def _normal_inverse(d: np.ndarray, weights: np.ndarray, inv: np.ndarray, fixed: int) -> bool:
    """(DᵀWD)⁻¹ into `inv` (its diagonal: the parameters' unit variances); False if singular."""
    m = d.shape[1]
    a = _normal_matrix(d, weights, fixed)
    perm = np.empty(m, dtype=np.int64)
    if not _lu(a, perm):
        return False
    e = np.zeros(m)
    x = np.empty(m)
    for k in range(m):
        e[:] = 0.0
        e[k] = 1.0
        _lu_solve(a, perm, e, x)
        for r in range(m):
            inv[r, k] = x[r]
    return True


@_kernel
def _circ_mean(phase_tiles: np.ndarray, weights: np.ndarray) -> float:
    re = 0.0
    im = 0.0
    for i in range(phase_tiles.size):
        ang = 2.0 * math.pi * phase_tiles[i]
        re += weights[i] * math.cos(ang)
        im += weights[i] * math.sin(ang)
    return math.atan2(im, re) / (2.0 * math.pi)


@_kernel
def _wrap_half(v: float) -> float:
    return (v + 0.5) % 1.0 - 0.5


@_kernel
def _weighted_median(v: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(v)
    half = 0.5 * w.sum()
    acc = 0.0
    for k in range(order.size):
        acc += w[order[k]]
        if acc >= half:
            return v[order[k]]
    return v[order[-1]]


_WARM = False
# What a cold compile of every kernel takes on a 2-core machine, order of magnitude (the status
# line says it before the wait; the measured time follows it).
COMPILE_ESTIMATE_S = 20


def cache_is_cold() -> bool:
    """True when `warm_up()` will compile rather than load: an entry kernel has no cached machine
    code for this source (none yet, or the file changed since). Reads numba's cache index only;
    where numba keeps no cache (or its layout is not the one known here) says False: no promise
    of a wait that may not come."""
    if _WARM:
        return False
    for fn in (orientation_sums, fold_families, robust_fit):
        try:
            if fn._cache._cache_file._load_index():
                continue
        except (AttributeError, OSError):
            return False
        return True
    return False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, on toy input: a node then spends its
    seconds of compiling at start, not on its first frame. Once per process."""
    global _WARM
    if _WARM:
        return
    p = 8
    g = np.ones((2 * p, 2 * p), dtype=np.float32)
    rows = np.arange(2 * p) % p
    zeros = np.zeros(2 * p, dtype=np.int64)
    orientation_sums(g)
    fam1, fam2 = fold_families(g, p, p, p, zeros, rows, zeros, zeros, zeros, rows, 1, 1, 1, 1, True)
    robust_fit(fam1.reshape(8, -1), fam2.reshape(8, -1), float(p), 1, 2)
    _WARM = True
