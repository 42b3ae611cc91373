"""Fixes the fault suite led to, each checked where it lives: the localizer node refuses
frozen frames, re-bases on a backward clock step, widens odometry bounds on wheel/gyro
disagreement and queues odometry; the real-time mailbox hands inputs over in arrival order."""

from __future__ import annotations

import math

import numpy as np

from tileloc.runtime.framework import messages as m
from tileloc.runtime.framework.config import load_config
from tileloc.runtime.framework.lockstep import NS, Lockstep
from tileloc.runtime.framework.node import Input
from tileloc.runtime.framework.realtime import Mailbox
from tileloc.runtime.nodes.localizer import LocalizerNode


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
    _send(ls, "sensors/odometry", _odo(1))  # a fresh localizer's frames wait for the first sample
    pixels = np.random.default_rng(1).integers(0, 256, (48, 64), dtype=np.uint8)
    for k in range(1, 4):
        _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=k * NS // 30, width=64, height=48), pixels))
    assert host.detail.get("image_frozen") == 2  # the first is a frame, the repeats are not
    fresh = pixels.copy()
    fresh[0, 0] ^= 1
    _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=NS // 5, width=64, height=48), fresh))
    assert host.detail.get("image_frozen") == 2


def test_unreadable_frames_are_counted_with_their_reason() -> None:
    ls, host = _rig()
    _send(ls, "sensors/odometry", _odo(1))
    blank = np.full((48, 64), 128, np.uint8)
    noise = np.random.default_rng(2).integers(0, 256, (48, 64), dtype=np.uint8)
    for k, pixels in enumerate((blank, noise, blank), start=1):
        _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=k * NS // 30, width=64, height=48), pixels))
    assert host.detail.get("image_unreadable") == 3
    assert host.detail.get("unreadable_blank") == 2  # a lens cap, a saturated frame: no contrast
    reasons = {k: v for k, v in host.detail.items() if k.startswith("unreadable_") and k != "unreadable_blank"}
    assert sum(reasons.values()) == 1 and "unreadable_unknown" not in reasons, reasons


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
    assert not host.node._held and host.node.loc.stamp_ns >= NS


def test_in_a_burst_a_newer_frame_replaces_the_held_one() -> None:
    ls, host = _rig()
    for k in range(1, 51):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    rng = np.random.default_rng(4)
    for stamp in (2 * NS, 3 * NS):
        pixels = rng.integers(0, 256, (48, 64), dtype=np.uint8)
        _send(ls, "camera/image", m.Image(m.ImageHeader(stamp_ns=stamp, width=64, height=48), pixels))
    assert host.detail.get("image_superseded") == 1 and host.node._held["image"][0].stamp_ns == 3 * NS
    for k in range(51, 151):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    assert not host.node._held and host.node._last_image_ns == 3 * NS


def _frame(stamp_ns: int, seed: int) -> m.Image:
    pixels = np.random.default_rng(seed).integers(0, 256, (48, 64), dtype=np.uint8)
    return m.Image(m.ImageHeader(stamp_ns=stamp_ns, width=64, height=48), pixels)


def test_after_a_stall_even_a_frame_slightly_ahead_waits_until_the_odometry_brackets_it() -> None:
    # 0.2 s ahead is below the hold gap, but the odometry has been silent (a stall): its backlog is
    # on the way, and taking the frame now would extrapolate 0.2 s that the backlog cannot undo.
    ls, host = _rig()
    loc = host.node.loc
    for k in range(1, 51):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    ls.run_for(2.0)  # node time goes on, no odometry arrives
    _send(ls, "camera/image", _frame(NS + NS // 5, 5))
    assert host.detail.get("image_held") == 1
    for k in range(51, 60):  # up to 1.18 s: not yet at the frame
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    assert host.node._held and loc.stamp_ns < NS + NS // 5
    _send(ls, "sensors/odometry", _odo(60 * NS // 50))  # 1.2 s: the frame is bracketed
    assert not host.node._held and host.node._last_image_ns == NS + NS // 5


def test_after_a_stall_a_compass_fix_ahead_of_the_odometry_waits_too() -> None:
    ls, host = _rig()
    loc = host.node.loc
    for k in range(1, 51):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    ls.run_for(2.0)
    _send(ls, "sensors/compass", m.Compass(stamp_ns=2 * NS, heading_rad=0.0, accuracy_rad=0.02))
    assert host.detail.get("compass_held") == 1 and loc.stamp_ns == NS
    for k in range(51, 101):
        _send(ls, "sensors/odometry", _odo(k * NS // 50))
    assert not host.node._held and loc.counters.compass_updates >= 1
    assert "odometry_stale" not in host.detail


def test_a_fresh_start_holds_its_measurements_until_the_first_odometry() -> None:
    # A driver still starting (its first speed answers lost on a busy machine) leaves frames and
    # headings without odometry: taken, they would predict that time with the a-priori bounds.
    from tileloc.runtime.nodes.localizer import HISTORY_WAIT_S

    ls, host = _rig()
    _send(ls, "sensors/compass", m.Compass(stamp_ns=NS // 100, heading_rad=0.0, accuracy_rad=0.02))
    _send(ls, "camera/image", _frame(NS // 30, 9))
    ls.run_for(0.5)
    assert host.detail.get("image_held") == 1 and host.detail.get("compass_held") == 1
    assert host.node.loc.stamp_ns is None and "state/estimate" not in host.published
    _send(ls, "sensors/odometry", _odo(NS // 20))
    assert not host.node._held and host.node.loc.stamp_ns == NS // 20  # the prior holds from here
    assert host.node.loc.counters.gaps == 0 and host.node.loc.counters.predictions == 0

    ls2, host2 = _rig()  # no odometry ever: after HISTORY_WAIT_S the frames are taken as they come
    _send(ls2, "camera/image", _frame(NS // 30, 9))
    ls2.run_for(HISTORY_WAIT_S + 0.1)
    assert not host2.node._held and host2.node.loc.stamp_ns == NS // 30
    _send(ls2, "camera/image", _frame(ls2.now_ns, 10))
    assert host2.node._last_image_ns == ls2.now_ns


def test_odometry_from_before_a_fresh_start_is_counted_not_integrated() -> None:
    # A recovering subscription hands over the driver's recent past first; a fresh localizer's
    # initial pose holds at its start, so that past is not its to integrate.
    ls, host = _rig()
    ls.run_for(3.0)
    _send(ls, "sensors/odometry", _odo(0))  # stamped at the start (the lockstep clock's 0): the past
    assert host.detail.get("odometry_before_start") == 1 and host.node.loc.stamp_ns is None
    _send(ls, "sensors/odometry", _odo(ls.now_ns))
    assert host.node.loc.stamp_ns == ls.now_ns and host.node._history_floor_ns is None


def test_a_resumed_localizer_integrates_the_recovered_odometry_of_its_downtime(tmp_path) -> None:
    # Crash at 2 s, restart at 4 s; the driver's cache supplies 0-4 s. The resumed state must end as
    # the one of a localizer that never crashed, not widened by a 2 s a-priori span.
    sets = {"localizer.state_file": str(tmp_path / "loc.json"), "localizer.state_period_s": "0.1"}
    samples = [_odo(k * NS // 50, 0.1 + 0.05 * math.sin(k / 20), 0.2) for k in range(1, 201)]
    ls, host = _rig(**sets)
    for s in samples[:100]:  # then killed: no stop(), the file holds what was last saved
        ls.run_for(0.02)
        _send(ls, "sensors/odometry", s)
    ref_ls, ref = _rig()
    for s in samples:
        ref_ls.run_for(0.02)
        _send(ref_ls, "sensors/odometry", s)

    ls2, host2 = _rig(**sets)
    ls2.run_for(4.0)
    loc = host2.node.loc
    assert host2.detail.get("resumed") == 1 and loc.stamp_ns < 2 * NS
    gaps = loc.counters.gaps
    _send(ls2, "camera/image", _frame(ls2.now_ns, 6))  # the newest frame first, then the history
    assert host2.detail.get("image_held") == 1
    for s in samples:
        _send(ls2, "sensors/odometry", s)
    assert host2.detail.get("odometry_before_start", 0) >= 1  # the samples the state already had
    assert "odometry_stale" not in host2.detail
    assert loc.counters.gaps == gaps  # the downtime was bracketed by samples: no a-priori span
    assert not host2.node._held and loc.stamp_ns == 4 * NS
    for (lo, hi), (ref_lo, ref_hi) in zip(loc.boxes[0][:2], ref.node.loc.boxes[0][:2], strict=True):
        assert hi - lo <= (ref_hi - ref_lo) * (1 + 1e-6)


def test_a_resumed_localizer_waits_for_the_history_longer_than_a_plain_hold(tmp_path) -> None:
    # The history is a query to the driver's cache: on a busy machine it comes after the next frame
    # and after IMAGE_HOLD_S. The frame waits for it (up to HISTORY_WAIT_S), then is bracketed.
    from tileloc.runtime.nodes.localizer import HISTORY_WAIT_S, IMAGE_HOLD_MAX_S

    sets = {"localizer.state_file": str(tmp_path / "loc.json"), "localizer.state_period_s": "0.1"}
    samples = [_odo(k * NS // 50) for k in range(1, 201)]
    ls, _host = _rig(**sets)
    for s in samples[:100]:
        ls.run_for(0.02)
        _send(ls, "sensors/odometry", s)
    crashed = (tmp_path / "loc.json").read_text()  # as the crash left it, for the second restart
    ls2, host2 = _rig(**sets)
    ls2.run_for(4.0)
    loc = host2.node.loc
    gaps = loc.counters.gaps
    _send(ls2, "camera/image", _frame(ls2.now_ns, 7))
    ls2.run_for(IMAGE_HOLD_MAX_S + 0.3)  # longer than any hold of a running localizer
    assert host2.node._held, "the frame was taken before the history came"
    for s in samples:
        _send(ls2, "sensors/odometry", s)
    assert not host2.node._held and loc.counters.gaps == gaps

    (tmp_path / "loc.json").write_text(crashed)
    ls3, host3 = _rig(**sets)  # no history at all: after HISTORY_WAIT_S the frame is taken anyway
    ls3.run_for(4.0)
    _send(ls3, "camera/image", _frame(ls3.now_ns, 8))
    ls3.run_for(HISTORY_WAIT_S + 0.2)
    assert not host3.node._held and host3.node._odometry_absent


def test_a_frame_differing_off_the_sampled_pixels_is_not_frozen() -> None:
    from tileloc.runtime.nodes.localizer import _same_pixels

    a = np.random.default_rng(1).integers(0, 256, (480, 640), dtype=np.uint8)
    b = a.copy()
    assert _same_pixels(a, b)
    b[0, 1] ^= 1  # not on the sample grid (every 600th pixel): only the full comparison sees it
    assert not _same_pixels(a, b)
    c = a.copy()
    c[0, 0] ^= 1  # on it
    assert not _same_pixels(a, c)
