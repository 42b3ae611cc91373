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

- CANopen device management (CiA 301, with canopen's NMT tables and EMCY consumer): an NMT Start
  for each controller at start, after its boot-up message and whenever its heartbeat says it is
  not Operational; a heartbeat consumer (producer time from the EDS 0x1017 or the profile); EMCY
  frames decoded; telemetry (fault flags 0x2112, battery volts 0x210D, motor amps 0x2100, MCU
  temperature 0x210F) read by SDO every `telemetry_period_s`. `limit()` turns what they say into
  one factor for both sides' commands: 0 (stop) or `derate_factor`, never one side alone.

The client owns no bus and no clock: the node hands it a `send` function and the time, and feeds
it the frames it receives. What the node must react to (a command that did not arrive, a reading
that completes the odometry) comes back as return values and flags, never as a callback into it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
from canopen.emcy import EmcyConsumer, EmcyError
from canopen.nmt import NMT_COMMANDS, NMT_STATES

from tileloc.drivers.can_profile import (
    SDO_RX_BASE,
    SDO_TX_BASE,
    SIDES,
    CanProfile,
    parse_sdo_answer,
    sdo_download,
    sdo_upload,
)
from tileloc.units import NS

NMT_ID = 0x000  # NMT commands: [command, node id] (node id 0 = all)
HEARTBEAT_BASE = 0x700  # heartbeat and boot-up: 0x700 + node id, [state]
EMCY_BASE = 0x080  # emergency: 0x80 + node id, [code lo, code hi, register, 5 manufacturer bytes]
# canopen's state numbers → the names health shows; 0 on a heartbeat id is the boot-up message.
NMT_NAMES = {4: "stopped", 5: "operational", 127: "pre-operational"}
NMT_ON_STOP_COMMAND = {"pre-operational": NMT_COMMANDS["PRE-OPERATIONAL"], "stopped": NMT_COMMANDS["STOPPED"]}
# Roboteq objects read as telemetry: (index, subindex) → what it is.
FAULT_FLAGS_KEY = (0x2112, 0)
BATTERY_VOLTS_KEY = (0x210D, 2)  # 0.1 V
MOTOR_AMPS_KEYS = ((0x2100, 1), (0x2100, 2))  # 0.1 A, per channel
TEMPERATURE_KEY = (0x210F, 1)  # MCU temperature, °C (subs 2, 3: each channel's heatsink)
TELEMETRY_KEYS = (FAULT_FLAGS_KEY, BATTERY_VOLTS_KEY, *MOTOR_AMPS_KEYS, TEMPERATURE_KEY)
# Roboteq fault flags (FF, 0x2112), bit by bit.
FAULT_FLAGS = (
    "overheat", "overvoltage", "undervoltage", "short_circuit",
    "emergency_stop", "setup_fault", "mosfet_failure", "default_config",
)  # fmt: skip
# Flags after which a controller's outputs cannot be trusted: both sides stop.
STOP_FLAGS = frozenset({"overvoltage", "short_circuit", "mosfet_failure"})
EMCY_LOG_KEEP = 16  # canopen's consumer keeps every EMCY: a chattering device must not grow it


def fault_names(flags: int) -> list[str]:
    return [name for bit, name in enumerate(FAULT_FLAGS) if flags >> bit & 1]


def emcy_kind(code: int) -> str:
    """The CiA 301 class of an EMCY error code: what the reaction to it is keyed on."""
    if code & 0xFF00 == 0:
        return "reset"
    return {0x2: "current", 0x3: "voltage", 0x4: "temperature"}.get(code >> 12, "other")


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
    nmt: str = "unknown"  # as its last heartbeat said
    heartbeat_ns: int | None = None  # when its last heartbeat arrived
    heartbeat_lost: bool = False
    # Its last boot-up was the first frame the driver heard from it: a power-on, not a reset.
    powered_on: bool = False
    nmt_start_ns: int | None = None  # when the driver last sent it an NMT Start
    telemetry: dict[tuple[int, int], tuple[float, int]] = field(default_factory=dict)  # value, at
    telemetry_asked_ns: int | None = None
    emcy: EmcyConsumer = field(default_factory=EmcyConsumer)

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
        self.frame_ids = (
            set(self._by_answer_id) | set(self._by_tpdo_id) | {HEARTBEAT_BASE + i for i in node_ids.values()}
        ) | {EMCY_BASE + i for i in node_ids.values()}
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
        self._sdo_timeout_ns = int(r.sdo_timeout_s * NS)
        self._heartbeat_ns = int(r.heartbeat_ms * 1_000_000)
        self._lost_ns = int(r.heartbeat_misses * self._heartbeat_ns)
        self._by_heartbeat_id = {HEARTBEAT_BASE + k.node_id: k for k in self.controllers.values()}
        self._by_emcy_id = {EMCY_BASE + k.node_id: k for k in self.controllers.values()}
        self.started_ns = 0
        # Filled by `handle`, emptied by the node: controllers that rebooted (their command and
        # their Emergency Shutdown latch are gone), whose telemetry set is complete, and EMCYs.
        self.rebooted: list[Controller] = []
        self.power_ready: list[Controller] = []
        self.emcys: list[tuple[Controller, EmcyError]] = []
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

    def _ask(self, k: Controller, key: tuple[int, int], now: int) -> bool:
        """An SDO upload of `key` from k, unless one is already in flight (its answer or its
        timeout clears it); True when asked now."""
        if key in k.pending:
            return False
        self._send(
            can.Message(arbitration_id=SDO_RX_BASE + k.node_id, data=sdo_upload(*key), is_extended_id=False)
        )
        k.pending[key] = now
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

    # -- NMT -------------------------------------------------------------------------------------
    def send_nmt(self, command: int, k: Controller) -> bool:
        msg = can.Message(arbitration_id=NMT_ID, data=bytes((command, k.node_id)), is_extended_id=False)
        return self._send(msg)

    def start_all(self, now: int) -> None:
        """NMT Start for every controller (the driver's start): PDOs flow only in Operational."""
        self.started_ns = now
        if self.profile.roboteq.nmt_start:
            for k in self.controllers.values():
                self._start(k, now)

    def _start(self, k: Controller, now: int) -> None:
        if self.send_nmt(NMT_COMMANDS["OPERATIONAL"], k):
            k.nmt_start_ns = now
            self.ctx.count("nmt_starts")

    def leave_all(self) -> None:
        """At shutdown: the controllers into the profile's `nmt_on_stop` state (PDOs stop)."""
        command = NMT_ON_STOP_COMMAND.get(self.profile.roboteq.nmt_on_stop)
        if command is not None:
            for k in self.controllers.values():
                self.send_nmt(command, k)

    def heartbeat_ok(self, k: Controller, now: int) -> bool:
        """Whether `k`'s heartbeat is on time (a controller never heard counts from the start)."""
        if self._lost_ns <= 0:
            return True  # the profile says they send none: nothing to watch
        since = k.heartbeat_ns if k.heartbeat_ns is not None else self.started_ns
        return now - since <= self._lost_ns

    def watch_heartbeats(self, now: int) -> None:
        for k in self.controllers.values():
            ok = self.heartbeat_ok(k, now)
            if not ok and not k.heartbeat_lost:
                self.ctx.count(f"heartbeat_lost:{k.name}")
                self.ctx.log.warning(
                    "heartbeat", f"can: controller {k.name} (node {k.node_id}) heartbeat lost"
                )
                k.nmt = "unknown"
            k.heartbeat_lost = not ok

    def query_telemetry(self, now: int) -> None:
        """Ask each live controller for its fault flags, battery volts, motor amps, temperature."""
        for k in self.controllers.values():
            if k.heartbeat_lost:
                continue
            k.telemetry_asked_ns = now
            for key in TELEMETRY_KEYS:
                self._ask(k, key, now)

    # -- what the devices say, as one limit for both sides ------------------------------------
    def limit(self) -> tuple[float, str]:
        """(factor for both sides' commands, why): 1 when all is well, 0 to stop."""
        r = self.profile.roboteq
        factor, why = 1.0, ""
        for k in self.controllers.values():
            for f, reason in self._conditions(k, r):
                if f < factor:
                    factor, why = f, f"{reason}:{k.name}"
        return factor, why

    def _conditions(self, k: Controller, r: Any) -> list[tuple[float, str]]:
        out: list[tuple[float, str]] = []
        if k.heartbeat_lost:
            out.append((0.0, "heartbeat_lost"))
        flags = fault_names(int(self.value(k, FAULT_FLAGS_KEY) or 0))
        out += [(0.0, f) for f in flags if f in STOP_FLAGS]
        temp = self.value(k, TEMPERATURE_KEY)
        if temp is not None and temp >= r.temp_stop_c:
            out.append((0.0, "overheat"))
        kinds = {emcy_kind(e.code) for e in k.emcy.active}
        if "overheat" in flags or "temperature" in kinds or (temp is not None and temp >= r.temp_derate_c):
            out.append((r.derate_factor, "hot"))
        amps = [abs(a) for key in MOTOR_AMPS_KEYS if (a := self.value(k, key)) is not None]
        if "current" in kinds or (amps and max(amps) >= r.amps_derate_a):
            out.append((r.derate_factor, "over_current"))
        return out

    def report_health(self) -> None:
        """Each controller's NMT state, heartbeat, fault flags, telemetry and last EMCY, in health."""
        for k in self.controllers.values():
            self.ctx.set_detail(f"nmt:{k.name}", k.nmt)
            self.ctx.set_detail(f"heartbeat:{k.name}", "lost" if k.heartbeat_lost else "ok")
            self.ctx.set_detail(f"faults:{k.name}", fault_names(int(self.value(k, FAULT_FLAGS_KEY) or 0)))
            for name, key in (("battery_v", BATTERY_VOLTS_KEY), ("temperature_c", TEMPERATURE_KEY)):
                v = self.value(k, key)
                self.ctx.set_detail(f"{name}:{k.name}", -1.0 if v is None else round(v, 2))
            amps = [self.value(k, key) for key in MOTOR_AMPS_KEYS]
            self.ctx.set_detail(
                f"motor_a:{k.name}", max((abs(a) for a in amps if a is not None), default=-1.0)
            )
            active = k.emcy.active
            self.ctx.set_detail(
                f"emcy:{k.name}",
                ""
                if not active
                else f"0x{active[-1].code:04X} {emcy_kind(active[-1].code)}: {active[-1].get_desc()}",
            )

    def value(self, k: Controller, key: tuple[int, int]) -> float | None:
        """A telemetry reading in SI units (volts, amps, °C; flags as a number), None before one."""
        item = k.telemetry.get(key)
        if item is None:
            return None
        scale = 0.1 if key == BATTERY_VOLTS_KEY or key in MOTOR_AMPS_KEYS else 1.0
        return item[0] * scale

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
                if self._ask(k, (r.speed_index, r.channels[side]), now) and k.first_request_ns is None:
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
            if k.heartbeat_ns is not None:
                k.heartbeat_ns = min(k.heartbeat_ns, now)
            if k.nmt_start_ns is not None:
                k.nmt_start_ns = min(k.nmt_start_ns, now)
        self.started_ns = min(self.started_ns, now)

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
        k = self._by_heartbeat_id.get(cid)
        if k is not None:
            self._on_heartbeat(k, payload, now)
            return False
        k = self._by_emcy_id.get(cid)
        if k is not None:
            self._on_emcy(k, payload, now)
            return False
        return None

    def _on_heartbeat(self, k: Controller, payload: bytes, now: int) -> None:
        """A heartbeat (or the boot-up message, state 0): the consumer's clock and the NMT state."""
        if len(payload) != 1:
            self.ctx.count(f"bad_frame:heartbeat_{k.name}")
            return
        state = payload[0] & 0x7F
        if state != 0 and state not in NMT_NAMES:
            self.ctx.count(f"bad_value:heartbeat_{k.name}")
            return
        if k.heartbeat_lost:
            self.ctx.log.warning("heartbeat", f"can: controller {k.name} heartbeat back")
        first_contact = k.heartbeat_ns is None and k.tpdo_ns is None and k.last_answer_ns is None
        k.heartbeat_ns = now
        k.heartbeat_lost = False
        if state == 0:
            # Boot-up: it (re)started, pre-operational, with no command and no EX latch.
            self.ctx.count(f"boot_ups:{k.name}")
            k.powered_on = first_contact
            k.nmt = NMT_STATES[127].lower()
            k.speed_rpm.clear()
            k.tpdo_ns = None
            self.rebooted.append(k)
            if self.profile.roboteq.nmt_start:
                self._start(k, now)
            return
        k.nmt = NMT_NAMES[state]
        # Not Operational (it booted before the driver's Start, or someone stopped it): start it
        # again, at most once a heartbeat period.
        if (
            state != 5
            and self.profile.roboteq.nmt_start
            and (k.nmt_start_ns is None or now - k.nmt_start_ns >= self._heartbeat_ns)
        ):
            self._start(k, now)

    def _on_emcy(self, k: Controller, payload: bytes, now: int) -> None:
        if len(payload) != 8:
            self.ctx.count(f"bad_frame:emcy_{k.name}")
            return
        k.emcy.on_emcy(EMCY_BASE + k.node_id, payload, now / NS)
        del k.emcy.log[:-EMCY_LOG_KEEP]
        entry = k.emcy.log[-1]
        self.ctx.count(f"emcys:{k.name}")
        self.emcys.append((k, entry))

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
                self.command_lost = True  # refused: again at the next tick (at most every COMMAND_MIN_GAP_S)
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
        if key in TELEMETRY_KEYS:
            self._on_telemetry(k, key, ans.data, now)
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

    def _on_telemetry(self, k: Controller, key: tuple[int, int], data: bytes, now: int) -> None:
        var = self.profile.var(*key)
        if len(data) != len(var) // 8:
            self.ctx.count(f"bad_frame:telemetry_{k.name}")
            return
        k.telemetry[key] = (var.decode_raw(data), now)
        asked = k.telemetry_asked_ns
        if asked is not None and all(
            key in k.telemetry and k.telemetry[key][1] >= asked and key not in k.pending
            for key in TELEMETRY_KEYS
        ):
            k.telemetry_asked_ns = None  # one sensors/power per complete set
            self.power_ready.append(k)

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
