"""The vision on real photographs (tests/data/real: sources and licences in each SOURCE.md).

The truth is independent of the vision (tileloc.sim.real_corpus: OpenCV's chessboard corners, a
lens calibration and a homography per photo; the printed grid's lines from their dark profile).
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np
import pytest

from tileloc.camera import CameraModel
from tileloc.geometry import canonicalize
from tileloc.render import Effects, FloorModel, render
from tileloc.sim.real_corpus import DEGRADATIONS, RealView, degrade, load_views
from tileloc.vision import Mismatch, TileObserver, component_errors
from tileloc.vision import floor as va
from tileloc.vision.bound import perspective_beyond_model
from tileloc.vision.types import FitSetup


@pytest.fixture(scope="module")
def views() -> list[RealView]:
    return load_views()


@pytest.fixture(scope="module")
def results(views: list[RealView]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Every view under every degradation, observed once: what came of it."""
    observers: dict[CameraModel, TileObserver] = {}
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for deg in DEGRADATIONS:
        for i, v in enumerate(views):
            o = observers.setdefault(v.camera, TileObserver(v.camera))
            obs = o.observe(degrade(v.gray, deg, seed=i))
            row: dict[str, Any] = {"name": v.name, "status": "unreadable", "reason": o.unreadable_reason}
            if obs is not None:
                e = component_errors(obs.y, v.y_true)
                tol = v.truth_tol_tiles
                row |= {
                    "status": "flagged" if obs.mismatch else "read",
                    "mismatch": obs.mismatch,
                    "appearance": obs.quality.get("appearance"),
                    "masked": "object_fraction" in obs.quality,
                    "ratio": max(
                        max(abs(e[0]) - tol, 0.0) / obs.bound[0],
                        max(abs(e[1]) - tol, 0.0) / obs.bound[1],
                        max(abs(e[2]) - v.truth_tol_rad, 0.0) / obs.bound[2],
                    ),
                }
            out.setdefault((v.kind, deg), []).append(row)
    return out


def test_corpus_has_its_classes_and_an_independent_truth(views: list[RealView]) -> None:
    kinds = Counter(v.kind for v in views)
    # 9 + 34 + 8 photos (chessboard_opencv, chessboard_gopro, chessboard_lab), each one rectified view.
    assert kinds["rectified"] == 51 and kinds["raw"] >= 40 and kinds["grid"] == 1
    # The homographies fit the corners to a few hundredths of a square (the truth's own tolerance).
    assert max(v.truth_tol_tiles for v in views if v.kind == "rectified") < 0.05
    assert np.median([v.truth_tol_tiles for v in views if v.kind == "rectified"]) < 0.01


@pytest.mark.parametrize(
    ("deg", "min_read"),
    [("clean", 0.95), ("jpeg30", 0.95), ("blur2", 0.95), ("blob20", 0.95), ("ramp", 0.95)],
)
def test_rectified_chessboards_are_read(
    results: dict[tuple[str, str], list[dict[str, Any]]], deg: str, min_read: float
) -> None:
    """Under a dark blob over a fifth of the view too (a third masked with the band about its
    edge): the bound is wider there, and still holds (test_no_silent_violation)."""
    rows = results[("rectified", deg)]
    read = [r for r in rows if r["status"] == "read"]
    assert len(read) >= math.ceil(min_read * len(rows)), Counter(r["reason"] or r["status"] for r in rows)
    assert all(r["appearance"] == "chessboard" for r in read)


def test_cluttered_views_are_read_or_say_why(
    results: dict[tuple[str, str], list[dict[str, Any]]],
) -> None:
    """Text and a cable on a chessboard (the board's own two levels in the wrong places): masked,
    a third of the views are read (within their bound: test_no_silent_violation); where too
    little is left, each says why."""
    rows = results[("rectified", "clutter")]
    assert sum(r["status"] == "read" for r in rows) >= 0.35 * len(rows)
    assert any(r["status"] == "read" and r["masked"] for r in rows)  # one at least, with the clutter masked
    reasons = {r["reason"] for r in rows if r["status"] == "unreadable"}
    assert reasons <= {"too_little_lattice", "bound_too_wide", "heading_unsettled", "degenerate_fit"}


@pytest.mark.parametrize("deg", DEGRADATIONS)
@pytest.mark.parametrize("kind", ["rectified", "raw", "grid"])
def test_no_silent_violation(
    results: dict[tuple[str, str], list[dict[str, Any]]], kind: str, deg: str
) -> None:
    """A frame accepted without a flag holds its truth within its bound (plus the truth's own
    tolerance), on every class and degradation; the others are flagged or say why not."""
    rows = results[(kind, deg)]
    bad = [(r["name"], r["ratio"]) for r in rows if r["status"] == "read" and r["ratio"] > 1.0]
    assert not bad
    assert all(r["reason"] for r in rows if r["status"] == "unreadable")


def test_raw_perspective_views_are_read_or_flagged_as_beyond_the_model(
    results: dict[tuple[str, str], list[dict[str, Any]]],
) -> None:
    """Raw views of a board seen at an angle, through a lens the camera model does not know: a
    view whose fit shows a perspective the model leaves out (g²·q³ at the corners above its
    residuals), or whose centre measures another scale than the whole (a wide lens), is flagged
    PERSPECTIVE, a counted rejection, instead of unreadable. What stays unreadable is a view too
    small or too coarse (at most 36 px a square) to show which."""
    rows = results[("raw", "clean")]
    views = {v.name: v for v in load_views() if v.kind == "raw"}
    assert sum(r["status"] in ("read", "flagged") for r in rows) >= 0.85 * len(rows)
    assert sum(r["status"] == "flagged" and Mismatch.PERSPECTIVE in r["mismatch"] for r in rows) >= 30
    unread = [views[r["name"]] for r in rows if r["status"] == "unreadable"]
    assert all(v.camera.px_per_tile <= 36.5 for v in unread), [v.name for v in unread]


def test_an_unknown_wide_lens_is_flagged_never_read_wrongly() -> None:
    """Frames through a barrel lens the model does not have: a mild one is read within its
    bound, a strong one flagged as beyond the model (the centre's scale is not the whole's),
    never read outside its bound and never unreadable for want of a reason."""
    model = CameraModel(640, 480, 100.0)
    for k1, expect_flag in ((-0.03, False), (-0.15, True)):
        lens = CameraModel(640, 480, 100.0, fx=500.0, fy=500.0, dist=(k1, 0.0, 0.0, 0.0))
        o = TileObserver(model)
        for s in range(3):
            pose = (0.1 * s + 0.03, 0.37 - 0.05 * s, 0.2 + 0.1 * s)
            obs = o.observe(render(pose, lens, FloorModel(), None, np.random.default_rng(s)))
            assert obs is not None, (k1, o.unreadable_reason)
            assert bool(obs.mismatch) == expect_flag, (k1, obs.mismatch)
            if expect_flag:
                assert Mismatch.PERSPECTIVE in obs.mismatch and abs(obs.quality["geometry_scale_z"]) > 8
            else:
                e = component_errors(obs.y, canonicalize(pose))
                assert all(abs(e[j]) <= obs.bound[j] for j in range(3))


def test_perspective_beyond_the_model_needs_the_views_own_evidence() -> None:
    cam = CameraModel(width=640, height=480, px_per_tile=120.0)
    setup = FitSetup(cam, 60, None, 1.0, 0.05)
    # A downward camera tilted a few tenths of a degree: g ~0.005 per tile, seeing ±3.3 tiles.
    downward = {"perspective_u": 0.004, "perspective_v": 0.003, "perspective_se": 0.0005, "residual_tiles": 0.002}
    assert not perspective_beyond_model(setup, downward, 1.0)
    # A board seen at 40°: g ~0.2 per tile leaves out ~1.5 tiles at the corners.
    oblique = dict(downward, perspective_u=0.16, perspective_v=0.12, residual_tiles=0.02)
    assert perspective_beyond_model(setup, oblique, 1.0)
    # ...but not where the fit's perspective is its noise.
    assert not perspective_beyond_model(setup, dict(oblique, perspective_se=0.1), 1.0)


def _sim_frame(floor: FloorModel) -> tuple[np.ndarray, CameraModel]:
    cam = CameraModel(width=320, height=240, px_per_tile=60.0)
    return render((0.13, -0.21, 0.3), cam, floor, Effects(), np.random.default_rng(3)), cam


def test_appearance_is_detected_and_a_grout_floor_is_not_a_chessboard(views: list[RealView]) -> None:
    img, cam = _sim_frame(FloorModel())
    obs = TileObserver(cam).observe(img)
    assert obs is not None and obs.quality["appearance"] == "dark_grout"
    light, cam = _sim_frame(FloorModel(tile_level=80.0, grout_level=200.0))
    obs = TileObserver(cam).observe(light)
    assert obs is not None and obs.quality["appearance"] == "light_grout"
    rect = next(v for v in views if v.kind == "rectified")
    assert va.detect_appearance(rect.gray, 48.0) == "chessboard"


def test_configured_appearance_is_used_and_checked(views: list[RealView]) -> None:
    rect = next(v for v in views if v.kind == "rectified")
    # Told it is dark grout, the shadow mask takes the board's edges for shadows: unreadable.
    o = TileObserver(rect.camera, appearance="dark_grout")
    assert o.observe(rect.gray) is None and o.unreadable_reason
    obs = TileObserver(rect.camera, appearance="chessboard").observe(rect.gray)
    assert obs is not None and obs.quality["appearance"] == "chessboard"
    with pytest.raises(ValueError, match="appearance"):
        TileObserver(rect.camera, appearance="parquet")


def test_unreadable_frames_say_why() -> None:
    cam = CameraModel(width=320, height=240, px_per_tile=60.0)
    o = TileObserver(cam)
    assert o.observe(np.full((240, 320), 128, np.uint8)) is None
    assert o.unreadable_reason == "blank"
    noise = np.random.default_rng(0).integers(0, 256, (240, 320), dtype=np.uint8)
    assert o.observe(noise) is None
    assert o.unreadable_reason in (
        "too_little_lattice",
        "bound_too_wide",
        "heading_unsettled",
        "degenerate_fit",
    )


def test_outlier_blocks_are_dropped_and_clean_ones_kept() -> None:
    """Blocks on a lattice (phases exactly the model's) with three corrupted: those three go."""
    rng = np.random.default_rng(5)
    p = 48.0
    fams = []
    for _ in range(2):
        f = np.zeros((8, 4, 4))
        f[3] = rng.uniform(-100, 100, (4, 4))  # E[q_n], px
        f[4] = rng.uniform(-100, 100, (4, 4))  # E[q_t], px
        f[5] = f[3] ** 2
        f[6] = f[3] * f[4]
        f[7] = f[4] ** 2
        f[0] = 0.2 + 0.01 * f[3] / p + rng.normal(0, 0.002, (4, 4))
        f[1] = 1.0
        f[2] = 400.0
        fams.append(f)
    fams[0][0, 1, 2] += 0.2
    fams[1][0, 3, 0] -= 0.15
    fams[1][0, 0, 1] += 0.3
    f1, f2, dropped = va.reject_outlier_blocks(fams[0], fams[1], p)
    assert dropped == 3
    assert f1[1, 1, 2] == 0 and f2[1, 3, 0] == 0 and f2[1, 0, 1] == 0
    assert (f1[1] > 0).sum() + (f2[1] > 0).sum() == 29
