"""Things lying on a grout floor (a sheet, a shoe, a cable): masked, the lattice around them read."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tileloc.camera import CameraModel
from tileloc.geometry import canonicalize
from tileloc.render import Effects, FloorModel, FloorObject, FloorRenderer
from tileloc.vision import TileObserver, component_errors
from tileloc.vision.appearance import WorkingImage
from tileloc.vision.floor import chessboard_clutter_mask, object_mask

CAM = CameraModel(width=640, height=480, px_per_tile=120.0)
FLOOR = FloorModel.with_grout_px(2.9, 120.0)
CENTRE = (3.3, -2.6)  # tiles: where each object lies


def _outline(kind: str) -> FloorObject:
    """A sheet (A4 on 0.166 m tiles: 1.3 × 1.8 tiles), a shoe (a 1.75 × 0.66 tile ellipse) or a
    cable (a wavy polyline 0.036 tiles wide), about CENTRE at an angle off the grid."""
    c1, c2 = CENTRE
    a = 0.4
    if kind == "sheet":
        pts = [(-0.63, -0.9), (0.63, -0.9), (0.63, 0.9), (-0.63, 0.9)]
        level, width = 235.0, 0.0
    elif kind == "shoe":
        t = np.linspace(0.0, 2.0 * math.pi, 40, endpoint=False)
        pts = list(zip(0.87 * np.cos(t), 0.33 * np.sin(t), strict=True))
        level, width = 45.0, 0.0
    else:
        s = np.linspace(-3.5, 3.5, 40)
        pts = list(zip(s, 0.4 * np.sin(1.3 * s), strict=True))
        level, width = 30.0, 0.036
    ca, sa = math.cos(a), math.sin(a)
    outline = tuple((c1 + ca * x - sa * y, c2 + sa * x + ca * y) for x, y in pts)
    return FloorObject(outline, level, width)


def _frames(kind: str | None, n: int = 10) -> list[tuple[np.ndarray, tuple[float, float, float]]]:
    rng = np.random.default_rng(7)
    renderer = FloorRenderer(CAM, FLOOR)
    objects = () if kind is None else (_outline(kind),)
    out = []
    for _ in range(n):
        pose = (CENTRE[0] + rng.uniform(-1.4, 1.4), CENTRE[1] + rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi))
        img = renderer.render(pose, Effects(noise_sigma=3.0, blur_sigma_px=0.8), rng, objects=objects)
        out.append((img, pose))
    return out


@pytest.mark.parametrize("kind", ["sheet", "shoe", "cable"])
def test_an_object_in_view_is_masked_and_the_lattice_around_it_read_within_its_bound(kind: str) -> None:
    observer = TileObserver(CAM)
    read = masked = 0
    for img, pose in _frames(kind):
        obs = observer.observe(img)
        if obs is None:
            assert observer.unreadable_reason  # counted, with its reason
            continue
        e = component_errors(obs.y, canonicalize(pose))
        assert all(abs(e[i]) <= obs.bound[i] for i in range(3)), (kind, pose, e, obs.bound)
        assert max(obs.bound[:2]) < 0.02  # a bound of the lattice's: ~3 mm on 0.166 m tiles
        read += 1
        masked += float(obs.quality.get("object_fraction", 0.0)) > 0.0
    assert read >= 8
    # A large sheet can pass for light grout to the appearance test (auto): its frames are then
    # read as they are, within their bound; the others with the object masked.
    assert masked >= (4 if kind == "sheet" else 8)


def test_a_clean_floor_shows_no_object() -> None:
    work = WorkingImage(CAM)
    for img, _ in _frames(None, 6):
        assert object_mask(work.of(img), work.period) is None


CHESS = FloorModel(chessboard=True, tile_level=200.0, grout_level=50.0)


def _chess_frames(kinds: tuple[str, ...], n: int) -> list[tuple[np.ndarray, tuple[float, float, float]]]:
    """Chessboard frames with things on it of the board's own two levels: a cable as dark as its
    dark squares and a sheet as light as its light ones (which no level test can tell)."""
    rng = np.random.default_rng(11)
    renderer = FloorRenderer(CAM, CHESS)
    objects = tuple(
        FloorObject(_outline(k).outline_tiles, 50.0 if k == "cable" else 200.0, _outline(k).width_tiles) for k in kinds
    )
    out = []
    for _ in range(n):
        pose = (CENTRE[0] + rng.uniform(-1.0, 1.0), CENTRE[1] + rng.uniform(-1.0, 1.0), rng.uniform(-math.pi, math.pi))
        out.append((renderer.render(pose, Effects(noise_sigma=3.0, blur_sigma_px=0.8), rng, objects=objects), pose))
    return out


def _board(p: int, phases: tuple[float, float], shape: tuple[int, int] = (241, 321)) -> np.ndarray:
    """A grid frame of a chessboard in log grey levels (the fold's line convention: family 1's
    lines at rows rc − P·φ1 mod P, family 2's at columns cc − P·φ2 mod P), under a light ramp."""
    hr, wr = shape
    rows = np.arange(hr)[:, None] - ((hr - 1) // 2 - p * phases[0])
    cols = np.arange(wr)[None, :] - ((wr - 1) // 2 - p * phases[1])
    sign = (-1.0) ** (np.floor(rows / p) + np.floor(cols / p))
    light = np.linspace(0.0, 0.6, wr)[None, :]
    return (4.0 + light + 0.8 * sign).astype(np.float32)


def test_the_chessboard_clutter_mask_finds_the_wrong_level_and_nothing_else() -> None:
    p, phases = 24, (0.31, -0.12)
    board = _board(p, phases)
    assert chessboard_clutter_mask(board, phases, p) is None
    cluttered = board.copy()
    cluttered[100:104, 30:300] = 3.2  # a cable as dark as the dark squares, across the light ones
    mask = chessboard_clutter_mask(cluttered, phases, p)
    assert mask is not None
    on_light = board[100:104, 30:300] > 4.3 + np.linspace(0.0, 0.6, 321)[None, 30:300]  # where it shows
    assert mask[100:104, 30:300][on_light].mean() > 0.95
    assert mask[:80].mean() == 0.0 and mask[130:].mean() == 0.0  # the board away from it is kept
    # A fit's phases half a tile off: the board is all "wrong", too much to be clutter.
    assert chessboard_clutter_mask(board, (phases[0] + 0.5, phases[1]), p) is None


def test_clutter_of_the_boards_own_levels_is_masked_and_the_board_read_within_its_bound() -> None:
    observer = TileObserver(CAM)
    read = masked = 0
    for img, pose in _chess_frames(("cable", "sheet"), 8):
        obs = observer.observe(img)
        if obs is None:
            assert observer.unreadable_reason
            continue
        if obs.mismatch:
            continue
        e = component_errors(obs.y, canonicalize(pose))
        assert all(abs(e[i]) <= obs.bound[i] for i in range(3)), (pose, e, obs.bound)
        read += 1
        masked += float(obs.quality.get("object_fraction", 0.0)) > 0.0
    # Read within the bound in half the frames or more (the rest flagged or unreadable, saying why);
    # the mask's own work is measured on the real cluttered photos (test_vision_real).
    assert read >= 4, (read, masked)
