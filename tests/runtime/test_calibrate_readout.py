"""`tileloc calibrate --readout RUN.mcap`: the rolling shutter's readout from real sim recordings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tileloc.runtime.cli import main

# Short runs: the default figure of eight drives and turns within seconds of the start.
SECONDS = 12.0
IMAGE_EVERY = 5


def _record(path: Path, readout_s: float) -> None:
    from tileloc.sim.run import run_fast
    from tileloc.sim.scenario import sim_config

    # The world's camera reads its rows over readout_s; the robot believes a global shutter (the
    # command must measure the readout, not read it back from the config).
    world = [f"world.camera.readout_s={readout_s}"]
    run_fast(sim_config("default", None, world, duration_s=SECONDS, seed=3), path, image_every=IMAGE_EVERY)


def _calibrate(path: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(["calibrate", "--readout", str(path), "--json", "-q"]) == 0
    return json.loads(capsys.readouterr().out)


def test_calibrate_readout_finds_a_rolling_shutters_readout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "rolling.mcap"
    _record(run, 0.03)
    out = _calibrate(run, capsys)
    assert out["low_s"] <= 0.03 <= out["high_s"]
    assert out["high_s"] - out["low_s"] < 0.006  # an interval that says something
    assert out["readout_s"] == pytest.approx(0.03, abs=0.003)
    assert out["frames"] >= 40 and out["counts"]["frames"] == pytest.approx(SECONDS * 30 / IMAGE_EVERY, abs=2)
    assert out["readout_tol_s"] == pytest.approx(0.5 * (out["high_s"] - out["low_s"]))


def test_calibrate_readout_of_a_global_shutter_is_zero(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "global.mcap"
    _record(run, 0.0)
    out = _calibrate(run, capsys)
    assert out["low_s"] <= 0.0 <= out["high_s"] < 0.003
    assert abs(out["estimate_s"]) < 0.002
    # What the config should take: no readout (the localizer then does not unroll), ± the interval.
    assert out["readout_s"] == 0.0 and out["readout_tol_s"] == out["high_s"]


def _write_run(path: Path, *, frames: int, odometry: bool, speed_m_s: float = 0.0) -> None:
    """A real MCAP recording of rendered floor frames at 10 Hz, with odometry at `speed_m_s` (or none)."""
    from tileloc.camera import CameraModel
    from tileloc.render import FloorModel, FloorRenderer
    from tileloc.runtime.bridges.recording import McapWriter
    from tileloc.runtime.framework import messages as m

    renderer = FloorRenderer(CameraModel(640, 480, 120.0), FloorModel())
    events: list[tuple[int, str, object]] = []
    for k in range(frames):
        pixels = renderer.render((0.3 + 0.01 * k, 0.2, 0.4))
        stamp_ns = 200_000_000 + k * 100_000_000
        events.append(
            (
                stamp_ns,
                "camera/image",
                m.Image(m.ImageHeader(stamp_ns=stamp_ns, width=640, height=480), pixels),
            )
        )
    if odometry:
        for k in range(frames * 10 + 40):
            v = speed_m_s
            odo = m.Odometry(
                stamp_ns=k * 10_000_000, v_left_m_s=v, v_right_m_s=v, speed_m_s=v, turn_rate_rad_s=0.0
            )
            events.append((odo.stamp_ns, "sensors/odometry", odo))
    with McapWriter(path) as writer:
        for t_ns, key, msg in sorted(events, key=lambda e: e[0]):
            payload, enc = m.encode(msg)  # type: ignore[arg-type]
            writer.write(f"tileloc/saturn/{key}", payload, enc, t_ns)


def test_calibrate_readout_without_what_it_needs_says_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tileloc.runtime.bridges.recording import McapWriter

    empty = tmp_path / "empty.mcap"
    McapWriter(empty).close()
    assert main(["calibrate", "--readout", str(empty), "-q"]) == 1
    assert "no camera/image frames" in capsys.readouterr().err
    blind = tmp_path / "no_odometry.mcap"
    _write_run(blind, frames=3, odometry=False)
    assert main(["calibrate", "--readout", str(blind), "-q"]) == 1
    assert "no sensors/odometry" in capsys.readouterr().err
    still = tmp_path / "still.mcap"
    _write_run(still, frames=5, odometry=True)
    assert main(["calibrate", "--readout", str(still), "-q"]) == 1
    assert "record a run that drives" in capsys.readouterr().err
    short = tmp_path / "short.mcap"
    _write_run(short, frames=5, odometry=True, speed_m_s=0.3)
    assert main(["calibrate", "--readout", str(short), "-q"]) == 1
    err = capsys.readouterr().err
    assert "5 moving frames" in err and "at least 20" in err
    assert main(["calibrate", "--readout", str(tmp_path / "missing.mcap"), "-q"]) == 2
    assert "no such file" in capsys.readouterr().err.lower()
    assert main(["calibrate", "--readout", str(empty), "--tilt", str(empty)]) == 2


def test_calibrate_readout_prints_the_config_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Global-shutter frames (rendered at one instant) of a robot driving straight.
    run = tmp_path / "straight.mcap"
    _write_run(run, frames=24, odometry=True, speed_m_s=0.4)
    assert main(["calibrate", "--readout", str(run), "-q"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("readout = ") and "(frames 24 of 24 moving, 24 recorded)" in lines[0]
    assert "a global shutter (readout 0) is within the interval" in lines
    assert (
        lines[-1].startswith("use: --set camera.readout_s=0.0000 ")
        and "--set camera.readout_tol_s=0.0" in lines[-1]
    )


def test_the_grid_is_symmetric_and_its_negative_half_is_the_motion_reversed() -> None:
    from tileloc.camera import CameraModel
    from tileloc.readout import ReadoutGrid
    from tileloc.render import FloorModel, FloorRenderer
    from tileloc.rolling_shutter import Unroll

    cam = CameraModel(320, 240, 60.0)
    grid = ReadoutGrid(cam, 30.0)
    assert np.allclose(grid.grid_s, -grid.grid_s[::-1]) and 0.0 in grid.grid_s and grid.grid_s[-1] >= 1 / 30
    img = FloorRenderer(cam, FloorModel()).render((0.3, 0.2, 0.4))
    frames = list(grid.frames(img, 2.0, 0.5))
    assert len(frames) == grid.grid_s.size and frames[grid.grid_s.size // 2] is img
    k = int(np.argmin(np.abs(grid.grid_s + 0.02)))
    assert np.array_equal(frames[k], Unroll(cam, 0.02).apply(img, -2.0, -0.5))
