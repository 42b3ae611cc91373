"""What the floor looks like, and what in a frame is not floor (the appearance step, `appearance`,
and the observer's outlier retry call these).

Appearances (config `tiles.appearance`):
- dark_grout: thin dark lines between light tiles (the simulator's floor, most tiled floors);
- light_grout: thin light lines between dark tiles;
- chessboard: tiles alternating dark and light with no grout; the lattice lines are the step edges
  between them;
- auto: detected per frame (`detect_appearance`).

Every appearance puts gradient energy on the lattice lines (a thin line's two edges straddle its
centre symmetrically, a chessboard's one edge lies on it), so the fold and the fit are the same for
all. What differs is the shadow handling: the shadow-edge mask looks for step edges in the light,
and a chessboard's own edges are such steps, so on a chessboard it looks for them in the light
carried by its light tiles instead (`chessboard_light`), where the board's pattern is gone.

Outliers inside the frame (text, stains, a shoe, a cable) are blocks whose phases disagree with
the lattice the others agree on (`reject_outlier_blocks`): dropped, so that the bound describes the
lattice, not the clutter.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

APPEARANCES = ("auto", "dark_grout", "light_grout", "chessboard")

# A chessboard's log image less its local mean (over half a tile) is two-valued: kurtosis ~1–2.
# Thin lines give a heavy tail (kurtosis well above 3); a shadow edge in a grout floor adds a few
# steps to a heavy-tailed distribution and keeps it above this.
_CHESSBOARD_KURTOSIS = 2.2
# ...and balanced: about as much of it below its mean as above (a thin line's share is ≲ 25 %).
_CHESSBOARD_DARK_SHARE = (0.3, 0.7)
# A frame with less contrast than this (log units, standard deviation of the detail) is too flat
# to say: it keeps the default appearance.
_MIN_DETAIL = 0.02


def detect_appearance(low: np.ndarray, period_px: float) -> str:
    """The floor's appearance in a low-resolution grey frame `low` (uint8) whose tile is
    `period_px` pixels: the detail of its log image (less the local mean over a tile) is
    two-valued and balanced on a chessboard, skewed dark on dark grout and light on light grout.
    Independent of the grid's orientation and of slow illumination (log, local mean)."""
    ll = cv2.log(low.astype(np.float32) + np.float32(8.0))
    sigma = max(0.5 * period_px, 1.0)
    detail = ll - cv2.GaussianBlur(ll, (0, 0), sigma)
    d = detail - np.float32(cv2.mean(detail)[0])
    d2 = d * d
    m2 = cv2.mean(d2)[0]
    if not m2 > _MIN_DETAIL * _MIN_DETAIL:
        return "dark_grout"
    kurt = cv2.mean(d2 * d2)[0] / (m2 * m2)
    dark_share = cv2.countNonZero((d < 0).view(np.uint8)) / d.size
    if kurt < _CHESSBOARD_KURTOSIS and _CHESSBOARD_DARK_SHARE[0] < dark_share < _CHESSBOARD_DARK_SHARE[1]:
        return "chessboard"
    skew = cv2.mean(d2 * d)[0] / m2**1.5
    return "light_grout" if skew > 0.0 else "dark_grout"


def chessboard_light(low: np.ndarray, period_px: float) -> np.ndarray:
    """The light a chessboard's light tiles carry, as a uint8 frame without the board's edges.

    Any window wider than a tile holds part of a light tile, so a grey-level dilation (local
    maximum) over 1.25 tiles replaces every dark tile by its light neighbours' level; an erosion
    of half that then brings a shadow's edge back to where it is (a dilation moves it out by the
    element's half-width). A shadow's step survives (it darkens both colours); the board's steps do not.
    """
    k = max(3, 2 * int(round(0.625 * period_px)) + 1)
    lit = cv2.dilate(low, np.ones((k, k), np.uint8))
    k2 = max(3, 2 * int(round(0.3125 * period_px)) + 1)
    return cv2.erode(lit, np.ones((k2, k2), np.uint8))


# Half-width of the band the shadow mask drops about a shadow's edge on a chessboard (the vision's
# is 0.4 tile): the light frame (chessboard_light) places an edge only to within the dilation's
# and the erosion's difference (~0.3 tile), and what is left of a dark object's edge outside the
# band (a step of the board's full contrast, in any direction) biases every block it crosses.
CHESSBOARD_EDGE_HALF_WIDTH_TILES = 0.9
# The bound's factor for a chessboard frame with a band dropped (the vision's is 1.25 for a
# shadow on grout): the object's edge is placed less exactly, so the blocks beside the band keep
# more of its bias, coherent between neighbours, which the residuals under-report (calibrated on
# the real corpus's dark blob: `tileloc bench vision --real`, whose worst error/bound it keeps below 1).
CHESSBOARD_SHADED_FACTOR = 1.6

# Objects on a grout floor (`object_mask`): pixels this much darker (a ratio of their grey level
# to the floor's level about them) than the floor, or brighter. The simulator's dark grout is ≥ 0.44
# of its marbled tiles once blurred, and nothing on its floor is brighter than 1.17 of them (the
# default scenario's frames), while a shoe, a cable or dark tape is ≲ 0.3 at its core and a sheet
# of paper ~1.35: thresholds between, with a margin either side.
_OBJECT_DARK_RATIO = 0.36
_OBJECT_BRIGHT_RATIO = 1.22
# The floor's level about a pixel: the median over this many tiles (at the shadow mask's low
# resolution), which an object up to half its area does not move.
_OBJECT_LEVEL_WINDOW_TILES = 3.0
# The band kept off an object's outline (its blurred edge, the derivative kernels' reach), in tiles.
_OBJECT_MARGIN_TILES = 0.12
# The bound's factor for a frame read with objects masked: what is left of their edges beyond the
# margin (the soft blur tail of a dark shoe on light tiles) is alike in neighbouring blocks.
OBJECT_BOUND_FACTOR = 1.6


def object_mask(work: np.ndarray, period_px: float, appearance: str = "dark_grout") -> np.ndarray | None:
    """Where a grout floor's working frame `work` (uint8, a tile `period_px` pixels) shows
    something that is not the floor (a sheet, a shoe, a cable, tape), as a boolean mask with a
    margin, or None where it shows nothing.

    A grout floor has two levels, its tiles' and its grout's, and the grout is thin: the median
    over a few tiles is the tiles' level, whatever the light does over that distance. An object is
    what lies well outside the floor's own range about it: darker than any grout (a dark blob, a
    cable, tape) or brighter than the tiles (paper); such a region disagrees with the lattice,
    and folded with it its edges bias every block they cross. On light grout the grout itself is
    brighter than the tiles, so only what is darker counts; not for a chessboard, whose dark tiles
    are half its floor (None)."""
    if appearance not in ("dark_grout", "light_grout"):
        return None
    f = max(1, min(8, int(period_px) // 6))
    h, w = work.shape[0] // f, work.shape[1] // f
    low = cv2.resize(work, (w, h), interpolation=cv2.INTER_AREA)
    k = 2 * int(0.5 * _OBJECT_LEVEL_WINDOW_TILES * period_px / f) + 1
    k = min(k, 2 * (min(h, w) // 2) - 1)
    if k < 3:
        return None
    level = cv2.resize(cv2.medianBlur(low, k), (work.shape[1], work.shape[0]), interpolation=cv2.INTER_LINEAR)
    # Ratios on the log's offset (as the vision's log frame), so near-black levels stay bounded:
    # (g + 8) < r·(level + 8) as a uint8 threshold image (saturating: no pixel passes a 0 or a 255).
    dark = cv2.convertScaleAbs(level, alpha=_OBJECT_DARK_RATIO, beta=8.0 * (_OBJECT_DARK_RATIO - 1.0))
    hit = cv2.compare(work, dark, cv2.CMP_LT)
    if appearance == "dark_grout":
        bright = cv2.convertScaleAbs(
            level, alpha=_OBJECT_BRIGHT_RATIO, beta=8.0 * (_OBJECT_BRIGHT_RATIO - 1.0)
        )
        hit = cv2.bitwise_or(hit, cv2.compare(work, bright, cv2.CMP_GT))
    if cv2.countNonZero(hit) == 0:
        return None
    r = 2 * int(math.ceil(_OBJECT_MARGIN_TILES * period_px)) + 1
    grown = cv2.dilate(hit, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (r, r)))
    return grown.astype(bool)


# Outlier blocks: a block whose phase lies this many robust standard deviations off the lattice
# the others fit, and at least this far in tiles (noise of a clean frame's blocks is ~0.002 tile),
# is not the lattice's.
_OUTLIER_K = 3.0
_OUTLIER_FLOOR_TILES = 0.004
# Blocks whose fundamental per pixel is this small a share of the frame's median carry no lattice
# (a dark blob, a sheet of paper over the floor).
_MIN_AMPLITUDE_SHARE = 0.15
_OUTLIER_ROUNDS = 3
# The bound's factor for a fit of the blocks left after outliers were dropped: what clutter is
# left in them (a stroke of text at a block's edge, the end of a cable) is below the rejection's
# threshold in each block but alike in neighbours, which the residuals under-report.
OUTLIER_BOUND_FACTOR = 1.6


def _design(fam1: np.ndarray, fam2: np.ndarray, p: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The phase fit's design (as `tileloc.vision.fit.robust_fit`: offsets, scales, rotation, perspective),
    the block phases (tiles, about each family's circular mean) and the weights (amplitude²)."""
    f1 = fam1.reshape(fam1.shape[0], -1)
    f2 = fam2.reshape(fam2.shape[0], -1)
    k1, k2 = f1.shape[1], f2.shape[1]
    d = np.zeros((k1 + k2, 7))
    d[:k1, 0] = 1.0
    d[:k1, 1] = f1[3] / p
    d[:k1, 4] = -f1[4] / p
    d[:k1, 5] = -f1[5] / (p * p)
    d[:k1, 6] = -f1[6] / (p * p)
    d[k1:, 2] = 1.0
    d[k1:, 3] = f2[3] / p
    d[k1:, 4] = f2[4] / p
    d[k1:, 5] = -f2[6] / (p * p)
    d[k1:, 6] = -f2[5] / (p * p)
    w = np.concatenate([f1[1] ** 2, f2[1] ** 2])
    phases = np.concatenate([f1[0], f2[0]])
    obs = np.empty_like(phases)
    for sl in (slice(0, k1), slice(k1, k1 + k2)):
        ww = w[sl]
        ang = 2 * math.pi * phases[sl]
        ref = math.atan2(float(np.sum(ww * np.sin(ang))), float(np.sum(ww * np.cos(ang)))) / (2 * math.pi)
        obs[sl] = (phases[sl] - ref + 0.5) % 1.0 - 0.5
    return d, np.nan_to_num(obs), np.nan_to_num(w)


def reject_outlier_blocks(fam1: np.ndarray, fam2: np.ndarray, p: float) -> tuple[np.ndarray, np.ndarray, int]:
    """The families' blocks with those that disagree with the lattice dropped (amplitude 0, which
    the fit skips), and how many were dropped.

    A block carries no lattice when its fundamental per pixel is a small share of the frame's
    median (covered: a blob, a sheet), and disagrees with it when its phase lies off the lattice
    the other blocks fit (weighted least squares of the same model as the vision's fit) by more
    than _OUTLIER_K robust standard deviations (1.4826 × the weighted median absolute residual)
    and _OUTLIER_FLOOR_TILES: text, a cable, a shoe's edge. Repeated (a gross outlier inflates the
    first round's scale), and never below the blocks the fit needs: the caller's fit decides then.
    """
    f1 = fam1.copy()
    f2 = fam2.copy()
    k1 = f1.reshape(f1.shape[0], -1).shape[1]
    amp = np.concatenate([f1.reshape(f1.shape[0], -1)[1], f2.reshape(f2.shape[0], -1)[1]])
    cnt = np.concatenate([f1.reshape(f1.shape[0], -1)[2], f2.reshape(f2.shape[0], -1)[2]])
    keep = np.isfinite(amp) & (amp > 0)
    if keep.sum() < 8:
        return fam1, fam2, 0
    per_px = np.where(cnt > 0, amp / np.maximum(cnt, 1.0), 0.0)
    keep &= per_px >= _MIN_AMPLITUDE_SHARE * float(np.median(per_px[keep]))
    d, obs, w = _design(f1, f2, p)
    for _ in range(_OUTLIER_ROUNDS):
        if keep.sum() < 10:
            break
        ww = np.where(keep, w, 0.0)
        sw = np.sqrt(ww)
        # Unused parameters (a family absent) solve to zero through the least-squares minimum norm.
        sol, *_ = np.linalg.lstsq(d * sw[:, None], obs * sw, rcond=None)
        res = np.abs(obs - d @ sol)
        order = np.argsort(res[keep])
        rk, wk = res[keep][order], ww[keep][order]
        cum = np.cumsum(wk)
        scale = 1.4826 * float(rk[np.searchsorted(cum, 0.5 * cum[-1])])
        bad = keep & (res > max(_OUTLIER_K * scale, _OUTLIER_FLOOR_TILES))
        if not bad.any():
            break
        keep &= ~bad
    dropped = int(((amp > 0) & ~keep).sum())
    if dropped == 0:
        return fam1, fam2, 0
    a1 = f1.reshape(f1.shape[0], -1)
    a2 = f2.reshape(f2.shape[0], -1)
    a1[1, ~keep[:k1]] = 0.0
    a2[1, ~keep[k1:]] = 0.0
    return f1, f2, dropped


# A chessboard pixel is clutter when it lies this share of the board's local contrast (half the
# step between its squares) off the board's own picture: past halfway to the other square's level.
_CHESS_CLUTTER_SHARE = 0.5
# Near a line the picture is the blur's and the phase's, not the board's: pixels within this many
# tiles of one are not tested (the margin then spreads what is found over them).
_CHESS_LINE_BAND_TILES = 0.1
# What is masked around each pixel found, in tiles: the lines it crosses, the derivatives' reach.
_CHESS_CLUTTER_MARGIN_TILES = 0.05
# Beyond this share of the frame masked, what is left is not the lattice's to read.
_CHESS_CLUTTER_MAX_SHARE = 0.5


def chessboard_clutter_mask(rot: np.ndarray, phases: tuple[float, float], p: int) -> np.ndarray | None:
    """Where a chessboard's grid frame `rot` (log grey levels, NaN: no data; a tile `p` pixels,
    grid-aligned) disagrees with the board's own picture at a fit's camera-frame `phases`, as a
    boolean mask with a margin; None where it shows nothing (or too much to leave a lattice).

    A chessboard is two levels in alternate squares, each smooth under the light: about any
    pixel, the mean over two tiles each way is the board's middle level m and the mean of the
    pixels' departures from it, signed by their square, its half-step a. What lies on the board
    (text, a cable, a shoe) is where a pixel is nearer the other square's level than its own,
    |rot − m − a·s| > _CHESS_CLUTTER_SHARE·|a|: found away from the lines, grown over them. Done
    twice, the second time without the first's clutter in m and a.
    """
    hr, wr = rot.shape
    rc, cc = (hr - 1) // 2, (wr - 1) // 2
    # The fold's convention (`fold.fold_mid_tile`): family 1's lines lie at rows rc − P·φ1 mod P,
    # family 2's at columns cc − P·φ2 mod P.
    rows = np.arange(hr) - (rc - p * phases[0])  # from a line of family 1
    cols = np.arange(wr) - (cc - p * phases[1])
    fr, fc = np.mod(rows, p), np.mod(cols, p)
    sign = ((-1.0) ** (np.floor(rows / p)[:, None] + np.floor(cols / p)[None, :])).astype(np.float32)
    band = _CHESS_LINE_BAND_TILES * p
    away = (np.minimum(fr, p - fr) > band)[:, None] & (np.minimum(fc, p - fc) > band)[None, :]
    valid = np.isfinite(rot)
    if not valid.any():
        return None
    k = 2 * p + 1  # two tiles each way: four squares, two of each level
    use = valid.copy()
    found = np.zeros_like(valid)
    for _ in range(2):
        w = use.astype(np.float32)
        x = np.where(use, rot, 0.0).astype(np.float32)
        n = cv2.boxFilter(w, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        n = np.maximum(n, 1.0)
        m = cv2.boxFilter(x, -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT) / n
        a = cv2.boxFilter(np.where(use, (rot - m) * sign, 0.0).astype(np.float32), -1, (k, k), normalize=False,
                          borderType=cv2.BORDER_CONSTANT) / n  # fmt: skip
        with np.errstate(invalid="ignore"):
            resid = np.abs(rot - m - a * sign)
            found = valid & away & (resid > _CHESS_CLUTTER_SHARE * np.abs(a))
        use = valid & ~found
    if not found.any():
        return None
    r = 2 * int(math.ceil((_CHESS_CLUTTER_MARGIN_TILES + _CHESS_LINE_BAND_TILES) * p)) + 1
    grown = cv2.dilate(found.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (r, r))).astype(
        bool
    )
    if np.count_nonzero(grown & valid) > _CHESS_CLUTTER_MAX_SHARE * np.count_nonzero(valid):
        return None
    return grown
