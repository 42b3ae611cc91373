"""What a fit promises (the bound) and when it cannot (the mismatch tests).

The bound is K standard errors of the fit plus a floor for the model error, plus the line
tolerance ε through the fit's worst-case gains G (`bound`); a frame whose bound would be too wide
is unreadable. The mismatch tests flag a frame whose scale or lines are not the model's
(`mismatch`): the localizer drops a flagged frame as an outlier.
"""

from __future__ import annotations

import math

from tileloc.vision.floor import CHESSBOARD_SHADED_FACTOR, OBJECT_BOUND_FACTOR, OUTLIER_BOUND_FACTOR
from tileloc.vision.types import FitSetup, FrameContext, Mismatch, Quality, Vec3

# Bound = K·(standard error of the fit) + floor; see `bound` for the calibration.
BOUND_K = 8.0
BOUND_FLOOR_PX = 0.2
# Heading: the fit's heading error is the most heavy-tailed (up to 13 standard errors in the
# harsh scenario); a wider heading bound costs the localizer nearly nothing (the compass bound is
# ~50× wider), so it gets a larger K and floor.
BOUND_K_HEADING = 12.0
BOUND_FLOOR_DEG = 0.05
# A frame with a shadow edge dropped: the blocks next to the band keep some of its bias,
# coherent over neighbouring blocks, which the residuals under-report: K × this factor.
BOUND_SHADED_FACTOR = 1.25
# Frames whose bound would exceed these are unreadable (None): a bound that wide says the fit
# does not describe the image (no grid, heavy occlusion), not that the grid is there but vague.
# The position limit leaves a frame with a third of it masked (a shoe on a chessboard and the band
# about its edge) readable, with a bound that holds (`tileloc bench vision --real`, blob20) and
# still narrows the set to a small part of a tile.
MAX_BOUND_TILES = 0.08
MAX_BOUND_DEG = 2.0  # with the heading K of 12 (×1.25 shadowed): what 1° was at K = 8
# Mismatch tests (`mismatch`): standard errors of the measured scale beyond the tolerance, and
# the robust residual scales (plus a pixel floor) beyond what the line tolerance allows a grout
# line's residual.
SCALE_K = 8.0
# Standard errors of the fitted perspective beyond which it is the view's, not the fit's noise
# (`perspective_beyond_model`).
PERSPECTIVE_K = 3.0
LINE_K = 8.0
LINE_FLOOR_PX = 0.5


def bound(
    setup: FitSetup,
    se: Vec3,
    gains: Vec3,
    ratio: float,
    ctx: FrameContext,
    quality: Quality,
    wide: bool = False,
) -> Vec3 | None:
    """Half-widths, or None when they would exceed MAX_BOUND_*: K standard errors of the fit plus
    a floor for the model error, plus the line tolerance ε through the fit's worst-case gains G
    (`tileloc.vision.fit.robust_fit`): block phases each off by up to ε move y1 by up to G1·ε
    (G ≥ 1; exactly 1 when the whole floor is shifted, more when neighbouring lines stray in
    opposite senses), the heading by up to G3·ε. `ratio`: the measured scale over px_per_tile
    (the pixel floor's tiles).

    Why G1 is ~1.5 and not 1, and why no smaller figure is a worst case of this estimator:
    y1 = Σ c_i φ_i at the final weights, so G1 = Σ|c_i| is attained (every φ_i off by
    ε·sign c_i), not merely an upper bound. Writing y1 as the phase at the blocks' centroid
    plus the lever arm times the slope only bounds it by Σ|c_centroid| + |Δq|·Σ|c_slope|,
    never less than Σ|c_i| (triangle inequality); the centroid sits within a few hundredths
    of a tile of the principal point, and the scale and heading terms alone give G ≈ 1.00–1.03.
    The excess is the perspective terms g: the value at q = 0 of a fit with a q² term weighs
    the view's edge blocks negatively (in one dimension on [−1, 1] the kernel is
    9/8 − 15/8·q², Σ|c| = 1.32). Any linear estimator unbiased under the same model (tilt
    included) has Σ|c| ≥ min ‖c‖₁ subject to Dᵀc = e, a linear program whose optimum on a
    640×480 view uses five to seven blocks, has about twice the standard error and is still 1.05–1.35.
    G falls to 1 only with the tilt known (calibrated, its tolerance bounding the bias) or
    under a narrower error model: lines straight across the view share one offset per fold
    band, G = Σ_bands |Σ_band c_i|, which a floor laid tile by tile does not guarantee.
    (G is the linearised fit's, at its final weights; the Cauchy reweighting, which it leaves
    out, damps blocks moved by more than the robust scale, as offsets near ε are.)

    The standard errors come from the fit's own residuals (robust scale), less what line offsets
    within ε put there (`noise_factor`: those are G·ε's), so they grow with
    noise, texture, blur and unmodelled distortion. K and the floors were calibrated on 4800
    frames of the robustness set (robustness.sample_case, seeds 10 and 11): no violations at
    K = 8 with floors of 0.2 px and 0.03°, 2 at K = 6 (0.04 %). What the fit cannot see
    (strong vignetting, tilt beyond the perspective model) is what the floor and K cover.
    Recalibrated with the sim's cameras (sim/scenarios seed, default at 120 and 160 px per
    tile, harsh; and harsh with the shadow from any side, 2 to 20 px penumbra): the heading
    error reached 0.96 of a K = 8, 0.03° bound and the position error of a shadowed frame
    0.9 of K = 8 (a shadow from above or below), hence the heading K and floor and the
    factor for shadowed frames (worst ratios then ~0.6 and ~0.75).
    """
    px_per_tile = setup.camera.px_per_tile
    shade = _shade_factor(ctx, float(quality.get("shaded_fraction", 0.0)))
    k = BOUND_K * setup.bound_scale * shade
    floor_pos = BOUND_FLOOR_PX / (ratio * px_per_tile) * setup.bound_scale
    b1 = k * se[0] + floor_pos
    b2 = k * se[1] + floor_pos
    k3 = BOUND_K_HEADING * setup.bound_scale * shade
    b3 = k3 * se[2] + math.radians(BOUND_FLOOR_DEG) * setup.bound_scale
    if not wide and (max(b1, b2) > MAX_BOUND_TILES or b3 > math.radians(MAX_BOUND_DEG)):
        return None  # too uncertain to be useful: call the frame unreadable
    eps = ctx.eps_tiles
    b1, b2, b3 = b1 + gains[0] * eps, b2 + gains[1] * eps, b3 + gains[2] * eps
    quality["bound_px"] = max(b1, b2) * px_per_tile
    return (b1, b2, b3)


def perspective_beyond_model(setup: FitSetup, quality: Quality, ratio: float) -> bool:
    """Whether the frame's perspective is beyond what the fit models, by its own evidence.

    The fit takes a feature at q (tiles from the principal point) to move by g·q² (perspective to
    first order); a view of a plane has q/(1 + g·q) − q = −g·q² + g²·q³ − …, so the model leaves
    g²·q³ out, largest at the view's corners. Beyond the model when that term at the corners is
    above the fit's residual scale (the residuals can be the perspective left out) and the
    perspective itself is significant (PERSPECTIVE_K of its standard errors: a fit gone wrong has
    a wide one). A downward camera within a few degrees, seeing a few tiles, is far inside it.
    """
    g = math.hypot(float(quality["perspective_u"]), float(quality["perspective_v"]))
    cam = setup.camera
    q_corner = 0.5 * math.hypot(cam.width, cam.height) / (ratio * cam.px_per_tile)
    left_out = g * g * q_corner**3
    significant = g > PERSPECTIVE_K * float(quality["perspective_se"])
    return significant and left_out > float(quality["residual_tiles"])


def _shade_factor(ctx: FrameContext, shaded_fraction: float) -> float:
    """K's factor for what the residuals under-report: a band dropped along a shadow edge (wider on
    a chessboard, whose object edges the mask places less exactly), and the clutter left in the
    blocks kept after outliers were dropped or objects masked (`tileloc.vision.floor`)."""
    shade = BOUND_SHADED_FACTOR if shaded_fraction > 0.0 else 1.0
    if shade > 1.0 and ctx.appearance == "chessboard":
        shade = CHESSBOARD_SHADED_FACTOR
    if ctx.outliers_dropped:
        shade = max(shade, OUTLIER_BOUND_FACTOR)
    if ctx.objects_masked:
        shade = max(shade, OBJECT_BOUND_FACTOR)
    return shade


def noise_factor(
    sigma2: float, sigma2_band: float, weight_sum: float, n_blocks: int, eps_tiles: float
) -> float:
    """The share of the fit's standard errors that is noise, not line offsets: ≤ 1.

    The standard errors scale with σ², the residuals' mean square, and lines off the lattice
    put their own share in the residuals, which the bound already covers through G·ε: counted
    again in K·se, a floor within its tolerance widens the bound twice. Offsets each within ε
    add at most ε²·Σw / dof to σ² (the fit's residuals are a projection of them). So the noise is
    taken as the larger of σ² less that, and σ²_band, the spread of the blocks about their own
    band's mean (a band holds one line each, so a line's offset is not in it), and never above
    σ²: with no line tolerance, or residuals beyond what it explains, the bound is the fit's.
    """
    eps = eps_tiles
    if eps <= 0.0 or not sigma2 > 0.0:
        return 1.0
    dof = max(n_blocks - 7, 1)
    noise2 = max(sigma2_band, sigma2 - eps * eps * weight_sum / dof)
    return math.sqrt(min(max(noise2, 0.0), sigma2) / sigma2)


def mismatch(setup: FitSetup, quality: Quality, residual: float, eps_tiles: float) -> Mismatch:
    """Why the frame's scale or its lines are not the model's (Mismatch.NONE: they are).

    SCALE: the measured scale is outside px_per_tile·(1 ± scale_tol) by more than SCALE_K of its
    standard errors. SCALES: the two line families measure scales further apart than line offsets
    within ε (through the fit's gains) and SCALE_K standard errors allow. LATTICE: a grout line (a
    fold band's median residual) lies farther from the fitted lattice than a floor within the line
    tolerance allows, ε·(1 + G) (its own offset and the fit's response to the others'), by more
    than noise (LINE_K × `residual`, the blocks' spread within their bands, plus LINE_FLOOR_PX).
    Only what is certainly outside is flagged. Sets quality["line_allowed_tiles"].
    """
    s0 = setup.camera.px_per_tile
    ratio = float(quality["scale_ratio"])
    excess = abs(ratio - 1.0) - setup.scale_tol - SCALE_K * float(quality["scale_se"])
    eps = eps_tiles
    allowed = eps * (1.0 + float(quality["line_gain"])) + LINE_K * residual + LINE_FLOOR_PX / (ratio * s0)
    reasons = Mismatch.NONE
    if excess > 0.0:
        reasons |= Mismatch.SCALE
    # A dropped shadow-edge band (or a masked object) cuts grout lines as a fold band's edge does (the observer's
    # mid-tile refold), and no refold undoes it: the line tests then have no evidence they can trust.
    unmasked = float(quality.get("shaded_fraction", 0.0)) == 0.0 and not quality.get("objects_masked", False)
    if unmasked and float(quality["line_residual_tiles"]) > allowed:
        reasons |= Mismatch.LATTICE
    if unmasked and abs(float(quality["scale_split"])) > float(quality["scale_split_allowed"]):
        reasons |= Mismatch.SCALES
    quality["line_allowed_tiles"] = allowed
    return reasons
