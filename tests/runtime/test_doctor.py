"""`tileloc doctor`: its verdicts on made-up snapshots, nothing running, and a real running `tileloc sim`."""

from __future__ import annotations

import json
import subprocess
import time

import msgspec
import numpy as np
import pytest

from tileloc.render import Effects, FloorModel, render
from tileloc.runtime.cli.doctor import can_link_up, probe_router
from tileloc.runtime.cli.doctor_checks import Check, Snapshot, evaluate
from tileloc.runtime.framework.config import load_config
from tileloc.runtime.framework.messages import Compass, Estimate, Health, Hypothesis, Observation, Odometry
from tileloc.runtime.framework.models import camera_model
from tileloc.units import NS

T0 = 1_800_000_000 * NS  # receive times: any wall-clock epoch


def _healthy(
    can_detail: dict | None = None,
    px_per_tile: float | None = None,
    offset_ns: int = 0,
    outliers_per_s: int = 0,
) -> Snapshot:
    """Three seconds of a working robot: every node at 1 Hz, 30 frames/s all read, tracking."""
    snap = Snapshot(window_s=3.0)
    nodes = {"supervisor": {"pid.can": 11, "pid.localizer": 12, "restarts.can": 0}, "can": can_detail or {}}
    nodes["localizer"] = {}
    for k in range(3):
        t = T0 + k * NS
        for name, detail in nodes.items():
            d = dict(detail)
            if name == "localizer":
                d = {"observation_outlier": outliers_per_s * k, "observation_stale": 0}
            status = "tracking" if name == "localizer" else "ok"
            snap.health.setdefault(name, []).append(
                (t, Health(stamp_ns=t - offset_ns, node=name, status=status, detail=d, uptime_s=10.0 + k))
            )
    box = ((0.0, 0.002), (0.0, 0.002), (0.0, 0.01))
    quality = {} if px_per_tile is None else {"scale_px_per_tile": px_per_tile, "scale_ratio": 1.0}
    for i in range(90):
        t = T0 + i * NS // 30
        stamp = t - offset_ns - 5_000_000
        snap.images.append((t, stamp))
        obs = Observation(
            stamp_ns=stamp, image_stamp_ns=stamp, y=(0, 0, 0), bound=(0.01, 0.01, 0.01), quality=quality
        )
        snap.observations.append((t, obs))
        snap.estimates.append(
            (
                t,
                Estimate(
                    stamp_ns=t - offset_ns,
                    status="tracking",
                    hypotheses=[Hypothesis(box=box, support=1)],
                    hull=box,
                    x_m=0.001,
                    y_m=0.001,
                    heading_rad=0.005,
                ),
            )
        )
    snap.frame = _floor_frame(CONFIG, blur_sigma_px=CONFIG.world.camera.blur_px)
    for i in range(150):
        t = T0 + i * NS // 50
        snap.compass.append((t, Compass(stamp_ns=t - offset_ns, heading_rad=0.0, accuracy_rad=0.02)))
        snap.odometry.append(
            (t, Odometry(stamp_ns=t - offset_ns, v_left_m_s=0, v_right_m_s=0, speed_m_s=0, turn_rate_rad_s=0))
        )
    return snap


def _floor_frame(config, blur_sigma_px: float) -> np.ndarray:
    """The tiled floor through the configured camera, as the sim renders it."""
    cam = camera_model(config)
    floor = FloorModel(grout_width_tiles=config.tiles.grout_m / config.tiles.size_m)
    fx = Effects(noise_sigma=config.world.camera.noise_std, blur_sigma_px=blur_sigma_px)
    return render((1.2, 0.7, 0.4), cam, floor, fx, np.random.default_rng(5))


def _by(checks: list[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


CONFIG = load_config()


def test_a_working_robot_passes_every_check() -> None:
    checks = evaluate(_healthy(), CONFIG)
    assert all(c.ok for c in checks), [c for c in checks if not c.ok]
    names = {c.name for c in checks}
    assert {
        "node supervisor",
        "node can",
        "node localizer",
        "compass",
        "camera",
        "vision",
        "localizer",
        "clock",
    } <= names
    # Today's driver reports no NMT/heartbeat/faults: fine, and said so.
    assert "not reported" in _by(checks)["can controllers"].detail


def test_can_controller_keys_fail_only_when_present_and_bad() -> None:
    detail = {
        "nmt:front": "operational", "heartbeat:front": "ok", "faults:front": [],
        "nmt:back": "pre-operational", "heartbeat:back": "lost", "faults:back": ["overheat", "short_circuit"],
        "compass_valid": True,
    }  # fmt: skip
    by = _by(evaluate(_healthy(detail), CONFIG))
    assert by["can front"].ok and "operational" in by["can front"].detail
    back = by["can back"]
    assert not back.ok and back.hint
    assert "pre-operational" in back.detail and "lost" in back.detail and "overheat" in back.detail
    assert by["compass"].ok and "valid" in by["compass"].detail
    # A comma-separated string of flags is read the same way; an empty one is no fault.
    by = _by(evaluate(_healthy({"nmt:front": "operational", "faults:front": ""}), CONFIG))
    assert by["can front"].ok and "not reported" in by["can front"].detail  # no heartbeat key: not reported


def test_an_invalid_compass_solution_fails() -> None:
    by = _by(evaluate(_healthy({"compass_valid": False}), CONFIG))
    assert not by["compass"].ok and "invalid" in by["compass"].detail and by["compass"].hint


def test_the_measured_scale_against_the_configured_one() -> None:
    px = CONFIG.camera.px_per_tile
    assert _by(evaluate(_healthy(px_per_tile=px * 1.01), CONFIG))["vision"].ok
    off = _by(evaluate(_healthy(px_per_tile=px * 1.2), CONFIG))["vision"]
    assert not off.ok and "+20.0%" in off.detail and "calibrate" in off.hint
    assert "not measured" in _by(evaluate(_healthy(), CONFIG))["vision"].detail


def test_frames_the_vision_cannot_read_or_the_localizer_refuses_fail() -> None:
    by = _by(evaluate(_healthy(), CONFIG))
    assert "read 90/90 frames" in by["vision"].detail and "100% of those applied" in by["vision"].detail
    by = _by(evaluate(_healthy(outliers_per_s=25), CONFIG))  # 50 of 90 refused as outliers
    assert not by["vision"].ok and "44% of those applied" in by["vision"].detail and by["vision"].hint
    snap = _healthy()
    del snap.observations[30:]  # the vision read a third of the frames
    by = _by(evaluate(snap, CONFIG))
    assert not by["vision"].ok and "read 30/90" in by["vision"].detail


def test_frames_flagged_beyond_the_camera_model_say_calibrate() -> None:
    snap = _healthy()
    for i in range(0, len(snap.observations), 3):  # a third flagged: a warning in the detail only
        t, o = snap.observations[i]
        snap.observations[i] = (t, msgspec.structs.replace(o, mismatch=True, mismatch_reason="perspective"))
    vision = _by(evaluate(snap, CONFIG))["vision"]
    assert vision.ok and "30 frames flagged mismatch (perspective)" in vision.detail
    for i in range(len(snap.observations)):  # all of them: the camera is not what its model says
        t, o = snap.observations[i]
        snap.observations[i] = (t, msgspec.structs.replace(o, mismatch=True, mismatch_reason="perspective"))
    vision = _by(evaluate(snap, CONFIG))["vision"]
    assert not vision.ok and "--intrinsics" in vision.hint and "--tilt" in vision.hint


def test_silent_parts_fail_with_hints() -> None:
    snap = _healthy()
    snap.images.clear()
    snap.observations.clear()
    snap.compass.clear()
    snap.health.pop("can")  # the supervisor still lists it
    t, est = snap.estimates[-1]
    snap.estimates[-1] = (t, msgspec.structs.replace(est, status="lost"))
    by = _by(evaluate(snap, CONFIG))
    for name in ("node can", "camera", "vision", "compass", "localizer"):
        assert not by[name].ok and by[name].hint, by[name]
    assert "journalctl" in by["node can"].hint and "lost" in by["localizer"].detail


def test_a_clock_off_by_seconds_fails() -> None:
    by = _by(evaluate(_healthy(offset_ns=3 * NS), CONFIG))
    assert not by["clock"].ok and "timedatectl" in by["clock"].hint
    assert by["camera"].ok  # the rate is from receive times: the clock check alone says it


def test_the_can_link_is_checked_only_for_socketcan(tmp_path) -> None:
    robot = load_config(overrides=["can.interface=socketcan", "can.channel=can0"])
    (tmp_path / "can0").mkdir()
    (tmp_path / "can0" / "flags").write_text("0x40\n")  # IFF_UP clear
    assert can_link_up("can0", tmp_path) is False and can_link_up("can9", tmp_path) is None
    (tmp_path / "can0" / "flags").write_text("0x41\n")
    assert can_link_up("can0", tmp_path) is True
    assert not _by(evaluate(_healthy(), robot, False))["can link can0"].ok
    assert _by(evaluate(_healthy(), robot, True))["can link can0"].ok
    assert "can link can0" not in _by(evaluate(_healthy(), CONFIG, None))


def _doctor(tileloc_cmd: list[str], sets: list[str], *extra: str) -> subprocess.CompletedProcess[str]:
    args = [a for o in sets for a in ("--set", o)]
    return subprocess.run(
        [*tileloc_cmd, "doctor", "--json", *extra, *args], capture_output=True, text=True, timeout=60
    )


@pytest.mark.processes
def test_nothing_running_fails_at_once_with_what_to_start(
    zenoh_overrides: list[str], tileloc_cmd: list[str]
) -> None:
    endpoint = next(o for o in zenoh_overrides if o.startswith("zenoh.connect=")).split("=", 1)[1].strip("[]")
    reachable, detail = probe_router([endpoint])
    assert not reachable and "refused" in detail.lower()
    out = _doctor(tileloc_cmd, zenoh_overrides)
    assert out.returncode != 0, out.stdout
    report = json.loads(out.stdout)
    assert report["ok"] is False
    failed = [c for c in report["checks"] if not c["ok"]]
    assert failed and all(set(c) == {"name", "ok", "detail", "hint"} for c in report["checks"])
    hints = " ".join(c["hint"] for c in failed)
    assert "tileloc sim" in hints and "tileloc up" in hints and "tileloc router" in hints


@pytest.mark.processes
def test_a_running_sim_passes_every_check(zenoh_overrides: list[str], tileloc_cmd: list[str]) -> None:
    sets = [a for o in zenoh_overrides for a in ("--set", o)]
    sim = subprocess.Popen(
        [*tileloc_cmd, "sim", "--duration", "120", "--quiet", *sets],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    report: dict = {}
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and sim.poll() is None:
            out = _doctor(tileloc_cmd, zenoh_overrides)
            report = json.loads(out.stdout)
            # The sim takes a while to start (processes, the vision's kernels): ask until all pass.
            if out.returncode == 0:
                break
            time.sleep(2.0)
        assert report.get("ok") is True, report
        checks = report["checks"]
        assert len(checks) >= 6 and all(c["ok"] for c in checks)
        names = {c["name"] for c in checks}
        nodes = {"node supervisor", "node sim", "node can", "node localizer", "node controller"}
        assert {"router", "compass", "camera", "vision", "localizer", "clock"} | nodes <= names
        assert {"camera device", "camera stamps", "camera exposure", "camera focus"} <= names
    finally:
        sim.terminate()
        try:
            sim.wait(30)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()


def _with_camera_node(snap: Snapshot, status: str = "ok", **detail: object) -> Snapshot:
    for k in range(3):
        t = T0 + k * NS
        snap.health.setdefault("camera", []).append(
            (t, Health(stamp_ns=t, node="camera", status=status, detail=dict(detail)))
        )
    return snap


def test_the_sims_camera_passes_the_camera_lines() -> None:
    by = _by(evaluate(_healthy(), CONFIG))
    for name in ("camera device", "camera", "camera stamps", "camera exposure", "camera focus"):
        assert by[name].ok, by[name]
    assert "sim" in by["camera device"].detail and "monotonic" in by["camera stamps"].detail
    assert "world.camera.exposure_s" in by["camera exposure"].detail
    assert "camera format" not in by  # the sim negotiates nothing


def test_a_v4l2_camera_node_as_configured_passes() -> None:
    good = {"format": "GREY 640x480", "fps": 30.0, "stamp": "v4l2-buffer", "exposure_s": 0.002}
    snap = _with_camera_node(_healthy(), **good)
    snap.frame_exposure_s = 0.002
    by = _by(evaluate(snap, CONFIG))
    assert all(by[n].ok for n in ("camera device", "camera format", "camera stamps", "camera exposure"))
    assert (
        "v4l2-buffer" in by["camera stamps"].detail
        and "as the device accepted" in by["camera exposure"].detail
    )


def test_camera_faults_fail_with_hints() -> None:
    gone = _with_camera_node(_healthy(), status="no-device", error="/dev/video0: No such device")
    c = _by(evaluate(gone, CONFIG))["camera device"]
    assert not c.ok and "No such device" in c.detail and "plugged in" in c.hint
    other = _with_camera_node(_healthy(), format="YUYV 1280x720", fps=10.0)
    c = _by(evaluate(other, CONFIG))["camera format"]
    assert not c.ok and "1280x720" in c.detail and "10 fps" in c.detail and "v4l2-ctl" in c.hint
    back = _healthy()
    back.images[40] = (back.images[40][0], back.images[10][1])
    c = _by(evaluate(back, CONFIG))["camera stamps"]
    assert not c.ok and "went backwards" in c.detail and c.hint


def test_exposure_is_held_to_the_visions_motion_blur_limit() -> None:
    from tileloc.robustness import MOTION_BLUR_MAX_PX
    from tileloc.runtime.cli.doctor_checks import motion_blur_px

    auto = _with_camera_node(_healthy(), format="GREY 640x480", fps=30.0)
    c = _by(evaluate(auto, CONFIG))["camera exposure"]
    assert not c.ok and "auto exposure" in c.detail and "camera.exposure_s" in c.hint
    # The longest exposure inside the limit passes, one 10 % longer fails, and the hint says the bound.
    limit_s = MOTION_BLUR_MAX_PX / motion_blur_px(CONFIG, 1.0)
    for exposure_s, ok in ((0.99 * limit_s, True), (1.1 * limit_s, False)):
        snap = _with_camera_node(_healthy(), format="GREY 640x480", fps=30.0)
        snap.frame_exposure_s = exposure_s
        c = _by(evaluate(snap, CONFIG))["camera exposure"]
        assert c.ok is ok, c
    assert f"{limit_s * 1e3:.1f} ms" in c.hint


def test_a_defocused_frame_fails_the_focus_line() -> None:
    snap = _healthy()
    snap.frame = _floor_frame(CONFIG, blur_sigma_px=4.0)
    c = _by(evaluate(snap, CONFIG))["camera focus"]
    assert not c.ok and "focus the lens" in c.hint
    snap.frame = None
    assert not _by(evaluate(snap, CONFIG))["camera focus"].ok
