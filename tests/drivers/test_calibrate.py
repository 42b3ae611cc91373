"""`tileloc calibrate IMAGES...` on rendered PNGs, through the real CLI entry point."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from tileloc.camera import CameraModel
from tileloc.render import Effects, FloorModel, render
from tileloc.runtime.cli import main


def _write_frames(tmp_path: Path, px_per_tile: float, n: int = 3) -> list[str]:
    rng = np.random.default_rng(11)
    cam = CameraModel(640, 480, px_per_tile)
    paths = []
    for i in range(n):
        pose = (rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0, 2 * math.pi))
        img = render(pose, cam, FloorModel.with_grout_px(5.0, px_per_tile), Effects(noise_sigma=4.0), rng)
        path = tmp_path / f"floor{i}.png"
        assert cv2.imwrite(str(path), img)
        paths.append(str(path))
    return paths


def test_calibrate_prints_the_median_period(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write_frames(tmp_path, 87.5)
    assert main(["calibrate", "--json", *paths]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["px_per_tile"] == pytest.approx(87.5, rel=0.005)
    assert set(out["images"]) == set(paths)


def test_calibrate_table_output_and_colour_images(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paths = _write_frames(tmp_path, 103.0, n=1)
    colour = tmp_path / "colour.jpg"
    assert cv2.imwrite(
        str(colour), cv2.cvtColor(cv2.imread(paths[0], cv2.IMREAD_GRAYSCALE), cv2.COLOR_GRAY2BGR)
    )
    assert main(["calibrate", paths[0], str(colour)]) == 0
    out = capsys.readouterr().out
    assert "camera.px_per_tile=10" in out  # 103.0 ± 0.5 %
    value = float(out.split("camera.px_per_tile=")[1].split()[0])
    assert value == pytest.approx(103.0, rel=0.005)


def test_calibrate_unreadable_or_missing_file_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not an image")
    assert main(["calibrate", str(junk)]) == 2
    assert "not an image" in capsys.readouterr().err
    assert main(["calibrate", str(tmp_path / "missing.png")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_calibrate_without_a_grid_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blank = tmp_path / "blank.png"
    assert cv2.imwrite(str(blank), np.full((480, 640), 120, np.uint8))
    assert main(["calibrate", str(blank)]) == 1
    assert "no tile grid" in capsys.readouterr().err
