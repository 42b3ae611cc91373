"""The Roboteq pair's CANopen client: motor commands by SDO, speeds by TPDO1 or SDO queries.

Why a client of its own, and not canopen's `SdoClient`: that one blocks waiting for each answer,
which a node driven from `tick()` in a lockstep executor must never do. Requests are framed here
(`tileloc.drivers.can_profile` helpers) and answers matched by index/subindex, several in flight.

- Motor commands are SDO writes of object 0x2000 (sub = channel, −1000..1000): they work on an
  unconfigured Roboteq and each one is acknowledged.
- Speeds (0x2103, motor RPM) come from TPDO1 where the controllers are set up to send it
  (`roboteq.feedback`, `tpdo_map` in the profile: one frame per controller and cycle), and from
  SDO reads otherwise (8 frames a cycle for the four wheels; "auto" queries a controller until its
  TPDO1 is heard, and again whenever its TPDOs stop).

The client owns no bus and no clock: the node hands it a `send` function and the time, and feeds
it the frames it receives. What the node must react to (a command that did not arrive, a reading
that completes the odometry) comes back as return values and flags, never as a callback into it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from tileloc.drivers.can_profile import (
    SDO_RX_BASE,
    SDO_TX_BASE,
    SIDES,
    CanProfile,
    parse_sdo_answer,
    sdo_download,
    sdo_upload,
)


@dataclass
class Controller:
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


class RoboteqClient:
    """Non-blocking SDO/TPDO client of the controllers named in `node_ids` (name → node id)."""

    def __init__(
        self,
        profile: CanProfile,
        node_ids: dict[str, int],
        ctx: Any,
        send: Callable[[can.Message], bool],
        *,
        wheel_radius_m: float,
        feedback_period_ns: int,
    ) -> None:
        self.profile = profile
        self.ctx = ctx
        self._send = send
        self._radius_m = wheel_radius_m
        r = profile.roboteq
        self.controllers = {n: Controller(n, i) for n, i in node_ids.items()}
        self._by_answer_id = {SDO_TX_BASE + k.node_id: k for k in self.controllers.values()}
        self.feedback = r.feedback
        self._by_tpdo_id = (
            {} if r.feedback == "sdo" else {r.tpdo_cob_base + k.node_id: k for k in self.controllers.values()}
        )
        self.frame_ids = set(self._by_answer_id) | set(self._by_tpdo_id)
        layout = profile.tpdo_layout()
        self._tpdo_len = profile.tpdo_size()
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
        self._tpdo_silent_ns = 3 * feedback_period_ns
        self._sdo_timeout_ns = int(r.sdo_timeout_s * 1e9)
        # Set when a motor command may not have reached a controller (not sent, aborted, timed
        # out): the node sends the command again at its next tick and clears this.
        self.command_lost = False
        # Set when a controller answered (an SDO or a TPDO): the bus carries frames both ways.
        self.heard = False

    # -- requests ------------------------------------------------------------------------------
    def send_sdo(self, k: Controller, index: int, sub: int, raw: bytes, now: int) -> bool:
        msg = can.Message(
            arbitration_id=SDO_RX_BASE + k.node_id, data=sdo_download(index, sub, raw), is_extended_id=False
        )
        if not self._send(msg):
            return False
        k.pending[(index, sub)] = now
        if k.first_request_ns is None:
            k.first_request_ns = now
        return True

    def send_commands(self, wanted: dict[str, int], now: int) -> None:
        """Motor command `wanted[side]` to that channel of every controller."""
        r = self.profile.roboteq
        for k in self.controllers.values():
            for side in SIDES:
                sub = r.channels[side]
                raw = self.profile.var(r.command_index, sub).encode_raw(wanted[side])
                if not self.send_sdo(k, r.command_index, sub, raw, now):
                    self.command_lost = True  # not on the bus: again at the next tick

    def send_estop(self, now: int) -> None:
        for k in self.controllers.values():
            self.send_sdo(k, self.profile.roboteq.estop_index, 0, b"\x01", now)

    def send_release(self, now: int) -> None:
        for k in self.controllers.values():
            self.send_sdo(k, self.profile.roboteq.release_index, 0, b"\x01", now)

    def keep_estop(self, estop: bool, now: int) -> None:
        """Repeat the latching shutdown (or its release) until each controller acknowledged it."""
        r = self.profile.roboteq
        for k in self.controllers.values():
            if estop:
                if not k.estop_acked and (r.estop_index, 0) not in k.pending:
                    self.send_sdo(k, r.estop_index, 0, b"\x01", now)
            elif k.release_pending and (r.release_index, 0) not in k.pending:
                self.send_sdo(k, r.release_index, 0, b"\x01", now)

    def on_tpdo_feed(self, k: Controller, now: int) -> bool:
        """Whether `k`'s speeds come from its TPDOs now (else they are queried)."""
        if self.feedback != "auto":
            return self.feedback == "tpdo"
        return k.tpdo_ns is not None and 0 <= now - k.tpdo_ns <= self._tpdo_silent_ns

    def query_speeds(self, now: int) -> bool:
        """Ask the controllers not on their TPDO feed for both speeds; whether any was asked."""
        queried = [k for k in self.controllers.values() if not self.on_tpdo_feed(k, now)]
        for k in self.controllers.values():
            self.ctx.set_detail(f"feedback_{k.name}", "sdo" if k in queried else "tpdo")
        if not queried:
            return False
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
        return True

    def expire(self, now: int) -> None:
        """Forget requests unanswered past the SDO timeout (a lost command is sent again)."""
        for k in self.controllers.values():
            late = [key for key, t in k.pending.items() if now - t > self._sdo_timeout_ns]
            for key in late:
                del k.pending[key]
                self.ctx.count("sdo_timeouts")
                if key[0] == self.profile.roboteq.command_index:
                    self.command_lost = True  # the controller may not have it: send it again

    def clock_stepped_back(self, now: int) -> None:
        for k in self.controllers.values():
            k.pending = dict.fromkeys(k.pending, now)
            k.speed_rpm.clear()
            if k.last_answer_ns is not None:
                k.last_answer_ns = min(k.last_answer_ns, now)
            if k.first_request_ns is not None:
                k.first_request_ns = min(k.first_request_ns, now)
            if k.tpdo_ns is not None:
                k.tpdo_ns = min(k.tpdo_ns, now)

    def forget_pending(self) -> None:
        """A new bus: nothing sent on the old one will be answered."""
        for k in self.controllers.values():
            k.pending.clear()

    # -- answers -------------------------------------------------------------------------------
    def handle(self, cid: int, payload: bytes, now: int, rx_ns: int, estop: bool) -> bool | None:
        """A frame with id `cid`: None when it is not a controller's SDO answer or TPDO1, else
        whether it completed a speed reading (the node then tries to publish odometry)."""
        k = self._by_answer_id.get(cid)
        if k is not None:
            return self._on_sdo_answer(k, payload, now, rx_ns, estop)
        k = self._by_tpdo_id.get(cid)
        if k is not None:
            return self._on_tpdo(k, payload, now, rx_ns)
        return None

    def _on_sdo_answer(self, k: Controller, payload: bytes, now: int, rx_ns: int, estop: bool) -> bool:
        ans = parse_sdo_answer(payload)
        if ans is None:
            self.ctx.count(f"bad_frame:sdo_{k.name}")
            return False
        key = (ans.index, ans.subindex)
        if key not in k.pending:
            self.ctx.count(f"unexpected_sdo:{k.name}")  # late (timed out) or not ours
            return False
        del k.pending[key]
        k.last_answer_ns = now
        self.heard = True
        r = self.profile.roboteq
        if ans.kind == "abort":
            self.ctx.count(f"sdo_aborts:{k.name}")
            if ans.index == r.command_index:
                self.command_lost = True  # refused: again at the next tick (at most every 10 ms)
            self.ctx.set_detail(
                f"last_abort:{k.name}", f"0x{ans.index:04X}:{ans.subindex} 0x{ans.abort_code:08X}"
            )
            return False
        if ans.kind == "download":
            if ans.index == r.estop_index and estop:
                k.estop_acked = True
            elif ans.index == r.release_index:
                k.release_pending = False
            return False
        # An upload: a speed reading.
        side = next((s for s in SIDES if r.channels[s] == ans.subindex), None)
        if ans.index != r.speed_index or side is None:
            self.ctx.count(f"unexpected_sdo:{k.name}")
            return False
        var = self.profile.var(r.speed_index, ans.subindex)
        if len(ans.data) != len(var) // 8:
            self.ctx.count(f"bad_frame:speed_{k.name}")
            return False
        rpm = int(var.decode_raw(ans.data))
        if abs(rpm) > r.max_feedback_rpm:
            self.ctx.count(f"bad_value:speed_{k.name}")
            return False
        k.speed_rpm[side] = (rpm, rx_ns)
        return True

    def _on_tpdo(self, k: Controller, payload: bytes, now: int, rx_ns: int) -> bool:
        """TPDO1 of `k`: both channels' speeds at once, read when it was sent."""
        if len(payload) != self._tpdo_len:
            self.ctx.count(f"bad_frame:tpdo_{k.name}")
            return False
        r = self.profile.roboteq
        readings = {}
        for side, (var, start, end) in self._tpdo_speeds.items():
            rpm = int(var.decode_raw(payload[start:end]))
            if abs(rpm) > r.max_feedback_rpm:
                self.ctx.count(f"bad_value:speed_{k.name}")
                return False
            readings[side] = (rpm, rx_ns)
        k.speed_rpm.update(readings)
        k.last_answer_ns = k.tpdo_ns = now
        self.heard = True
        return True

    def side_speeds(self, since_ns: int) -> tuple[float, float, int] | None:
        """(left, right m/s, stamp) once all four wheels answered after `since_ns`, else None.

        Each side is the mean of its two wheels; the stamp is when the last answer arrived."""
        speeds: dict[str, list[float]] = {s: [] for s in SIDES}
        stamp = since_ns
        for k in self.controllers.values():
            for side in SIDES:
                reading = k.speed_rpm.get(side)
                if reading is None or reading[1] <= since_ns:
                    return None  # wait for all four wheels of this cycle
                speeds[side].append(self.profile.rpm_to_wheel(reading[0], side, self._radius_m))
                stamp = max(stamp, reading[1])
        left = sum(speeds["left"]) / len(speeds["left"])
        right = sum(speeds["right"]) / len(speeds["right"])
        return left, right, stamp
