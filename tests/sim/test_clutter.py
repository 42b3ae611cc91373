"""world.clutter: objects laid on the robot's path, drawn into the sim camera's frames (issue 28)."""

from __future__ import annotations

import math

import numpy as np

from tileloc.sim.camera import SimCamera
from tileloc.sim.clutter import clutter_objects, path_polyline_m
from tileloc.sim.scenario import sim_config


def _distance_to_path_m(poly: np.ndarray, x: float, y: float) -> float:
    a, b = poly[:-1], poly[1:]
    d = b - a
    t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / np.maximum((d**2).sum(1), 1e-12), 0, 1)
    return float(np.min(np.hypot(a[:, 0] + t * d[:, 0] - x, a[:, 1] + t * d[:, 1] - y)))


def test_the_clutter_scenario_lays_ten_objects_on_the_path_reproducibly() -> None:
    cfg = sim_config("clutter")
    objects = clutter_objects(cfg)
    assert len(objects) == 10
    assert clutter_objects(cfg) == objects  # same seed, same floor
    other = sim_config("clutter", overrides=["world.clutter.seed=1"])
    assert clutter_objects(other) != objects
    poly = path_polyline_m(cfg)
    size = cfg.tiles.size_m
    for ob in objects:
        # Each object's centre is within offset_m of the path (its outline's centre: the shape
        # is drawn about it).
        c1, c2, _ = ob.reach_tiles
        assert _distance_to_path_m(poly, c1 * size, c2 * size) <= cfg.world.clutter.offset_m + 0.02
    # Kinds in turn: shoe, sheet, cable (the polyline), tape.
    assert [ob.width_tiles > 0 for ob in objects[:4]] == [False, False, True, False]
    assert math.isclose(objects[1].level, 235.0)


def test_no_clutter_by_default_and_the_camera_draws_what_lies_under_it() -> None:
    assert clutter_objects(sim_config("default")) == ()
    cfg = sim_config("clutter")
    ob = clutter_objects(cfg)[1]  # a white sheet
    c1, c2, _ = ob.reach_tiles
    size = cfg.tiles.size_m
    plain = SimCamera(sim_config("default"), np.random.default_rng(0)).render(c1 * size, c2 * size, 0.0)
    cluttered = SimCamera(cfg, np.random.default_rng(0)).render(c1 * size, c2 * size, 0.0)
    h, w = plain.shape
    centre = (slice(h // 2 - 5, h // 2 + 5), slice(w // 2 - 5, w // 2 + 5))
    assert cluttered[centre].mean() > plain[centre].mean() + 30  # the sheet is whiter than the tiles


def test_a_short_run_over_clutter_keeps_the_truth_inside() -> None:
    from tileloc.sim import eval as ev
    from tileloc.sim.run import run_fast

    # The first object (a shoe) comes into view after about 0.7 s: the vision masks it and reads
    # the lattice around it (tileloc.vision.floor.object_mask), so the set stays narrow — without
    # the mask every frame with it in view was unreadable and the set ~2 m wide from 1.2 s on.
    cfg = sim_config("clutter", duration_s=2.5)
    log = ev.Log()
    run_fast(cfg, None, tap=log.tap)
    m = ev.metrics(log)
    assert m["frames"] > 60
    assert m["enclosure_rate"] == 1.0
    assert m["p95_width_mm"] < 50.0


def test_clutter_on_a_chessboard_off_the_model_keeps_the_truth_inside() -> None:
    """Ten objects on a chessboard floor that differs from the model (the realistic preset's
    seed 2: scale, lines, light, camera height, late frames), the robot turning on the spot among
    them: every estimate holds the truth. (A refold at the orientation a failed fit's wide probe
    measured once read such frames with a bound that did not hold.)"""
    from tileloc.sim import eval as ev
    from tileloc.sim.run import run_fast

    cfg = sim_config("realistic", overrides=["world.clutter.count=10"], duration_s=40.0, seed=2)
    assert cfg.world.tiles.appearance == "mixed"  # seed 2 of mixed: the chessboard
    log = ev.Log()
    run_fast(cfg, None, tap=log.tap)
    m = ev.metrics(log)
    assert m["frames"] > 1000
    assert m["enclosure_rate"] == 1.0
