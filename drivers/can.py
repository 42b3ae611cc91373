"""Node `can`: the Saturn robot's CAN bus — two Roboteq motor controllers and an SBG compass.

Inputs `cmd/wheels` (left/right wheel speeds, m/s) and `cmd/estop`; outputs `sensors/odometry`
(wheel speeds read back from the controllers) and `sensors/compass` (SBG EKF heading).

Why it is built this way:
- Everything happens in `tick()` with non-blocking `recv`, never in a thread or a blocking call,
  so the same node runs deterministically in the lockstep executor (python-can's in-process
  `virtual` bus, the emulator polled beside it) and in real time on socketcan.
- Motor commands are CANopen SDO writes of object 0x2000 (sub = channel, −1000..1000): they work
  on an unconfigured Roboteq and each one is acknowledged. Speeds (0x2103, motor RPM) come from
  TPDO1 where the controllers are set up to send it (`roboteq.feedback`, `tpdo_map` in the
  profile: one frame per controller and cycle), and from SDO reads otherwise (8 frames a cycle
  for the four wheels; the default "auto" queries a controller until its TPDO1 is heard, and
  again whenever its TPDOs stop). canopen's `SdoClient` blocks per transfer, so requests are
  framed here (profile helpers) and answers matched by index/subindex, several in flight.
- Safety: motors are commanded 0 on start, on stop(), on `cmd/estop` (plus Roboteq's latching
  Emergency Shutdown, released on `stop=false`), and when no fresh `cmd/wheels` came within the
  deadman hold (`can.deadman_s` − `DEADMAN_MARGIN_S` for the tick, the bus and a late scheduler,
  so zeros reach the bus within `can.deadman_s`). Commands are clamped to `robot.max_wheel_speed_m_s` and the EDS limits.
- A new command goes out at the next tick (at most every `COMMAND_MIN_GAP_S`); an unchanged one,
  zeros included, is repeated at `can.rate_hz`. The controller changes its command at 20 Hz, and
  re-sending the same four values at 100 Hz was half the bus's frames for nothing; the repeat
  keeps feeding the controllers' own command watchdog (`roboteq.watchdog_s`) and restores a
  command a rebooted controller lost. A command download that is aborted or never answered
  goes out again at the next tick.
- Readings are stamped with the bus's receive time (socketcan: the kernel's, on the same clock as
  the node), not with the drain that finds them: a tick held up by a flood of commands or the
  scheduler would otherwise misdate wheel speeds and headings by its lateness, and the localizer's
  bounds do not allow for that. A receive time that cannot be on the node's clock (0, another time
  base, the future, older than `RX_STAMP_MAX_AGE_S`) falls back to the drain time, counted
  `rx_stamp_unusable`, and then a late drain widens the heading by the turn it may hide.
- Faults never raise: bus errors (error frames, failed sends/receives, bus-off) show in health and
  the bus is reopened with exponential backoff; frames of wrong length or with values outside the
  DBC/EDS ranges are dropped and counted (health.detail `bad_frame:*`, `bad_value:*`).

Ids, scalings and wiring: `drivers/saturn_can.yaml` + `saturn_sbg.dbc` + `roboteq.eds`
(see `tileloc.drivers.can_profile`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import can

from tileloc.drivers.can_profile import (
    SDO_RX_BASE,
    SDO_TX_BASE,
    SIDES,
    CanProfile,
    load_profile,
    node_ids,
    parse_sdo_answer,
    sdo_download,
    sdo_upload,
)
from tileloc.runtime.config import Config
from tileloc.runtime.messages import Compass, Estop, Odometry, WheelCommand
from tileloc.runtime.node import Context, Input, Node
from tileloc.units import NS, wrap_pi_trig

# deadman hold = deadman_s − this: room for one tick, the bus, and a scheduler running the node late
# (a software-emulated VM is the slowest case the tests run: docs/performance.md)
DEADMAN_MARGIN_S = 0.08
# A changed command waits at least this long after the previous one: a flood of varying cmd/wheels
# costs the bus no more than the former fixed 100 Hz cycle did.
COMMAND_MIN_GAP_S = 0.01
BACKOFF_MIN_S = 0.1
BACKOFF_MAX_S = 5.0
ERRORS_BEFORE_REOPEN = 5  # consecutive send/receive failures before the bus is closed and reopened
BUS_ERROR_HOLD_S = 1.0  # health says "bus-error" this long after the last error
MAX_FRAMES_PER_TICK = 1000  # bound one tick's work under a flood
COMPASS_STALE_S = 0.5
CAN_ERR_BUSOFF = 0x40  # Linux can/error.h error class bits (in an error frame's id)
FORBIDDEN_INTERFACES = {"udp_multicast"}  # its traffic leaves the host: never on a robot
RX_STAMP_MAX_AGE_S = 1.0  # a receive time older than this at the drain is not believed
RX_STAMP_AHEAD_S = 0.002  # nor one ahead of the node's clock by more than this


@dataclass
class _Controller:
    """The driver's view of one Roboteq: what is in flight, what it last said."""

    name: str
    node_id: int
    pending: dict[tuple[int, int], int] = field(default_factory=dict)  # (index, sub) → sent at, ns
    last_answer_ns: int | None = None
    first_request_ns: int | None = None
    speed_rpm: dict[str, tuple[int, int]] = field(default_factory=dict)  # side → (rpm, read at ns)
    estop_acked: bool = False
    release_pending: bool = False
    tpdo_ns: int | None = None  # when its last good TPDO1 arrived (node time)

    def silent(self, now_ns: int, silent_ns: int) -> bool:
        since = self.last_answer_ns if self.last_answer_ns is not None else self.first_request_ns
        return since is not None and now_ns - since > silent_ns


class CanNode(Node):
    name = "can"
    inputs = {
        "cmd/wheels": "on_wheels",
        "cmd/estop": Input("on_estop", latest=False, depth=8),
    }
    outputs = ("sensors/compass", "sensors/odometry")
    tick_hz = 200.0  # replaced by can.poll_hz

    def __init__(self, config: Config, ctx: Context) -> None:
        super().__init__(config, ctx)
        self.profile: CanProfile = load_profile(config)
        c = config.can
        self.tick_hz = c.poll_hz
        r = self.profile.roboteq
        self._radius_m = config.robot.wheel_radius_m
        self._track_m = config.robot.track_width_eff_m
        self._max_speed_m_s = config.robot.max_wheel_speed_m_s
        self._cmd_lo, self._cmd_hi = self.profile.command_limits()
        self._hold_ns = int(max(c.deadman_s - DEADMAN_MARGIN_S, c.deadman_s / 2) * NS)
        self._cmd_period_ns = int(NS / c.rate_hz)
        self._cmd_gap_ns = int(COMMAND_MIN_GAP_S * NS)
        self._fb_period_ns = int(NS / config.odometry.rate_hz)
        self._sdo_timeout_ns = int(r.sdo_timeout_s * NS)
        self._silent_ns = int(r.silent_s * NS)
        self._stale_ns = int(self.profile.sbg.stale_s * NS)
        self._bound_rad = config.compass.bound_rad
        self._controllers = {n: _Controller(n, i) for n, i in node_ids(config).items()}
        self._by_answer_id = {SDO_TX_BASE + k.node_id: k for k in self._controllers.values()}
        self._feedback = r.feedback
        self._by_tpdo_id = (
            {}
            if r.feedback == "sdo"
            else {r.tpdo_cob_base + k.node_id: k for k in self._controllers.values()}
        )
        layout = self.profile.tpdo_layout()
        self._tpdo_len = self.profile.tpdo_size()
        # side → (OD variable, first byte, end) of its speed in TPDO1
        self._tpdo_speeds = {
            side: next(
                (var, off, off + len(var) // 8)
                for i, sub, var, off in layout
                if (i, sub) == (r.speed_index, r.channels[side])
            )
            for side in SIDES
        }
        # "auto": a controller whose TPDOs stopped this long ago is queried again.
        self._tpdo_silent_ns = 3 * self._fb_period_ns
        self._sbg = self.profile.sbg_frames(c.compass_base_id)
        self._sbg_handlers = {
            "SBG_ECAN_MSG_EKF_EULER": self._on_euler,
            "SBG_ECAN_MSG_EKF_ORIENTATION_ACC": self._on_orientation_acc,
            "SBG_ECAN_MSG_IMU_GYRO": self._on_gyro,
            "SBG_ECAN_MSG_STATUS_03": self._on_status,
        }
        self.bus: can.BusABC | None = None
        self._reopen_at_ns = 0
        self._backoff_s = BACKOFF_MIN_S
        self._send_streak = 0
        self._recv_streak = 0
        self._last_bus_error_ns: int | None = None
        self._bus_off = False
        # Command state.
        self._cmd_m_s: tuple[float, float] = (0.0, 0.0)
        self._cmd_ref_ns: int | None = None  # the last accepted command's time (its stamp)
        self._estop = False
        self._moving = False  # what the last command cycle sent: non-zero or not
        self._cmd_changed = False  # a command the controllers have not been sent yet (or lost)
        self._last_cycle_ns: int | None = None
        self._next_cmd_ns = 0
        self._next_fb_ns = 0
        self._fb_outstanding = False
        self._last_odom_ns: int | None = None
        # Compass state: (value, received at ns).
        self._yaw_rate: tuple[float, int] | None = None
        self._drain_ns: int | None = None  # node time of the previous drain
        self._late_s = 0.0  # how much later than its period the current drain came
        self._yaw_acc: tuple[float, int] | None = None
        self._heading_valid: tuple[bool, int] | None = None
        self._last_compass_ns: int | None = None
        self._started_ns = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        now = self.ctx.now_ns()
        self._started_ns = now
        self._open_bus(now)
        self._send_commands(now, force_zero=True)  # whatever the motors did before: stop them
        self._next_cmd_ns = now + self._cmd_period_ns
        self._next_fb_ns = now
        self._update_health(now)

    def stop(self) -> None:
        now = self.ctx.now_ns()
        self._cmd_ref_ns = None
        if self.bus is not None:
            self._send_commands(now, force_zero=True)
            try:
                self.bus.shutdown()
            except Exception as exc:  # shutting down anyway
                self.ctx.log.warning("shutdown", f"can: bus shutdown failed: {exc!r}")
            self.bus = None

    # -- inputs ------------------------------------------------------------------------------
    def on_wheels(self, msg: WheelCommand) -> None:
        now = self.ctx.now_ns()
        ref = min(msg.stamp_ns, now)  # a stamp from the future counts from now
        if now - ref > self._hold_ns:
            self.ctx.count("stale_cmd")  # arrived too late to be acted on safely
            return
        if self._estop:
            self.ctx.count("cmd_during_estop")
            return
        left, right = self._clamp_speed(msg.left_m_s), self._clamp_speed(msg.right_m_s)
        if (left, right) != self._cmd_m_s or not self._active(now):
            self._cmd_changed = True
        self._cmd_m_s = (left, right)
        self._cmd_ref_ns = ref

    def on_estop(self, msg: Estop) -> None:
        now = self.ctx.now_ns()
        if msg.stop and not self._estop:
            self._estop = True
            self._cmd_ref_ns = None
            self.ctx.count("estops")
            for k in self._controllers.values():
                k.estop_acked = False
                k.release_pending = False
            self._send_commands(now, force_zero=True)
            self._send_estop(now)
        elif not msg.stop and self._estop:
            self._estop = False
            self._cmd_ref_ns = None  # only a command newer than the release moves the robot
            for k in self._controllers.values():
                k.release_pending = True
            self._send_release(now)

    def _clamp_speed(self, v: float) -> float:
        if abs(v) > self._max_speed_m_s:
            self.ctx.count("clamped")
            return math.copysign(self._max_speed_m_s, v)
        return v

    # -- the cycle ---------------------------------------------------------------------------
    def tick(self) -> None:
        now = self.ctx.now_ns()
        if self.bus is None:
            if now >= self._reopen_at_ns:
                self._open_bus(now)
            if self.bus is None:
                self._update_health(now)
                return
        if self._moving and not self._active(now):
            # The deadman expired: zeros go out before the drain, which a backlog can make long.
            self._command_cycle(now)
        # How much later than its period this drain comes: an SBG frame it finds without a usable
        # receive time was sent up to that much before the usual age `compass.latency_s` allows
        # for; `_on_euler` then widens the heading's accuracy by the turn over it.
        period_ns = 1e9 / self.tick_hz
        self._late_s = 0.0 if self._drain_ns is None else max(0.0, (now - self._drain_ns - period_ns) / 1e9)
        self._drain_ns = now
        self._drain(now)
        self._expire(now)
        if (
            self._next_cmd_ns - now > 2 * self._cmd_period_ns
            or self._next_fb_ns - now > 2 * self._fb_period_ns
        ):
            self._clock_stepped_back(now)
        moving = self._active(now)
        changed_due = self._cmd_changed and (
            self._last_cycle_ns is None or now - self._last_cycle_ns >= self._cmd_gap_ns
        )
        # A stop (deadman expiry) goes out at once, a new command at the first tick the gap allows.
        if now >= self._next_cmd_ns or (self._moving and not moving) or changed_due:
            self._command_cycle(now)
        if now >= self._next_fb_ns:
            self._query_speeds(now)
            self._next_fb_ns = max(self._next_fb_ns + self._fb_period_ns, now + 1)
        if self._estop:
            for k in self._controllers.values():
                if not k.estop_acked and (self.profile.roboteq.estop_index, 0) not in k.pending:
                    self._send_sdo(k, self.profile.roboteq.estop_index, 0, b"\x01", now)
        else:
            for k in self._controllers.values():
                if k.release_pending and (self.profile.roboteq.release_index, 0) not in k.pending:
                    self._send_sdo(k, self.profile.roboteq.release_index, 0, b"\x01", now)
        self._update_health(now)

    def _command_cycle(self, now: int) -> None:
        """This cycle's commands, once: the repeat is due a period later."""
        self._cmd_changed = False
        self._last_cycle_ns = now
        self._send_commands(now)
        self._next_cmd_ns = now + self._cmd_period_ns

    def _clock_stepped_back(self, now: int) -> None:
        """Re-anchor every time the cycle keeps on the new time base (the clock stepped back).

        Otherwise no command or speed query would go out, and no odometry be published (readings
        look older than the last one), until the clock caught up (tileloc faults: clock_step_back).
        """
        self.ctx.count("clock_steps")
        self._next_cmd_ns = self._next_fb_ns = now
        self._last_cycle_ns = None
        self._last_odom_ns = None
        self._fb_outstanding = False
        for k in self._controllers.values():
            k.pending = dict.fromkeys(k.pending, now)
            k.speed_rpm.clear()
            if k.last_answer_ns is not None:
                k.last_answer_ns = min(k.last_answer_ns, now)
            if k.first_request_ns is not None:
                k.first_request_ns = min(k.first_request_ns, now)
            if k.tpdo_ns is not None:
                k.tpdo_ns = min(k.tpdo_ns, now)

    def _active(self, now: int) -> bool:
        """Whether the robot may move now: a fresh command and no estop (the deadman)."""
        # A command from the future (the clock stepped back since) is not fresh: 0 <= age.
        return (
            not self._estop and self._cmd_ref_ns is not None and 0 <= now - self._cmd_ref_ns <= self._hold_ns
        )

    def _wanted_commands(self, now: int, force_zero: bool) -> dict[str, int]:
        if force_zero or not self._active(now):
            return dict.fromkeys(SIDES, 0)
        out: dict[str, int] = {}
        for side, v in zip(SIDES, self._cmd_m_s, strict=True):
            raw = self.profile.wheel_to_command(v, side, self._radius_m)
            clamped = min(max(raw, self._cmd_lo), self._cmd_hi)
            if clamped != raw:
                self.ctx.count("clamped")
            out[side] = int(round(clamped))
        return out

    def _send_commands(self, now: int, force_zero: bool = False) -> None:
        wanted = self._wanted_commands(now, force_zero)
        self._moving = any(wanted.values())
        r = self.profile.roboteq
        for k in self._controllers.values():
            for side in SIDES:
                sub = r.channels[side]
                raw = self.profile.var(r.command_index, sub).encode_raw(wanted[side])
                if not self._send_sdo(k, r.command_index, sub, raw, now):
                    self._cmd_changed = True  # not on the bus: again at the next tick
        self.ctx.set_detail("cmd_left", wanted["left"])
        self.ctx.set_detail("cmd_right", wanted["right"])

    def _send_estop(self, now: int) -> None:
        for k in self._controllers.values():
            self._send_sdo(k, self.profile.roboteq.estop_index, 0, b"\x01", now)

    def _send_release(self, now: int) -> None:
        for k in self._controllers.values():
            self._send_sdo(k, self.profile.roboteq.release_index, 0, b"\x01", now)

    def _on_tpdo_feed(self, k: _Controller, now: int) -> bool:
        """Whether `k`'s speeds come from its TPDOs now (else they are queried)."""
        if self._feedback != "auto":
            return self._feedback == "tpdo"
        return k.tpdo_ns is not None and 0 <= now - k.tpdo_ns <= self._tpdo_silent_ns

    def _query_speeds(self, now: int) -> None:
        queried = [k for k in self._controllers.values() if not self._on_tpdo_feed(k, now)]
        for k in self._controllers.values():
            self.ctx.set_detail(f"feedback_{k.name}", "sdo" if k in queried else "tpdo")
        if not queried:
            return
        if self._fb_outstanding:
            self.ctx.count("odometry_incomplete")  # last cycle's four readings never all arrived
        self._fb_outstanding = True
        r = self.profile.roboteq
        for k in queried:
            for side in SIDES:
                key = (r.speed_index, r.channels[side])
                if key not in k.pending:
                    self._send(
                        can.Message(
                            arbitration_id=SDO_RX_BASE + k.node_id,
                            data=sdo_upload(*key),
                            is_extended_id=False,
                        )
                    )
                    k.pending[key] = now
                    if k.first_request_ns is None:
                        k.first_request_ns = now

    def _send_sdo(self, k: _Controller, index: int, sub: int, raw: bytes, now: int) -> bool:
        msg = can.Message(
            arbitration_id=SDO_RX_BASE + k.node_id, data=sdo_download(index, sub, raw), is_extended_id=False
        )
        if not self._send(msg):
            return False
        k.pending[(index, sub)] = now
        if k.first_request_ns is None:
            k.first_request_ns = now
        return True

    def _expire(self, now: int) -> None:
        for k in self._controllers.values():
            late = [key for key, t in k.pending.items() if now - t > self._sdo_timeout_ns]
            for key in late:
                del k.pending[key]
                self.ctx.count("sdo_timeouts")
                if key[0] == self.profile.roboteq.command_index:
                    self._cmd_changed = True  # the controller may not have it: send it again

    # -- receiving ---------------------------------------------------------------------------
    def _drain(self, now: int) -> None:
        for _ in range(MAX_FRAMES_PER_TICK):
            bus = self.bus
            if bus is None:
                return
            try:
                msg = bus.recv(timeout=0)
            except (can.CanError, OSError, ValueError) as exc:
                self._recv_streak += 1
                self._bus_failure(now, "recv_errors", exc, self._recv_streak)
                return
            self._recv_streak = 0
            if msg is None:
                return
            self._on_frame(msg, now)

    def _received_ns(self, msg: can.Message, now: int) -> tuple[int, bool]:
        """When `msg` reached the bus, on the node's clock, and whether that is the bus's own stamp."""
        ts = msg.timestamp
        if ts and math.isfinite(ts):
            t = int(round(ts * NS))
            if now - RX_STAMP_MAX_AGE_S * NS <= t <= now + RX_STAMP_AHEAD_S * NS:
                return min(t, now), True
        self.ctx.count("rx_stamp_unusable")
        return now, False

    def _on_frame(self, msg: can.Message, now: int) -> None:
        if msg.is_error_frame:
            self.ctx.count("error_frames")
            self._last_bus_error_ns = now
            self._bus_off = bool(msg.arbitration_id & CAN_ERR_BUSOFF)
            return
        if msg.is_remote_frame or msg.is_extended_id:
            self.ctx.count("foreign_frames")
            return
        cid = msg.arbitration_id
        k = self._by_answer_id.get(cid)
        if k is not None:
            self._on_sdo_answer(k, bytes(msg.data), now, self._received_ns(msg, now)[0])
            return
        k = self._by_tpdo_id.get(cid)
        if k is not None:
            self._on_tpdo(k, bytes(msg.data), now, self._received_ns(msg, now)[0])
            return
        m = self._sbg.get(cid)
        if m is not None:
            self._on_sbg(m, bytes(msg.data), now, *self._received_ns(msg, now))
            return
        self.ctx.count("foreign_frames")  # other devices on the bus: not ours, not an error

    def _on_sdo_answer(self, k: _Controller, payload: bytes, now: int, rx_ns: int) -> None:
        ans = parse_sdo_answer(payload)
        if ans is None:
            self.ctx.count(f"bad_frame:sdo_{k.name}")
            return
        key = (ans.index, ans.subindex)
        if key not in k.pending:
            self.ctx.count(f"unexpected_sdo:{k.name}")  # late (timed out) or not ours
            return
        del k.pending[key]
        k.last_answer_ns = now
        self._bus_off = False
        r = self.profile.roboteq
        if ans.kind == "abort":
            self.ctx.count(f"sdo_aborts:{k.name}")
            if ans.index == r.command_index:
                self._cmd_changed = True  # refused: again at the next tick (at most every COMMAND_MIN_GAP_S)
            self.ctx.set_detail(
                f"last_abort:{k.name}", f"0x{ans.index:04X}:{ans.subindex} 0x{ans.abort_code:08X}"
            )
            return
        if ans.kind == "download":
            if ans.index == r.estop_index and self._estop:
                k.estop_acked = True
            elif ans.index == r.release_index:
                k.release_pending = False
            return
        # An upload: a speed reading.
        side = next((s for s in SIDES if r.channels[s] == ans.subindex), None)
        if ans.index != r.speed_index or side is None:
            self.ctx.count(f"unexpected_sdo:{k.name}")
            return
        var = self.profile.var(r.speed_index, ans.subindex)
        if len(ans.data) != len(var) // 8:
            self.ctx.count(f"bad_frame:speed_{k.name}")
            return
        rpm = int(var.decode_raw(ans.data))
        if abs(rpm) > r.max_feedback_rpm:
            self.ctx.count(f"bad_value:speed_{k.name}")
            return
        k.speed_rpm[side] = (rpm, rx_ns)
        self._maybe_publish_odometry()

    def _on_tpdo(self, k: _Controller, payload: bytes, now: int, rx_ns: int) -> None:
        """TPDO1 of `k`: both channels' speeds at once, read when it was sent."""
        if len(payload) != self._tpdo_len:
            self.ctx.count(f"bad_frame:tpdo_{k.name}")
            return
        r = self.profile.roboteq
        readings = {}
        for side, (var, start, end) in self._tpdo_speeds.items():
            rpm = int(var.decode_raw(payload[start:end]))
            if abs(rpm) > r.max_feedback_rpm:
                self.ctx.count(f"bad_value:speed_{k.name}")
                return
            readings[side] = (rpm, rx_ns)
        k.speed_rpm.update(readings)
        k.last_answer_ns = k.tpdo_ns = now
        self._bus_off = False
        self._maybe_publish_odometry()

    def _maybe_publish_odometry(self) -> None:
        """Publish once all four wheels answered this cycle, stamped when the last answer arrived."""
        since = self._last_odom_ns if self._last_odom_ns is not None else -1
        speeds: dict[str, list[float]] = {s: [] for s in SIDES}
        stamp = since
        for k in self._controllers.values():
            for side in SIDES:
                reading = k.speed_rpm.get(side)
                if reading is None or reading[1] <= since:
                    return  # wait for all four wheels of this cycle
                speeds[side].append(self.profile.rpm_to_wheel(reading[0], side, self._radius_m))
                stamp = max(stamp, reading[1])
        left = sum(speeds["left"]) / len(speeds["left"])
        right = sum(speeds["right"]) / len(speeds["right"])
        self._last_odom_ns = stamp
        self._fb_outstanding = False
        self.ctx.publish(
            "sensors/odometry",
            Odometry(
                stamp_ns=stamp,
                v_left_m_s=left,
                v_right_m_s=right,
                speed_m_s=(left + right) / 2.0,
                turn_rate_rad_s=(right - left) / self._track_m,
            ),
        )

    def _on_sbg(self, m: Any, payload: bytes, now: int, rx_ns: int, bus_stamped: bool) -> None:
        short = m.name.removeprefix("SBG_ECAN_MSG_").lower()
        if len(payload) != m.length:
            self.ctx.count(f"bad_frame:{short}")
            return
        try:
            values = m.decode(payload, decode_choices=False)
        except Exception:  # cantools' DecodeError and friends
            self.ctx.count(f"bad_frame:{short}")
            return
        for sig in m.signals:
            v = values[sig.name]
            lo, hi = sig.minimum, sig.maximum
            if (lo is not None and v < lo - 1e-9) or (hi is not None and v > hi + 1e-9):
                self.ctx.count(f"bad_value:{short}")
                return
        self._sbg_handlers[m.name](values, now, rx_ns, bus_stamped)

    def _fresh(self, item: tuple[Any, int] | None, now: int) -> Any:
        return item[0] if item is not None and now - item[1] <= self._stale_ns else None

    def _on_gyro(self, values: dict[str, float], now: int, rx_ns: int, bus_stamped: bool) -> None:
        self._yaw_rate = (self.profile.sbg.rate_sign * values["GYRO_Z"], rx_ns)

    def _on_orientation_acc(self, values: dict[str, float], now: int, rx_ns: int, bus_stamped: bool) -> None:
        self._yaw_acc = (values["YAW_ACC"], rx_ns)

    def _on_status(self, values: dict[str, float], now: int, rx_ns: int, bus_stamped: bool) -> None:
        self._heading_valid = (bool(values["HEADING_VALID"]), rx_ns)

    def _on_euler(self, values: dict[str, float], now: int, rx_ns: int, bus_stamped: bool) -> None:
        valid = self._fresh(self._heading_valid, now)
        if valid is False:
            self.ctx.count("compass_heading_invalid")  # the EKF says its heading is not usable
            return
        s = self.profile.sbg
        heading = wrap_pi_trig(s.heading_sign * values["YAW"] + s.heading_offset_rad)
        acc = self._fresh(self._yaw_acc, now)
        accuracy = self._bound_rad if acc is None else max(s.accuracy_sigmas * acc, self._bound_rad)
        rate = self._fresh(self._yaw_rate, now)
        if rate is not None and self._late_s > 0.0 and not bus_stamped:
            accuracy += abs(rate) * self._late_s
            self.ctx.count("compass_late_widened")
        self._last_compass_ns = now
        self.ctx.publish(
            "sensors/compass",
            Compass(
                stamp_ns=rx_ns,
                heading_rad=heading,
                rate_rad_s=0.0 if rate is None else rate,
                accuracy_rad=min(accuracy, math.pi),
            ),
        )

    # -- the bus itself ----------------------------------------------------------------------
    def _open_bus(self, now: int) -> None:
        c = self.config.can
        if c.interface in FORBIDDEN_INTERFACES:
            self.ctx.log.warning(
                "bus", f"can: interface {c.interface!r} is refused (traffic leaves the host)"
            )
            self._schedule_reopen(now, BACKOFF_MAX_S)
            return
        try:
            self.bus = can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate)
        except Exception as exc:  # python-can raises many types for a missing device or driver
            self.bus = None
            self.ctx.count("open_errors")
            self.ctx.log.warning("bus", f"can: cannot open {c.interface}:{c.channel}: {exc!r}")
            self._schedule_reopen(now)
            return
        self.ctx.count("bus_opens")
        self._send_streak = self._recv_streak = 0
        for k in self._controllers.values():
            k.pending.clear()

    def _schedule_reopen(self, now: int, delay_s: float | None = None) -> None:
        delay = self._backoff_s if delay_s is None else delay_s
        self._reopen_at_ns = now + int(delay * NS)
        self._backoff_s = min(self._backoff_s * 2.0, BACKOFF_MAX_S)
        self.ctx.set_detail("reopen_in_s", round(delay, 3))

    def _send(self, msg: can.Message) -> bool:
        bus = self.bus
        if bus is None:
            return False
        now = self.ctx.now_ns()
        try:
            bus.send(msg)
        except (can.CanError, OSError, ValueError) as exc:
            self._send_streak += 1
            self._bus_failure(now, "send_errors", exc, self._send_streak)
            return False
        self._send_streak = 0
        self._backoff_s = BACKOFF_MIN_S  # the bus works again: next failure starts the backoff anew
        return True

    def _bus_failure(self, now: int, counter: str, exc: Exception, streak: int) -> None:
        """Count a failed send/receive; after a streak of them, close the bus and reopen it later."""
        self.ctx.count(counter)
        self._last_bus_error_ns = now
        self.ctx.log.warning(counter, f"can: {counter.replace('_', ' ')}: {exc!r}")
        if streak >= ERRORS_BEFORE_REOPEN and self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception:
                pass
            self.bus = None
            self.ctx.count("bus_reopens")
            self._schedule_reopen(now)

    # -- health ------------------------------------------------------------------------------
    def _update_health(self, now: int) -> None:
        silent = {k.name: k.silent(now, self._silent_ns) for k in self._controllers.values()}
        for name, s in silent.items():
            self.ctx.set_detail(f"{name}_silent", int(s))
        compass_age = None if self._last_compass_ns is None else (now - self._last_compass_ns) / NS
        self.ctx.set_detail("compass_age_s", -1.0 if compass_age is None else round(compass_age, 3))
        self.ctx.set_detail("deadman", int(not self._active(now)))
        compass_missing = (compass_age is None and now - self._started_ns > COMPASS_STALE_S * NS) or (
            compass_age is not None and compass_age > COMPASS_STALE_S
        )
        recent_error = (
            self._last_bus_error_ns is not None and now - self._last_bus_error_ns < BUS_ERROR_HOLD_S * NS
        )
        if self.bus is None:
            status = "bus-down"
        elif recent_error and self._bus_off:
            status = "bus-off"
        elif recent_error:
            status = "bus-error"
        elif self._estop:
            status = "estop"
        elif any(silent.values()) or compass_missing:
            status = "degraded"
        else:
            status = "ok"
        self.ctx.set_status(status)
