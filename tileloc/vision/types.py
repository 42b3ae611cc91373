"""What the vision says about a frame, and what it is told per frame (conventions: tile-math.md).

The leaf of the package: every step imports it and it imports none of them.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from tileloc.geometry import QUARTER_PI, canonicalize, rot_quarter, wrap_half, wrap_pi
from tileloc.units import HALF_PI

if TYPE_CHECKING:
    from tileloc.camera import CameraModel, CameraTilt

Vec3 = tuple[float, float, float]
Quality = dict[str, float | bool | str]


class Mismatch(enum.Flag):
    """Why a frame is outside the model's tolerances (its bound is then not promised).

    SCALE: the measured scale is outside px_per_tile·(1 ± scale_tol); SCALES: the two line
    families measure scales further apart than the line tolerance allows; LATTICE: a grout line
    lies farther from the fitted lattice than the line tolerance allows; PERSPECTIVE: the view
    shows a geometry the fit's model (a downward camera, perspective to first order, the camera
    model's lens) cannot describe, and its bound would be too wide to use: a perspective beyond
    first order (`tileloc.vision.bound.perspective_beyond_model`) or a lens the camera model does
    not know (`TileObserver._geometry_beyond_model`). On the wire (recordings,
    `state/observation`) the reasons are their lower-case names joined by "+" (`wire`, `parse`).
    """

    NONE = 0
    SCALE = enum.auto()
    LATTICE = enum.auto()
    SCALES = enum.auto()
    PERSPECTIVE = enum.auto()

    @property
    def wire(self) -> str:
        """The reasons as recordings hold them: "scale+lattice", "" for none."""
        return "+".join(str(m.name).lower() for m in self)

    @classmethod
    def parse(cls, text: str) -> Mismatch:
        """The flags of a wire string; a word that names no reason is an error naming it."""
        flags = cls.NONE
        for word in filter(None, text.split("+")):
            try:
                flags |= cls[word.upper()]
            except KeyError:
                names = ", ".join(str(m.name).lower() for m in cls if m)
                raise ValueError(f"unknown mismatch reason {word!r}; known: {names}") from None
        return flags


#: Why a frame is unreadable (`TileObserver.unreadable_reason`), counted by the benches: blank
#: (no contrast, black or saturated), no_edges, heading_unsettled (a second fold still needed a
#: large heading correction), too_little_lattice (too few whole blocks), no_weight,
#: degenerate_fit, bound_too_wide (even after the blocks that disagree with the lattice are dropped).
UNREADABLE_REASONS = (
    "blank",
    "no_edges",
    "heading_unsettled",
    "too_little_lattice",
    "no_weight",
    "degenerate_fit",
    "bound_too_wide",
)


@dataclass(frozen=True)
class Observation:
    """Tile parameters y of one view, its error half-widths, and diagnostics.

    The true y lies in y ± bound modulo the grid's symmetries (compare with `component_errors`),
    unless `mismatch` says the frame is outside the model (the localizer takes it as an outlier).
    `y` is canonical: y1, y2 ∈ [−½, ½) (tile units), y3 ∈ [−π/4, π/4) (rad).
    """

    y: Vec3
    bound: Vec3
    quality: Quality
    mismatch: Mismatch = Mismatch.NONE


@dataclass(frozen=True)
class PosePrior:
    """Where the robot certainly was when a frame was exposed: pose (tiles, tiles, rad) within
    ± pos_margin_tiles in position and ± heading_margin_rad in heading."""

    pose: tuple[float, float, float]
    pos_margin_tiles: float
    heading_margin_rad: float


@dataclass(frozen=True)
class FrameContext:
    """What one frame's fit is given besides its blocks, passed down explicitly (never kept on the
    observer): the prior, the line tolerance ε it is fitted with (the observer's, or a surveyed
    frame's own), and the figures of its appearance that enter its quality and bound.

    `shaded`: the fraction of the frame dropped along shadow edges (it widens the bound);
    `contrast`: the working frame's grey-level standard deviation; `coherence`: the orientation
    step's |Σ z⁴| / Σ|g|². `appearance`: the floor's, as configured or detected in this frame
    (`tileloc.vision.floor`); `outliers_dropped`: the fit is of the blocks left after those that
    disagree with the lattice were dropped; `objects_masked`: the frame's objects (`floor.object_mask`)
    were masked (these widen the bound). `flag_perspective`: a fit whose bound is too wide because
    the view's perspective is beyond the model is returned flagged (Mismatch.PERSPECTIVE) instead
    of failing (the observer's last try at a frame it could not read). `wide`: every fit's bound
    is given however wide (the observer's test of a view's geometry, whose fits are never read).
    `unreadable`: why this frame's
    fits failed, in order (`UNREADABLE_REASONS`; the last is the frame's when it is unreadable) —
    the one thing the steps write into the context, the frame's own record of its failures.
    """

    eps_tiles: float
    coherence: float
    contrast: float
    shaded: float
    prior: PosePrior | None = field(default=None)
    appearance: str = "dark_grout"
    outliers_dropped: bool = False
    objects_masked: bool = False
    flag_perspective: bool = False
    wide: bool = False
    unreadable: list[str] = field(default_factory=list)

    @property
    def reason(self) -> str:
        """Why the frame is unreadable, once its last fit has failed."""
        return self.unreadable[-1] if self.unreadable else "degenerate_fit"


def component_errors(y_est: Vec3, y_true: Vec3) -> Vec3:
    """Signed errors (e1, e2 in tiles, e3 in rad) of y_est against y_true, modulo the symmetries.

    The branch j (quarter turn) is the one bringing the headings within π/4; the true position is
    rotated into that branch and the differences wrapped into [−½, ½).
    """
    best: Vec3 | None = None
    for j in range(4):
        e3 = wrap_pi(y_est[2] - y_true[2] - j * HALF_PI)
        if abs(e3) > QUARTER_PI + 1e-12:
            continue
        p, q = rot_quarter(j, y_true[0], y_true[1])
        cand = (wrap_half(y_est[0] - p), wrap_half(y_est[1] - q), e3)
        if best is None or abs(cand[2]) < abs(best[2]):
            best = cand
    assert best is not None
    return best


def to_robot(
    camera: CameraModel, y_cam: Vec3, b_cam: Vec3, quality: Quality, mismatch: Mismatch = Mismatch.NONE
) -> Observation:
    """Camera-frame parameters → robot frame (mount yaw ψ, offset o), then canonical.

    w = Y + Rot(Y3)·c and a = o + Rot(ψ)·c give y3 = Y3 − ψ, (y1, y2) = (Y1, Y2) − Rot(y3)·o;
    a heading error moves the offset term by at most |o|·b3.
    """
    o1, o2 = camera.mount_offset_tiles
    y3 = y_cam[2] - camera.mount_yaw_rad
    c3, s3 = math.cos(y3), math.sin(y3)
    y1 = y_cam[0] - (c3 * o1 - s3 * o2)
    y2 = y_cam[1] - (s3 * o1 + c3 * o2)
    lever = math.hypot(o1, o2) * b_cam[2]
    b1, b2 = b_cam[0] + lever, b_cam[1] + lever
    y = canonicalize((y1, y2, y3))
    if round((y3 - y[2]) / HALF_PI) % 2:  # an odd number of quarter turns swaps the axes
        b1, b2 = b2, b1
    return Observation(y=y, bound=(b1, b2, b_cam[2]), quality=quality, mismatch=mismatch)


@dataclass(frozen=True)
class FitSetup:
    """What the fit and the bound take from the observer's configuration (`TileObserver`):
    the camera, the fold's period P (working pixels), the calibrated tilt (None: fitted in every
    frame), the bound's scale factor and camera.scale_tol."""

    camera: CameraModel
    period: int
    tilt: CameraTilt | None
    bound_scale: float
    scale_tol: float
