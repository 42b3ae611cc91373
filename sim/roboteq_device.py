"""The two Roboteq controllers seen from the device side: CANopen SDO server, TPDO1, watchdog, EX.

Each controller is a `canopen.LocalNode` built from the same `roboteq.eds` the driver reads. Motor
commands (0x2000) become wheel-speed targets for the plant; speed reads (0x2103) and TPDO1 report
the plant's wheel speeds in motor RPM. The controllers' own command watchdog (`roboteq.watchdog_s`:
outputs 0 when commands stop) and their latching Emergency Shutdown (0x200C, released by 0x200D)
are honoured. Part of `tileloc.sim.can_emulator.SaturnCanEmulator`, which owns the bus and faults.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import canopen
from canopen.sdo.exceptions import SdoAbortedError

from tileloc.drivers.can_profile import ABORT_VALUE_RANGE, SDO_RX_BASE, SIDES, CanProfile
from tileloc.runtime.config import Config
from tileloc.sim.world import Plant, Wheels

NS = 1_000_000_000


class CommandRecord(NamedTuple):
    t_ns: int  # emulator time when the command was applied
    controller: str
    channel: int
    value: int
    bus_ts: float  # the frame's bus timestamp (socketcan: kernel receive time, s since the epoch)


@dataclass
class RoboteqState:
    name: str
    node: canopen.LocalNode
    commands: dict[int, int] = field(default_factory=dict)  # channel → last command
    last_cmd_ns: int | None = None
    shutdown: bool = False  # Roboteq EX latched
    watchdog_tripped: bool = False


class _Network(canopen.Network):
    """A canopen Network whose sends go through the emulator (faults, delays) instead of the bus."""

    def __init__(self, emit: Callable[[int, bytes], None]) -> None:
        super().__init__(None)
        self._emit = emit

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._emit(can_id, bytes(data))


class RoboteqDevices:
    """The controllers named in `node_ids`, answering on `emit` and driving `plant`."""

    def __init__(
        self,
        config: Config,
        profile: CanProfile,
        node_ids: dict[str, int],
        plant: Plant,
        rng: random.Random,
        emit: Callable[[int, bytes], None],
        command_log: Any,
    ) -> None:
        self.config = config
        self.profile = profile
        self.plant = plant
        self.rng = rng
        self._emit = emit
        self.command_log = command_log
        self.now_ns = 0
        self.rx_ts = 0.0  # the bus timestamp of the frame being handled
        self._radius_m = config.robot.wheel_radius_m
        self._net = _Network(emit)
        self.controllers: dict[str, RoboteqState] = {}
        self.by_request_id: dict[int, RoboteqState] = {}
        for name, node_id in node_ids.items():
            node = canopen.LocalNode(node_id, profile.od)
            k = RoboteqState(name, node)
            node.add_write_callback(lambda k=k, **kw: self._on_write(k, **kw))
            node.add_read_callback(lambda k=k, **kw: self._on_read(k, **kw))
            self._net.add_node(node)
            self.controllers[name] = k
            self.by_request_id[SDO_RX_BASE + node_id] = k
        r = profile.roboteq
        self.tpdo_ids = {r.tpdo_cob_base + k.node.id: k for k in self.controllers.values()}

    def handle_sdo(self, k: RoboteqState, can_id: int, data: bytearray, timestamp: float) -> None:
        self.rx_ts = timestamp
        self._net.notify(can_id, data, timestamp)

    # -- the device side of SDO ----------------------------------------------------------------
    def _on_write(self, k: RoboteqState, index: int, subindex: int, od: Any, data: bytes) -> None:
        r = self.profile.roboteq
        if index == r.command_index:
            value = int(od.decode_raw(data))
            if (od.min is not None and value < od.min) or (od.max is not None and value > od.max):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            k.commands[subindex] = value
            k.last_cmd_ns = self.now_ns
            k.watchdog_tripped = False
            self.command_log.append(CommandRecord(self.now_ns, k.name, subindex, value, self.rx_ts))
        elif index == r.estop_index:
            k.shutdown = True
        elif index == r.release_index:
            k.shutdown = False

    def _on_read(self, k: RoboteqState, index: int, subindex: int, od: Any) -> int | None:
        r = self.profile.roboteq
        if index != r.speed_index:
            return None
        side = next((s for s in SIDES if r.channels[s] == subindex), None)
        if side is None:
            return 0
        v = self.plant.wheel_speeds().side(k.name, side)
        v += (
            self.rng.gauss(0.0, self.config.odometry.noise_std_m_s)
            if self.config.odometry.noise_std_m_s
            else 0.0
        )
        return int(round(self.profile.wheel_to_rpm(v, side, self._radius_m)))

    # -- outputs ---------------------------------------------------------------------------------
    def targets(self) -> Wheels:
        r = self.profile.roboteq
        out: dict[str, float] = {}
        for name, k in self.controllers.items():
            expired = k.last_cmd_ns is None or self.now_ns - k.last_cmd_ns > r.watchdog_s * NS
            if expired and k.last_cmd_ns is not None and not k.watchdog_tripped:
                k.watchdog_tripped = True
            for side in SIDES:
                cmd = 0 if (expired or k.shutdown) else k.commands.get(r.channels[side], 0)
                out[f"{name}_{side}"] = self.profile.command_to_wheel(cmd, side, self._radius_m)
        return Wheels(**out)

    def motor_commands(self) -> dict[tuple[str, str], int]:
        """(controller, side) → the command its outputs apply now (0 when watchdog or EX stop them)."""
        r = self.profile.roboteq
        out = {}
        for name, k in self.controllers.items():
            expired = k.last_cmd_ns is None or self.now_ns - k.last_cmd_ns > r.watchdog_s * NS
            for side in SIDES:
                out[(name, side)] = 0 if (expired or k.shutdown) else k.commands.get(r.channels[side], 0)
        return out

    def send_tpdos(self, silent: set[str]) -> None:
        """Each controller's TPDO1: its mapped objects read now, as an SDO upload would read them."""
        for cob_id, k in self.tpdo_ids.items():
            if k.name in silent:
                continue
            data = b"".join(k.node.get_data(i, sub) for i, sub in self.profile.roboteq.tpdo_map)
            self._emit(cob_id, data)
