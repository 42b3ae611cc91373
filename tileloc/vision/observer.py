"""The observer: one frame through the vision's steps, in order, with a per-frame context.

appearance (`WorkingImage`, `ShadingMask`: the floor's appearance and the log frame) → line evidence (`orientation`) → the lattice fold
(`resample`, `fold_families`) → the fit (`fit_frame`, with the bound and the mismatch tests) →
refolds where the first fold cannot be trusted (mid-tile bands, a second orientation or scale),
a refit without the blocks that disagree with the lattice (`tileloc.vision.floor`) and, with a survey of the floor's lines, the surveyed refit (`tileloc.vision.surveyed`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from tileloc.camera import CameraModel, CameraTilt
from tileloc.geometry import QUARTER_PI, wrap_half, wrap_pi
from tileloc.survey import LineMap
from tileloc.vision import warmup
from tileloc.vision.appearance import Contrast, ShadingMask, WorkingImage, check_image
from tileloc.vision.bound import SCALE_K
from tileloc.vision.evidence import orientation
from tileloc.vision.fit import FrameFit, fit_frame
from tileloc.vision.floor import chessboard_clutter_mask, object_mask, reject_outlier_blocks
from tileloc.vision.fold import (
    GridFrame,
    fold_bands,
    fold_families,
    fold_layout,
    fold_mid_tile,
    line_widths_differ,
    resample,
)
from tileloc.vision.reference import hough_observe
from tileloc.vision.surveyed import refit_surveyed
from tileloc.vision.types import FitSetup, FrameContext, Mismatch, Observation, PosePrior

# A heading correction beyond this triggers a second fold at the corrected orientation (the fold
# smears lines by correction × block length); beyond it again, the frame is unreadable.
MAX_HEADING_STEP_RAD = math.radians(0.6)
# The fold's scale may stray this far (relative) from camera.px_per_tile; beyond it the frame is
# folded at the limit (a real camera is never that far off: the frame is then flagged anyway).
MAX_FOLD_SCALE_DEV = 0.25
# A scale error beyond this (relative) triggers a second fold at the measured scale: the fold
# smears a line by the error × a fold band's length, which the phase fit then sees as bias.
MAX_FOLD_SCALE_ERROR = 0.004
DEFAULT_SCALE_TOL = 0.05  # camera.scale_tol's default
# A family whose fitted blocks lie in fewer fold bands than this is refolded mid-tile whatever its
# amplitudes say: its intercept, scale and perspective (three terms along its normal) fit three
# bands all but exactly, so a band biased by a cut line (the amplitude test misses lines of 2 and 4
# texels: their fundamentals differ by ~10 %) leaves no residual and moves y by most of the bias.
MIN_FOLD_BANDS = 4
# A frame whose bound is too wide is flagged as beyond the model's lens when its residual is this
# many times its centre half's, and their scales differ (`TileObserver._geometry_beyond_model`);
# a centre of at least MIN_WINDOW_PX each way.
GEOMETRY_RESIDUAL_RATIO = 2.0
MIN_WINDOW_PX = 48


class TileObserver:
    """Estimates the tile parameters y of a view (see the package docstring).

    method="primary": the frame in log (illumination-invariant energy) with a narrow band along any
    shadow edge dropped; orientation mod π/2 from the 4th-power gradient structure tensor, then the
    frame is resampled into a grid-aligned frame where one tile is an integer number of pixels;
    directional gradient energy is folded modulo the period in blocks (4×4 when four periods fit
    each way, else per family: few but whole periods along its fold × finer across, ~16 blocks
    each), each block's fundamental phase gives the local grid phase, and one robust weighted
    least-squares fit of all local phases gives y1, y2 at the principal point, the heading
    correction, and from its residuals the bound.
    method="hough": the original pipeline (`tileloc.vision.reference`).
    """

    METHODS = ("primary", "hough")

    def __init__(
        self,
        camera: CameraModel,
        method: str = "primary",
        *,
        bound_scale: float = 1.0,
        line_tol_tiles: float = 0.0,
        scale_tol: float = DEFAULT_SCALE_TOL,
        tilt: CameraTilt | None = None,
        lines: LineMap | None = None,
        appearance: str = "auto",
    ) -> None:
        """`line_tol_tiles`: how far a grout line may lie off the lattice, in tiles of the shortest
        period the model allows (tiles.line_tol_m / (tiles.size_m − tiles.size_tol_m)); it widens
        every bound and sets how far the lines may stray from the fitted lattice before a frame is
        a mismatch. `scale_tol`: the relative uncertainty of camera.px_per_tile (camera.scale_tol);
        a frame measuring its scale outside it is a mismatch. `tilt`: the camera's calibrated tilt
        (`tileloc calibrate --tilt`); the fit then takes its perspective as known, within the
        tilt's tolerance, instead of fitting it in every frame (tile-math.md, "Why 1.5"): None fits it.
        `lines`: a survey of the floor's lines (`tiles.survey`): given a prior pose (`observe`), each
        line the frame sees is corrected by its surveyed offset and the line tolerance becomes the
        survey's bound for it. `appearance`: the floor's (tiles.appearance, `tileloc.vision.floor`):
        dark_grout, light_grout, chessboard, or auto (detected per frame)."""
        if not isinstance(camera, CameraModel):
            raise TypeError(f"camera must be a CameraModel, got {type(camera).__name__}")
        if method not in self.METHODS:
            raise ValueError(f"unknown method {method!r}; choose one of {', '.join(self.METHODS)}")
        if not (math.isfinite(line_tol_tiles) and 0.0 <= line_tol_tiles < 0.25):
            raise ValueError(f"line_tol_tiles must be in [0, 0.25), got {line_tol_tiles}")
        if not (math.isfinite(scale_tol) and 0.0 <= scale_tol < MAX_FOLD_SCALE_DEV):
            raise ValueError(f"scale_tol must be in [0, {MAX_FOLD_SCALE_DEV}), got {scale_tol}")
        if tilt is not None and not isinstance(tilt, CameraTilt):
            raise TypeError(f"tilt must be a CameraTilt or None, got {type(tilt).__name__}")
        if lines is not None and not isinstance(lines, LineMap):
            raise TypeError(f"lines must be a LineMap or None, got {type(lines).__name__}")
        self.camera = camera
        self.method = method
        if method == "primary":
            warmup.warm_up()
        self.line_tol_tiles = float(line_tol_tiles)
        self.tilt = tilt
        self.lines = lines
        self.working = WorkingImage(camera)
        self.setup = FitSetup(camera, self.working.period, tilt, float(bound_scale), float(scale_tol))
        self._shading = ShadingMask(self.working.period, appearance)
        self.appearance = appearance
        #: Why the last observe() returned None ("" after a frame that was read): one of
        #: `tileloc.vision.types.UNREADABLE_REASONS`, counted by the benches.
        self.unreadable_reason = ""
        # The scale the fold resamples at, relative to camera.px_per_tile: the last frame's
        # measurement (a camera's height changes slowly), so a camera a few % off its configured
        # scale folds at its own period and needs no second fold.
        self._fold_ratio = 1.0
        self._centre: TileObserver | None = None  # `_centre_observer`

    def observe(self, gray: np.ndarray, prior: PosePrior | None = None) -> Observation | None:
        """y, bound and diagnostics of the frame `gray` (HxW uint8), or None if it cannot be read.

        `prior`: where the robot certainly was when the frame was exposed; with a survey (`lines`)
        it names the lines the frame sees, so that each can be corrected by its surveyed offset.
        """
        img = check_image(gray, self.camera)
        if self.method == "hough":
            return hough_observe(self.camera, img)
        obs, reason = self._observe_primary(img, prior if self.lines is not None else None)
        self.unreadable_reason = reason
        return obs

    def _observe_primary(self, img: np.ndarray, prior: PosePrior | None) -> tuple[Observation | None, str]:
        """The frame's observation and "", or None and why it is unreadable.

        On a grout floor what lies on it (`floor.object_mask`: a sheet, a shoe, a cable) is masked
        first, so that the lattice around it is read with a bound of its own; where the masked
        frame cannot be read (a shadow's dark side taken for an object, too little left), the
        frame as it is. A frame whose bound is too wide is tried once more for a perspective
        beyond the model: then it is flagged (Mismatch.PERSPECTIVE), a counted rejection, not a
        frame that showed nothing, and its refolds run as for any frame.
        """
        work = self.working.of(img)
        contrast = Contrast.of(work)
        if not contrast.shows_grid:
            return None, "blank"  # blank, black or saturated
        jf, appearance = self._shading.log_frame(work)
        mask = object_mask(work, self.working.period, appearance)
        if mask is not None:
            masked_jf = jf.copy()
            masked_jf[mask] = np.nan
            shaded = float(np.count_nonzero(np.isnan(jf))) / jf.size  # the shadow mask's alone
            obs, reason = self._read(
                masked_jf, appearance, contrast.spread, prior, objects_masked=True, shaded=shaded
            )
            if obs is not None:
                obs.quality["object_fraction"] = float(np.count_nonzero(mask)) / mask.size
                return obs, ""
        obs, reason = self._read(jf, appearance, contrast.spread, prior)
        if obs is None and reason == "bound_too_wide":
            # Flagged, or read: the flagged fit's orientation and scale may fold the frame again
            # well enough for a fit whose own bound holds (as any refold's does).
            obs, _ = self._read(jf, appearance, contrast.spread, prior, flag_perspective=True)
            if obs is None:
                obs = self._geometry_beyond_model(img, jf, appearance, contrast.spread)
        return obs, ("" if obs is not None else reason)

    def _geometry_beyond_model(
        self, img: np.ndarray, jf: np.ndarray, appearance: str, contrast: float
    ) -> Observation | None:
        """The frame flagged (Mismatch.PERSPECTIVE) when its lattice is there but its lens is not
        the model's, else None (it stays unreadable).

        A radial lens distortion the camera model does not know (a wide lens, uncalibrated) bends
        the lines by the cube of the distance from the principal point and changes the scale with
        it: the view's centre half, fitted on its own, measures a scale different from the whole
        view's and leaves out about an eighth of its residual. Both must show, by SCALE_K of the
        two scales' standard errors and GEOMETRY_RESIDUAL_RATIO: clutter, whose windows also
        differ in residual, moves the scales by far less (text and cables are not periodic).
        """
        whole, _ = self._read(jf, appearance, contrast, None, wide=True)
        centre = self._centre_observer()
        if whole is None or centre is None:
            return None
        h, w = img.shape
        y0, x0 = h // 4, w // 4
        crop = img[y0 : y0 + centre.camera.height, x0 : x0 + centre.camera.width]
        part = centre._wide_observation(np.ascontiguousarray(crop))
        if part is None:
            return None
        q, qc = whole.quality, part.quality
        residual_ratio = float(q["residual_tiles"]) / max(float(qc["residual_tiles"]), 1e-9)
        scale_z = (float(qc["scale_ratio"]) / float(q["scale_ratio"]) - 1.0) / max(
            math.hypot(float(q["scale_se"]), float(qc["scale_se"])), 1e-12
        )
        if residual_ratio < GEOMETRY_RESIDUAL_RATIO or abs(scale_z) < SCALE_K:
            return None
        quality = q | {"geometry_residual_ratio": residual_ratio, "geometry_scale_z": scale_z}
        return Observation(whole.y, whole.bound, quality, whole.mismatch | Mismatch.PERSPECTIVE)

    def _centre_observer(self) -> TileObserver | None:
        """An observer of this camera's centre half (its pixels seen as they are: the same principal
        point, scale and lens), made once; None when the centre is too small to be a view."""
        if self._centre is None:
            cam = self.camera
            w, h = cam.width // 2, cam.height // 2
            if min(w, h) < MIN_WINDOW_PX:
                return None
            cx, cy = cam.centre_px
            self._centre = TileObserver(
                replace(cam, width=w, height=h, cx=cx - cam.width // 4, cy=cy - cam.height // 4),
                line_tol_tiles=self.line_tol_tiles,
                scale_tol=self.setup.scale_tol,
                appearance=self.appearance,
            )
        return self._centre

    def _wide_observation(self, img: np.ndarray) -> Observation | None:
        """The frame's fit with its bound however wide (never to be read: `_geometry_beyond_model`)."""
        work = self.working.of(check_image(img, self.camera))
        contrast = Contrast.of(work)
        if not contrast.shows_grid:
            return None
        jf, appearance = self._shading.log_frame(work)
        obs, _ = self._read(jf, appearance, contrast.spread, None, wide=True)
        return obs

    def _read(
        self,
        jf: np.ndarray,
        appearance: str,
        contrast: float,
        prior: PosePrior | None,
        objects_masked: bool = False,
        flag_perspective: bool = False,
        shaded: float | None = None,
        wide: bool = False,
    ) -> tuple[Observation | None, str]:
        """Orientation, the fold and the fit of the log frame `jf` (NaN: dropped), refolded at the
        measured orientation and scale where the first fold was off by more than it tolerates.
        `shaded`: the fraction dropped along shadow edges, where objects are masked too (else
        every NaN of `jf` is a shadow's)."""
        orient = orientation(jf)
        if orient is None:
            return None, "no_edges"
        ctx = FrameContext(
            self.line_tol_tiles, orient.coherence, contrast, orient.shaded if shaded is None else shaded,
            prior, appearance,
            objects_masked=objects_masked, flag_perspective=flag_perspective, wide=wide,
        )  # fmt: skip
        theta0 = orient.theta_rad
        ratio = self._fold_ratio
        res = self._fold_and_fit(jf, theta0, ratio, ctx)
        if res is None:
            return None, ctx.reason
        if (
            abs(res.heading_correction_rad) > MAX_HEADING_STEP_RAD
            or abs(res.scale_ratio / ratio - 1.0) > MAX_FOLD_SCALE_ERROR
        ):
            # The first orientation or scale was off by more than the fold tolerates well (it
            # smears the lines by the error × a block's length): fold again at the measured ones.
            first = res
            ratio = _clamp_ratio(res.scale_ratio)
            res = self._fold_and_fit(jf, theta0 + res.heading_correction_rad, ratio, ctx)
            if res is None or abs(res.heading_correction_rad) > MAX_HEADING_STEP_RAD:
                if first.obs.mismatch & Mismatch.PERSPECTIVE:
                    # A view beyond the model's perspective has no one orientation and scale to
                    # fold at: the first fold's flag is what the frame says (a counted rejection).
                    first.obs.quality["appearance"] = appearance
                    return first.obs, ""
                return None, ctx.reason if res is None else "heading_unsettled"
        if not wide:  # a fit not to be read does not set the next frames' fold
            self._fold_ratio = _clamp_ratio(res.scale_ratio)
        res.obs.quality["appearance"] = appearance
        return res.obs, ""

    def _fold_and_fit(
        self, jf: np.ndarray, theta0: float, ratio: float, ctx: FrameContext
    ) -> FrameFit | None:
        """Steps 2–5 at orientation theta0 and scale ratio × px_per_tile, then the refits its
        first fit calls for."""
        grid = resample(jf, theta0, ratio, self.camera, self.working)
        hr, wr = grid.rot.shape
        fam1, fam2 = fold_families(grid.rot, fold_layout(hr, wr, self.working.period))
        res = fit_frame(self.setup, fam1, fam2, theta0, ratio, ctx)
        lattice_flags = Mismatch.LATTICE | Mismatch.SCALES
        if (
            (res is None or res.obs.mismatch & lattice_flags)
            and ctx.appearance == "chessboard"
            and not ctx.wide
        ):
            # What lies on a chessboard leaves it unreadable or biases the bands it crosses (a
            # lattice the tests flag): masked, the board around it may be read.
            masked = self._chessboard_clutter_masked(grid, fam1, fam2, res, theta0, ratio, ctx)
            if masked is not None:
                grid, fam1, fam2, res = masked
        if res is None:
            # Unreadable as a whole: drop the blocks that are not the lattice's (text, a stain, a
            # shoe: `reject_outlier_blocks`) and fit the rest, with the bound that fit calls for.
            fam1, fam2, dropped = reject_outlier_blocks(fam1, fam2, float(self.working.period))
            if dropped:
                res = fit_frame(self.setup, fam1, fam2, theta0, ratio, replace(ctx, outliers_dropped=True))
            if res is None:
                return None
            res.obs.quality["outlier_blocks"] = dropped
        if ctx.prior is not None and not res.obs.mismatch:
            assert self.lines is not None
            fold = fold_mid_tile(grid.rot, res.phases, self.working.period)
            surveyed = refit_surveyed(
                self.setup, self.working, grid, fold, res, theta0, ratio, ctx, self.lines
            )
            if surveyed is not None:
                return surveyed
        if (
            res.obs.mismatch & (Mismatch.LATTICE | Mismatch.SCALES)
            or min(fold_bands(fam1), fold_bands(fam2)) < MIN_FOLD_BANDS
            or line_widths_differ(fam1, fam2)
        ):
            res = self._refit_mid_tile(grid, res, theta0, ratio, ctx)
        return res

    def _chessboard_clutter_masked(
        self,
        grid: GridFrame,
        fam1: np.ndarray,
        fam2: np.ndarray,
        first: FrameFit | None,
        theta0: float,
        ratio: float,
        ctx: FrameContext,
    ) -> tuple[GridFrame, np.ndarray, np.ndarray, FrameFit] | None:
        """A chessboard frame unreadable as a whole (or flagged), read with what lies on the board masked
        (`floor.chessboard_clutter_mask`, at the phases of this fold's fit `first`, or where it
        failed, of the same fit with its bound however wide): the
        masked grid, its blocks and its fit; None when nothing was masked or the masked frame is
        no more readable (the frame then goes on as it was, its reasons its own). Text and cables
        on a chessboard are its own two levels in the wrong places, which no level test finds
        (`floor.object_mask`) but the board's picture does.
        """
        tried = len(ctx.unreadable)
        probe = first or fit_frame(self.setup, fam1, fam2, theta0, ratio, replace(ctx, wide=True))
        if probe is None:
            del ctx.unreadable[tried:]
            return None
        mask = chessboard_clutter_mask(grid.rot, probe.phases, self.working.period)
        if mask is None:
            return None
        rot = grid.rot.copy()
        rot[mask] = np.nan
        hr, wr = rot.shape
        m1, m2 = fold_families(rot, fold_layout(hr, wr, self.working.period))
        res = fit_frame(self.setup, m1, m2, theta0, ratio, replace(ctx, objects_masked=True))
        if res is None:
            del ctx.unreadable[tried:]
            return None
        res.obs.quality["object_fraction"] = float(np.count_nonzero(mask)) / mask.size
        return GridFrame(rot, grid.m), m1, m2, res

    def _refit_mid_tile(
        self, grid: GridFrame, first: FrameFit, theta0: float, ratio: float, ctx: FrameContext
    ) -> FrameFit:
        """The frame folded again with each fold band holding one whole period from mid-tile to
        mid-tile (at the first fit's phases), and fitted again there.

        A fold band whose edge cuts a grout line sees one edge of it and the other of its
        neighbour: where neighbouring lines differ in width (major lines, a laid floor's varying
        grout) that shifts the band's phase by a fraction of the difference, a bias the fit's
        residuals hardly show, and to the lattice tests a line offset (or a tilt of its family's
        scale) that is not there. Bands that never cut a line measure the lines where they are.
        Done when the first fit flagged the frame, its fold bands' amplitudes say the lines
        differ in width, or a family has fewer than MIN_FOLD_BANDS fold bands (its fit has no
        residual to show a cut band's bias). Without a fit there (too few whole bands, or a family
        in one band only), the first fit stands, less the lattice flags it alone raised.
        """
        fold = fold_mid_tile(grid.rot, first.phases, self.working.period)
        # One whole band measures a family's phase but not its scale (its scale error and its
        # intercept are then all but the same unknown): that family takes the other's scale.
        n1, n2 = fold_bands(fold.fam1), fold_bands(fold.fam2)
        tie = 1 if n1 < 2 <= n2 else (2 if n2 < 2 <= n1 else 0)
        res = None
        if min(n1, n2) >= 2 or tie:
            res = fit_frame(self.setup, fold.fam1, fold.fam2, theta0, ratio, ctx, tie)
        if res is not None and abs(res.obs.y[2] - first.obs.y[2]) < QUARTER_PI:
            # Each fit's bound holds unless its own defect strikes (a cut band for the first; too few
            # whole bands for this one, whose residuals then say little): the truth lies within
            # max(b, |Δy| + b_first) of this fit's y when either bound holds.
            y, b, yf, bf = res.obs.y, res.obs.bound, first.obs.y, first.obs.bound
            dy = (wrap_half(y[0] - yf[0]), wrap_half(y[1] - yf[1]), wrap_pi(y[2] - yf[2]))
            b1, b2, b3 = (max(b[i], abs(dy[i]) + bf[i]) for i in range(3))
            res.obs.quality["bound_px"] = max(b1, b2) * self.camera.px_per_tile
            # A first fit beyond the model's perspective (its bound not promised) keeps the flag.
            flags = res.obs.mismatch | (first.obs.mismatch & Mismatch.PERSPECTIVE)
            obs = Observation(y=y, bound=(b1, b2, b3), quality=res.obs.quality, mismatch=flags)
            return res._replace(obs=obs)
        flags = first.obs.mismatch
        if flags and not flags & Mismatch.SCALE:
            kept = flags & Mismatch.PERSPECTIVE
            return first._replace(obs=Observation(first.obs.y, first.obs.bound, first.obs.quality, kept))
        return first


def _clamp_ratio(ratio: float) -> float:
    return min(max(ratio, 1.0 - MAX_FOLD_SCALE_DEV), 1.0 + MAX_FOLD_SCALE_DEV)
