"""Fixes the fault suite (issue 9) led to, each checked where it lives: the localizer node refuses
frozen frames, re-bases on a backward clock step, widens odometry bounds on wheel/gyro
disagreement and queues odometry; the real-time mailbox hands inputs over in arrival order."""

from __future__ import annotations

import numpy as np

from tileloc.runtime import messages as m
from tileloc.runtime.config import load_config
from tileloc.runtime.localizer_node import LocalizerNode
from tileloc.runtime.lockstep import NS, Lockstep
from tileloc.runtime.node import Input
from tileloc.runtime.realtime import Mailbox


def _rig(**sets: str) -> tuple[Lockstep, object]:
    cfg = load_config(
        overrides=["camera.width=64", "camera.height=48", *(f"{k}={v}" for k, v in sets.items())]
    )
    ls = Lockstep(cfg)
    return ls, ls.add(LocalizerNode)


def _send(ls: Lockstep, path: str, msg: object) -> None:
    ls.inject(path, m.encode(msg)[0])
    ls.run_for(0.0)


def _odo(t: int, speed: float = 0.1, turn: float = 0.0) -> m.Odometry:
    return m.Odometry(stamp_ns=t, v_left_m_s=speed, v_right_m_s=speed, speed_m_s=speed, turn_rate_rad_s=turn)


def test_bit_identical_frames_are_refused_as_frozen() -> None:
    ls, host = _rig()
    pixels = np.random.default_rng(1).integers(0, 256, (48, 64), dtype=np.uint8)
    for k in range(1, 4):
        _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=k * NS // 30, width=64, height=48), pixels))
    assert host.detail.get("image_frozen") == 2  # the first is a frame, the repeats are not
    fresh = pixels.copy()
    fresh[0, 0] ^= 1
    _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=NS // 5, width=64, height=48), fresh))
    assert host.detail.get("image_frozen") == 2


def test_a_backward_clock_step_rebases_instead_of_refusing_everything() -> None:
    ls, host = _rig()
    ls.run_for(5.0)
    t = ls.now_ns
    _send(ls, "sensors/odometry", _odo(t))
    host.clock = lambda: ls.now_ns - 2 * NS  # the robot's clock steps back 2 s
    for k in range(1, 20):
        _send(ls, "sensors/odometry", _odo(t - 2 * NS + k * NS // 50))
    assert host.detail.get("clock_steps") == 1
    assert "odometry_stale" not in host.detail
    assert host.node.loc.stamp_ns == t - 2 * NS + 19 * NS // 50


def test_a_late_message_is_stale_not_a_clock_step() -> None:
    ls, host = _rig()
    ls.run_for(5.0)
    _send(ls, "sensors/odometry", _odo(ls.now_ns))
    _send(ls, "sensors/compass", m.Compass(stamp_ns=ls.now_ns - 2 * NS, heading_rad=0.0, accuracy_rad=0.02))
    assert "clock_steps" not in host.detail and host.detail.get("compass_stale") == 1


def _speed_width_after(gyro_rate: float) -> float:
    ls, host = _rig()
    loc = host.node.loc
    t = NS
    _send(ls, "sensors/odometry", _odo(t, 0.2, 0.5))
    for k in range(1, 26):
        tk = t + k * NS // 50
        _send(
            ls,
            "sensors/compass",
            m.Compass(stamp_ns=tk, heading_rad=0.0, accuracy_rad=3.0, rate_rad_s=gyro_rate),
        )
        _send(ls, "sensors/odometry", _odo(tk, 0.2, 0.5))
    (x_lo, x_hi), _, _ = loc.boxes[0]
    return x_hi - x_lo


def test_wheel_gyro_disagreement_widens_the_odometry_bounds() -> None:
    agree = _speed_width_after(0.5)
    slipping = _speed_width_after(0.05)  # the wheels say 0.5 rad/s, the gyro 0.05: a side slips
    no_gyro = _speed_width_after(0.0)  # 0.0 = no gyro on the wire: no check
    assert slipping > agree * 1.5
    assert no_gyro == agree


def test_odometry_is_a_fifo_input() -> None:
    spec = LocalizerNode.inputs["sensors/odometry"]
    assert isinstance(spec, Input) and not spec.latest and spec.depth >= 150  # a 3 s stall at 50 Hz


def test_mailbox_hands_a_replaced_latest_value_after_older_queued_inputs() -> None:
    drops: list[tuple[str, int]] = []
    box = Mailbox(
        {"img": Input("a"), "odo": Input("b", latest=False, depth=8)}, lambda p, n: drops.append((p, n))
    )
    box.put("img", b"i1")
    box.put("odo", b"o1")
    box.put("odo", b"o2")
    box.put("img", b"i2")  # the newest frame: after the odometry that arrived before it
    out = []
    while (item := box.pop()) is not None:
        out.append(item)
    assert out == [("odo", b"o1"), ("odo", b"o2"), ("img", b"i2")]
    assert drops == [("img", 1)]


def test_a_frame_ahead_of_the_odometry_waits_for_the_backlog() -> None:
    # After a link stall the newest frame may arrive before the odometry of the same seconds.
    ls, host = _rig()
    loc = host.node.loc
    for k in range(1, 51):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    gaps = loc.counters.gaps
    pixels = np.random.default_rng(2).integers(0, 256, (48, 64), dtype=np.uint8)
    _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=3 * NS, width=64, height=48), pixels))
    assert host.detail.get("image_held") == 1 and loc.stamp_ns == NS  # not taken yet
    for k in range(51, 151):  # the backlog, in order
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    assert loc.stamp_ns >= 3 * NS  # the frame was taken once the odometry reached it
    assert loc.counters.gaps == gaps  # every span bracketed by samples: no a-priori prediction
    assert "odometry_stale" not in host.detail


def test_without_odometry_a_held_frame_is_taken_after_the_hold() -> None:
    ls, host = _rig()
    _send(ls, "sensors/odometry", _odo(NS // 50))
    pixels = np.random.default_rng(3).integers(0, 256, (48, 64), dtype=np.uint8)
    ls.run_for(1.0)
    _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=ls.now_ns, width=64, height=48), pixels))
    assert host.detail.get("image_held") == 1
    ls.run_for(0.2)  # the tick takes it after IMAGE_HOLD_S
    assert host.node._held is None and host.node.loc.stamp_ns >= NS


def test_in_a_burst_a_newer_frame_replaces_the_held_one() -> None:
    ls, host = _rig()
    for k in range(1, 51):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    rng = np.random.default_rng(4)
    for stamp in (2 * NS, 3 * NS):
        pixels = rng.integers(0, 256, (48, 64), dtype=np.uint8)
        _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=stamp, width=64, height=48), pixels))
    assert host.detail.get("image_superseded") == 1 and host.node._held[0].stamp_ns == 3 * NS
    for k in range(51, 151):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    assert host.node._held is None and host.node._last_image_ns == 3 * NS
