"""The fit (step 5): one smooth phase model of both families' block phases, and from it y.

Weighted robust LS of the local phases of both families (tile units; q_n, q_t moments in tiles):

    family 1: Y1_b = Y1 + α1·E[q1] − δ·E[q2] − g1·E[q1²] − g2·E[q1·q2]
    family 2: Y2_b = Y2 + α2·E[q2] + δ·E[q1] − g1·E[q1·q2] − g2·E[q2²]

α: scale errors, δ: heading correction (rad), g: perspective (an unmodelled tilt moves a feature
at q by q·(g·q)); block means of q and q² rather than block centres, so the intercepts are the
phases at the principal point itself. Scale cancels from y1, y2 (a phase is a pixel offset over
the period measured in the same frame): α measures the frame's own period, the true scale being
ratio·px_per_tile/(1 + α). The configured scale is a prior for the fold and a check
(`tileloc.vision.bound.mismatch`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from tileloc.geometry import wrap_half
from tileloc.vision import fit_kernels as fk
from tileloc.vision.bound import SCALE_K, bound, mismatch, noise_factor, perspective_beyond_model
from tileloc.vision.fold import BLOCK_ROWS
from tileloc.vision.types import FitSetup, FrameContext, Mismatch, Observation, Quality, Vec3, to_robot

# A frame falls back to fitting its own tilt when its perspective is this many standard errors
# beyond the calibration's tolerance: far fewer than SCALE_K, since a tilt off its calibration
# biases y (a scale error does not), and a fall-back costs only a wider bound, never a dropped frame
# (with a right calibration, |Δg| > 3 se in 2-D is ~1 % of frames).
TILT_K = 3.0
# Blocks (of ~BANDS²) with a complete fold below which the frame is unreadable: per line family
# (each family's own intercept and scale), and in all (the 7-parameter fit and its robust scale).
# A shadow edge along one family's lines masks a band 1–2 tiles wide that can leave that family
# only 4–5 whole blocks: still a well-posed fit when the other family has many.
MIN_BLOCKS = 4
MIN_BLOCKS_TOTAL = 12
# The kernel's failures as the frame's unreadable reasons (types.UNREADABLE_REASONS).
_FIT_FAILURES = {fk.TOO_FEW_BLOCKS: "too_little_lattice", fk.NO_WEIGHT: "no_weight", fk.SINGULAR: "degenerate_fit"}


class FitResult(NamedTuple):
    """What `robust_fit` measured (status OK) or why it could not (TOO_FEW_BLOCKS, NO_WEIGHT,
    SINGULAR; the figures are then 0).

    y1, y2: the intercepts (tiles, not wrapped); delta: the heading correction (rad); se_*: their
    standard errors. alpha1, alpha2: the families' scale errors (the phase drifts α·q: the true
    period is P/(1 + α) working pixels). gain_*: the worst-case gains Σ_i |∂·/∂φ_i| of the linear
    estimator at the final weights: block phases φ_i each off by at most ε move y1 by at most
    gain_y1·ε (line offsets of a laid floor). line_residual: the largest |weighted median
    residual| over the fold bands with at least two fitted blocks (a fold band holds one grout
    line; the median over its tangent bands is that line's offset from the fitted lattice, which a
    stain in one block does not make), line_blocks its band's. band_noise: the robust scale
    (1.4826 × weighted median) of the blocks' residuals about their band's median, which a line
    offset does not inflate (sigma2 does). sigma2_band: sigma2's counterpart about each band's
    weighted mean residual, weight_sum the final weights' sum: with them the caller can tell the
    noise in sigma2 from what line offsets within a tolerance put there. g1, g2, se_g1, se_g2:
    the perspective the frame shows (the fitted g, or with g given, the given g plus what the
    residuals still hold, so a camera tilted off its calibration shows). dy_dg: the responses
    (∂Y1/∂g1, ∂Y1/∂g2), (∂Y2/∂g1, ∂Y2/∂g2), (∂δ/∂g1, ∂δ/∂g2) at the final weights with g given (0
    when g is fitted: it absorbs any g), so a given g off by Δg moves Y1 by ∂Y1/∂g·Δg.
    """

    status: int
    y1: float
    y2: float
    delta: float
    se_y1: float
    se_y2: float
    se_delta: float
    sigma2: float
    w_mean: float
    alpha1: float
    alpha2: float
    se_alpha1: float
    se_alpha2: float
    gain_y1: float
    gain_y2: float
    gain_delta: float
    line_residual: float
    line_blocks: int
    band_noise: float
    gain_alpha1: float
    gain_alpha2: float
    sigma2_band: float
    weight_sum: float
    g1: float
    g2: float
    se_g1: float
    se_g2: float
    dy_dg: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]

    @classmethod
    def of(cls, out: np.ndarray) -> FitResult:
        """The kernel's output array, read by its named slots."""
        v = [float(x) for x in out]
        return cls(
            status=int(v[fk.STATUS]), y1=v[fk.Y1], y2=v[fk.Y2], delta=v[fk.DELTA],
            se_y1=v[fk.SE_Y1], se_y2=v[fk.SE_Y2], se_delta=v[fk.SE_DELTA], sigma2=v[fk.SIGMA2],
            w_mean=v[fk.W_MEAN], alpha1=v[fk.ALPHA1], alpha2=v[fk.ALPHA2],
            se_alpha1=v[fk.SE_ALPHA1], se_alpha2=v[fk.SE_ALPHA2], gain_y1=v[fk.GAIN_Y1],
            gain_y2=v[fk.GAIN_Y2], gain_delta=v[fk.GAIN_DELTA], line_residual=v[fk.LINE_RESIDUAL],
            line_blocks=int(v[fk.LINE_BLOCKS]), band_noise=v[fk.BAND_NOISE],
            gain_alpha1=v[fk.GAIN_ALPHA1], gain_alpha2=v[fk.GAIN_ALPHA2],
            sigma2_band=v[fk.SIGMA2_BAND], weight_sum=v[fk.WEIGHT_SUM], g1=v[fk.G1], g2=v[fk.G2],
            se_g1=v[fk.SE_G1], se_g2=v[fk.SE_G2],
            dy_dg=(
                (v[fk.DY1_DG1], v[fk.DY1_DG2]),
                (v[fk.DY2_DG1], v[fk.DY2_DG2]),
                (v[fk.DDELTA_DG1], v[fk.DDELTA_DG2]),
            ),
        )  # fmt: skip

    @property
    def ok(self) -> bool:
        return self.status == fk.OK


def robust_fit(
    f1: np.ndarray,
    f2: np.ndarray,
    p: float,
    min_blocks: int = MIN_BLOCKS,
    min_blocks_total: int = MIN_BLOCKS_TOTAL,
    nt1: int = 1,
    nt2: int = 1,
    tie: int = 0,
    perspective: tuple[float, float] | None = None,
) -> FitResult:
    """Weighted robust least squares of both families' block phases (the module docstring's model).

    `f1`, `f2`: (BLOCK_ROWS, blocks) arrays, the fold's blocks (`fold_families`) flattened;
    `nt1`, `nt2` tangent bands a fold band (blocks i·nt .. i·nt + nt − 1 share fold band i).
    `tie` 1 (2): family 1's (2's) phase drift is the other family's scale error, one α for both
    (square pixels), for a family whose blocks lie in one fold band and so cannot measure its
    own; its alpha then is 0 (its gain too) and the other's the shared scale error.
    `perspective`: the calibrated camera's (g1, g2), given in the grid frame, and not fitted: its
    terms are taken off the phases (None: fitted).
    """
    g_known = 0 if perspective is None else 1
    g1k, g2k = (0.0, 0.0) if perspective is None else perspective
    out = fk.robust_fit_kernel(f1, f2, p, min_blocks, min_blocks_total, nt1, nt2, tie, g_known, g1k, g2k)
    return FitResult.of(out)


class FrameFit(NamedTuple):
    """One frame's fit: the observation, the heading correction δ it made (rad), the scale it
    measured (relative to px_per_tile) and its camera-frame phases (Y1, Y2, tiles, unwrapped)."""

    obs: Observation
    heading_correction_rad: float
    scale_ratio: float
    phases: tuple[float, float]


class _Tilt(NamedTuple):
    """The calibrated tilt as the fit takes it: the perspective (grid frame) and its tolerance."""

    g: tuple[float, float]
    tol: float


class _Scale(NamedTuple):
    """Both families' scale errors after a tie, and the one scale error of the camera."""

    a1: float
    a2: float
    sa1: float
    sa2: float
    ga1: float
    ga2: float
    alpha: float
    se_alpha: float


def fit_frame(
    setup: FitSetup,
    fam1: np.ndarray,
    fam2: np.ndarray,
    theta0: float,
    ratio: float,
    ctx: FrameContext,
    tie: int = 0,
    use_tilt: bool = True,
) -> FrameFit | None:
    """The frame's observation from its fold at orientation theta0 and scale ratio × px_per_tile.

    `fam1`, `fam2`: the families' blocks as `fold_families` returns them. `tie`: see `robust_fit`
    (family 1 (2) lies in one fold band and takes the other's scale error). `use_tilt` False: fit
    the perspective as without a calibrated tilt (the frame showed the calibration to be wrong).
    None: too little of the grid visible (occlusion, shadow), a degenerate fit, or a bound too wide.
    """
    tilt = _tilt_in_grid(setup, theta0, ratio) if setup.tilt is not None and use_tilt else None
    fit = robust_fit(
        fam1.reshape(BLOCK_ROWS, -1),
        fam2.reshape(BLOCK_ROWS, -1),
        float(setup.period),
        MIN_BLOCKS,
        MIN_BLOCKS_TOTAL,
        fam1.shape[2],
        fam2.shape[2],
        tie,
        None if tilt is None else tilt.g,
    )
    if not fit.ok:
        ctx.unreadable.append(_FIT_FAILURES[fit.status])
        return None
    n_blocks = fam1.shape[1] * fam1.shape[2] + fam2.shape[1] * fam2.shape[2]
    noise = noise_factor(fit.sigma2, fit.sigma2_band, fit.weight_sum, n_blocks, ctx.eps_tiles)
    scale = _scale(fit, tie)
    measured = ratio / (1.0 + scale.alpha)
    quality = _quality(setup, fit, scale, measured, ctx)
    quality["noise_factor"] = noise
    ct, st = math.cos(theta0), math.sin(theta0)
    quality["perspective_u"] = st * fit.g1 - ct * fit.g2
    quality["perspective_v"] = -ct * fit.g1 - st * fit.g2
    quality["perspective_se"] = math.hypot(fit.se_g1, fit.se_g2)
    if tilt is not None:
        # The calibrated tilt is a check too: a frame that shows a perspective further from it
        # than its tolerance and TILT_K standard errors has a camera that is not as calibrated
        # (knocked, remounted). Its view is then the uncalibrated fit's, whose bound holds for
        # any tilt (a wider one), and it says so (quality["tilt_off"]): never the calibration's.
        gk1, gk2 = tilt.g
        excess = math.hypot(fit.g1 - gk1, fit.g2 - gk2) - tilt.tol - TILT_K * float(quality["perspective_se"])
        if excess > 0.0:
            res = fit_frame(setup, fam1, fam2, theta0, ratio, ctx, tie, use_tilt=False)
            if res is not None:
                res.obs.quality["tilt_off"] = True
                res.obs.quality["tilt_excess"] = excess
            return res
        quality["tilt_excess"] = excess
    se = (fit.se_y1 * noise, fit.se_y2 * noise, fit.se_delta * noise)
    gains = (fit.gain_y1, fit.gain_y2, fit.gain_delta)
    b = bound(setup, se, gains, measured, ctx, quality, wide=ctx.wide)
    beyond = Mismatch.NONE
    if b is None and ctx.flag_perspective and perspective_beyond_model(setup, quality, measured):
        # Not a vague lattice but one the model cannot describe: a counted rejection, with the
        # bound the fit would give (not promised), rather than a frame that shows nothing.
        b = bound(setup, se, gains, measured, ctx, quality, wide=True)
        beyond = Mismatch.PERSPECTIVE
    if b is not None and tilt is not None:
        b = _with_tilt_bias(setup, b, fit, tilt.tol, quality)
    if b is None:
        ctx.unreadable.append("bound_too_wide")
        return None
    flags = mismatch(setup, quality, fit.band_noise, ctx.eps_tiles) | beyond
    y = (wrap_half(fit.y1), wrap_half(fit.y2), theta0 + fit.delta)  # δ' was fitted per tile of q: δ
    obs = to_robot(setup.camera, y, b, quality, flags)
    return FrameFit(obs, fit.delta, measured, (fit.y1, fit.y2))


def _tilt_in_grid(setup: FitSetup, theta0: float, ratio: float) -> _Tilt:
    """The calibrated perspective in the grid frame, and its tolerance.

    The grid frame's (q1, q2) in the image frame's tile units (u right, v down) is a = M·q,
    M = [[sin θ0, −cos θ0], [−cos θ0, −sin θ0]] (the fold's resampling): an orthogonal reflection,
    so M⁻¹ = M and the perspective a·(t·a) in the image frame is q·(g·q) with g = M·t in the grid frame.
    """
    assert setup.tilt is not None
    ct, st = math.cos(theta0), math.sin(theta0)
    s_px, f_px = ratio * setup.camera.px_per_tile, setup.camera.focal_px[0]
    tu, tv = setup.tilt.perspective_per_tile(s_px, f_px)
    return _Tilt((st * tu - ct * tv, -ct * tu - st * tv), setup.tilt.perspective_tol_per_tile(s_px, f_px))


def _scale(fit: FitResult, tie: int) -> _Scale:
    """One scale for both families (square pixels; px_per_tile_v carries any anisotropy): a tied
    family's is the other's, else their inverse-variance mean."""
    a1, a2, sa1, sa2, ga1, ga2 = (
        fit.alpha1,
        fit.alpha2,
        fit.se_alpha1,
        fit.se_alpha2,
        fit.gain_alpha1,
        fit.gain_alpha2,
    )
    if tie:
        if tie == 1:
            a1, sa1, ga1 = a2, sa2, ga2
        else:
            a2, sa2, ga2 = a1, sa1, ga1
        return _Scale(a1, a2, sa1, sa2, ga1, ga2, a1, sa1)
    wa1, wa2 = 1.0 / max(sa1 * sa1, 1e-18), 1.0 / max(sa2 * sa2, 1e-18)
    alpha = (wa1 * a1 + wa2 * a2) / (wa1 + wa2)
    return _Scale(a1, a2, sa1, sa2, ga1, ga2, alpha, 1.0 / math.sqrt(wa1 + wa2))


def _quality(setup: FitSetup, fit: FitResult, scale: _Scale, measured: float, ctx: FrameContext) -> Quality:
    """The frame's diagnostics (what the bound, the mismatch tests and the logs read)."""
    return {
        "coherence": ctx.coherence,
        "shaded_fraction": ctx.shaded,
        "objects_masked": ctx.objects_masked,
        "contrast": ctx.contrast,
        "amplitude": math.sqrt(fit.w_mean),
        "residual_tiles": math.sqrt(fit.sigma2),
        "se1_tiles": fit.se_y1,
        "se2_tiles": fit.se_y2,
        "se3_rad": fit.se_delta,
        "heading_correction_rad": fit.delta,
        "scale_px_per_tile": measured * setup.camera.px_per_tile,
        "scale_ratio": measured,
        "scale_se": scale.se_alpha * measured,
        "line_residual_tiles": fit.line_residual,
        "line_gain": max(fit.gain_y1, fit.gain_y2),
        # The two families' scales: one camera sees both, so they differ only by noise and line
        # offsets (a line off the lattice in a view of two or three is a scale change to its
        # family's fit, and no residual shows it).
        "scale_split": scale.a1 - scale.a2,
        "scale_split_allowed": ctx.eps_tiles * (scale.ga1 + scale.ga2)
        + SCALE_K * math.sqrt(scale.sa1 * scale.sa1 + scale.sa2 * scale.sa2),
    }


def _with_tilt_bias(setup: FitSetup, b: Vec3, fit: FitResult, g_tol: float, quality: Quality) -> Vec3:
    """The bound widened by what the calibrated perspective's tolerance (± a disc of radius g_tol,
    any direction, so the grid's rotation does not change it) moves y by: |∂y/∂g|·g_tol."""
    bias = tuple(math.hypot(r[0], r[1]) * g_tol for r in fit.dy_dg)
    out = (b[0] + bias[0], b[1] + bias[1], b[2] + bias[2])
    quality["tilt_bias_tiles"] = max(bias[0], bias[1])
    quality["bound_px"] = max(out[0], out[1]) * setup.camera.px_per_tile
    return out
