"""The Saturn CAN devices seen from the device side: two Roboteq controllers and an SBG compass.

The real CAN driver (`tileloc.drivers.can.CanNode`) talks to this exactly as to the robot: it
answers CANopen SDOs (each controller is a `canopen.LocalNode` built from the same `roboteq.eds`
the driver reads), turns motor commands into wheel-speed targets for a simulated robot, reports
the wheels' speeds back in motor RPM (answering speed queries, and in each controller's TPDO1
every 1/`odometry.rate_hz` when the profile says they are set up for it: `roboteq.tpdo_configured`,
`tpdo_map`), and sends SBG EKF/IMU frames (encoded with cantools from `saturn_sbg.dbc`) at
`compass.rate_hz`. It honours the controllers' own command watchdog
(`roboteq.watchdog_s` in the CAN profile: outputs 0 when commands stop) and their latching
Emergency Shutdown. Faults can be injected at any time through `emulator.faults`.

API for the simulator (the world owns the truth; the emulator only needs this much of it):

    from tileloc.sim.can_emulator import SaturnCanEmulator, SkidSteerPlant, Wheels

    plant = SkidSteerPlant(config)                  # or any object with the `Plant` methods
    emu = SaturnCanEmulator(bus, config, plant)     # bus: a python-can Bus on the driver's channel
    lockstep.every(1_000_000, lambda: emu.poll(lockstep.now_ns))   # fast sim: 1 kHz, deterministic
    ...
    plant.pose()  → (x_m, y_m, heading_rad)        # truth, for sim/truth and the renderer

    class Plant(Protocol):
        def set_wheel_targets(self, targets: Wheels, now_ns: int) -> None  # m/s the motors aim for
        def wheel_speeds(self) -> Wheels           # actual m/s of each wheel (what encoders see)
        def heading_rad(self) -> float             # true heading, counter-clockwise, radians
        def yaw_rate_rad_s(self) -> float
        def step(self, now_ns: int) -> None        # advance to now_ns

`Wheels` is (front_left, front_right, back_left, back_right) in m/s, positive forwards. With
`step_plant=True` (default) `poll()` steps the plant; a world that integrates the plant itself
passes `step_plant=False` and steps it in its own physics loop. Sensor noise and bias come from
`compass.*` and `odometry.noise_std_m_s` with a generator seeded by `sim.seed`.

Standalone, in real time, on a socketcan bus (vcan0 on a laptop, or inside the VM test):

    python -m tileloc.sim.can_emulator --channel vcan0 [--fault 2.0:silent=front ...]
    tileloc can-emulator --channel vcan0

Faults (`Faults`): `silent` devices ("front", "back", "compass") neither answer nor send;
`error_frame_hz` error frames per second (class `error_class`, Linux can/error.h bits);
`corrupt_fraction` of outgoing frames truncated or carrying out-of-range values; `delay_s`
added to every outgoing frame.
"""

from __future__ import annotations

import argparse
import heapq
import itertools
import json
import math
import random
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import can
import canopen
from canopen.sdo.exceptions import SdoAbortedError

from tileloc.drivers.can_profile import (
    ABORT_VALUE_RANGE,
    SDO_RX_BASE,
    SIDES,
    CanProfile,
    load_profile,
    node_ids,
)
from tileloc.runtime.config import Config
from tileloc.units import NS

CAN_ERR_BUSERROR = 0x80
CAN_ERR_BUSOFF = 0x40


class Wheels(NamedTuple):
    front_left: float
    front_right: float
    back_left: float
    back_right: float

    def side(self, controller: str, side: str) -> float:
        return getattr(self, f"{controller}_{side}")


ZERO_WHEELS = Wheels(0.0, 0.0, 0.0, 0.0)


class Plant(Protocol):
    def set_wheel_targets(self, targets: Wheels, now_ns: int) -> None: ...
    def wheel_speeds(self) -> Wheels: ...
    def heading_rad(self) -> float: ...
    def yaw_rate_rad_s(self) -> float: ...
    def step(self, now_ns: int) -> None: ...


class SkidSteerPlant:
    """A kinematic 4-wheel skid-steer: each wheel follows its target with a first-order lag.

    Side speed is the mean of its two wheels; v = (l + r)/2 and ω = (r − l)/track_width_eff_m
    (skid steer turns as if its track were wider than the wheels are apart).
    """

    def __init__(self, config: Config, tau_s: float = 0.05, start_ns: int = 0) -> None:
        self.x_m, self.y_m, self.heading = config.robot.initial_pose
        self.track_m = config.robot.track_width_eff_m
        self.tau_s = tau_s
        self.targets = ZERO_WHEELS
        self.speeds = ZERO_WHEELS
        self.t_ns = start_ns

    def set_wheel_targets(self, targets: Wheels, now_ns: int) -> None:
        self.targets = targets

    def wheel_speeds(self) -> Wheels:
        return self.speeds

    def heading_rad(self) -> float:
        return self.heading

    def yaw_rate_rad_s(self) -> float:
        s = self.speeds
        return ((s.front_right + s.back_right) - (s.front_left + s.back_left)) / 2.0 / self.track_m

    def pose(self) -> tuple[float, float, float]:
        return self.x_m, self.y_m, self.heading

    def step(self, now_ns: int) -> None:
        dt = (now_ns - self.t_ns) / NS
        if dt <= 0:
            return
        self.t_ns = now_ns
        a = 1.0 - math.exp(-dt / self.tau_s)
        self.speeds = Wheels(*(v + a * (t - v) for v, t in zip(self.speeds, self.targets, strict=True)))
        s = self.speeds
        v = (s.front_left + s.back_left + s.front_right + s.back_right) / 4.0
        w = self.yaw_rate_rad_s()
        mid = self.heading + 0.5 * w * dt
        self.x_m += v * math.cos(mid) * dt
        self.y_m += v * math.sin(mid) * dt
        self.heading = math.atan2(math.sin(self.heading + w * dt), math.cos(self.heading + w * dt))


@dataclass
class Faults:
    silent: set[str] = field(default_factory=set)  # "front", "back", "compass"
    error_frame_hz: float = 0.0
    error_class: int = CAN_ERR_BUSERROR
    corrupt_fraction: float = 0.0
    delay_s: float = 0.0

    def set(self, key: str, value: str) -> None:
        """`key=value` from a command line: silent=front,compass | error_frame_hz=50 | ..."""
        if key == "silent":
            self.silent = {s for s in value.split(",") if s}
        elif key in ("error_frame_hz", "corrupt_fraction", "delay_s"):
            setattr(self, key, float(value))
        elif key == "error_class":
            self.error_class = int(value, 0)
        elif key == "clear":
            self.__init__()  # type: ignore[misc]
        else:
            raise ValueError(f"unknown fault {key!r}")


class CommandRecord(NamedTuple):
    t_ns: int  # emulator time when the command was applied
    controller: str
    channel: int
    value: int
    bus_ts: float  # the frame's bus timestamp (socketcan: kernel receive time, s since the epoch)


@dataclass
class _Controller:
    name: str
    node: canopen.LocalNode
    commands: dict[int, int] = field(default_factory=dict)  # channel → last command
    last_cmd_ns: int | None = None
    shutdown: bool = False  # Roboteq EX latched
    watchdog_tripped: bool = False


class _Network(canopen.Network):
    """A canopen Network whose sends go through the emulator (faults, delays) instead of the bus."""

    def __init__(self, emit: Any) -> None:
        super().__init__(None)
        self._emit = emit

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._emit(can_id, bytes(data))


class SaturnCanEmulator:
    def __init__(
        self,
        bus: can.BusABC,
        config: Config,
        plant: Plant | None = None,
        step_plant: bool = True,
        start_ns: int = 0,
        log_size: int = 100_000,
    ) -> None:
        self.bus = bus
        self.config = config
        self.profile: CanProfile = load_profile(config)
        self.plant: Plant = plant if plant is not None else SkidSteerPlant(config, start_ns=start_ns)
        self.step_plant = step_plant
        self.faults = Faults()
        self.rng = random.Random(config.sim.seed)
        self.command_log: deque[CommandRecord] = deque(maxlen=log_size)
        self.sent = 0
        self.send_errors = 0
        self.now_ns = start_ns
        self._radius_m = config.robot.wheel_radius_m
        self._net = _Network(self._emit)
        self.controllers: dict[str, _Controller] = {}
        self._by_request_id: dict[int, _Controller] = {}
        for name, node_id in node_ids(config).items():
            node = canopen.LocalNode(node_id, self.profile.od)
            k = _Controller(name, node)
            node.add_write_callback(lambda k=k, **kw: self._on_write(k, **kw))
            node.add_read_callback(lambda k=k, **kw: self._on_read(k, **kw))
            self._net.add_node(node)
            self.controllers[name] = k
            self._by_request_id[SDO_RX_BASE + node_id] = k
        base = config.can.compass_base_id
        db = self.profile.db
        self._euler = db.get_message_by_name("SBG_ECAN_MSG_EKF_EULER")
        self._acc = db.get_message_by_name("SBG_ECAN_MSG_EKF_ORIENTATION_ACC")
        self._gyro = db.get_message_by_name("SBG_ECAN_MSG_IMU_GYRO")
        self._status = db.get_message_by_name("SBG_ECAN_MSG_STATUS_03")
        self._ids = {
            m.name: self.profile.sbg_id(m.name, base)
            for m in (self._euler, self._acc, self._gyro, self._status)
        }
        self._compass_period_ns = int(NS / config.compass.rate_hz)
        self._status_period_ns = int(self.profile.sbg.status_period_s * NS)
        self._next_compass_ns = start_ns
        self._next_status_ns = start_ns
        self._next_error_ns: int | None = None
        # TPDO1 of each controller, if the profile says they are set up to send it (at the odometry
        # rate: the controllers' CTPS matches the driver's odometry.rate_hz).
        r = self.profile.roboteq
        self._tpdo_period_ns = int(NS / config.odometry.rate_hz) if r.tpdo_configured else 0
        self._next_tpdo_ns = start_ns
        self._tpdo_ids = {r.tpdo_cob_base + k.node.id: k for k in self.controllers.values()}
        self._delayed: list[tuple[int, int, can.Message]] = []
        self._order = itertools.count()
        self.heading_valid = True
        self._rx_ts = 0.0

    def start_at(self, t_ns: int) -> None:
        """Begin the device clock at `t_ns` (the simulator's world starts after its slow setup)."""
        self.now_ns = self._next_compass_ns = self._next_status_ns = self._next_tpdo_ns = t_ns

    # -- the device side of SDO ----------------------------------------------------------------
    def _on_write(self, k: _Controller, index: int, subindex: int, od: Any, data: bytes) -> None:
        r = self.profile.roboteq
        if index == r.command_index:
            value = int(od.decode_raw(data))
            if (od.min is not None and value < od.min) or (od.max is not None and value > od.max):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            k.commands[subindex] = value
            k.last_cmd_ns = self.now_ns
            k.watchdog_tripped = False
            self.command_log.append(CommandRecord(self.now_ns, k.name, subindex, value, self._rx_ts))
        elif index == r.estop_index:
            k.shutdown = True
        elif index == r.release_index:
            k.shutdown = False

    def _on_read(self, k: _Controller, index: int, subindex: int, od: Any) -> int | None:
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

    def _targets(self) -> Wheels:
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

    # -- polling -------------------------------------------------------------------------------
    def poll(self, now_ns: int) -> None:
        """Handle every frame received so far, advance the robot, send what is due by `now_ns`."""
        self.now_ns = now_ns
        for _ in range(10_000):
            try:
                msg = self.bus.recv(timeout=0)
            except (can.CanError, OSError):
                self.send_errors += 1
                break
            if msg is None:
                break
            self.handle(msg)
        self.plant.set_wheel_targets(self._targets(), now_ns)
        if self.step_plant:
            self.plant.step(now_ns)
        self._send_periodic(now_ns)
        self._release_delayed(now_ns)

    def handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        k = self._by_request_id.get(msg.arbitration_id)
        if k is None or k.name in self.faults.silent:
            return
        if len(msg.data) != 8:
            return  # CiA 301: SDO frames are 8 bytes; a real server ignores others
        self._rx_ts = msg.timestamp
        self._net.notify(msg.arbitration_id, bytearray(msg.data), msg.timestamp)

    def _send_periodic(self, now: int) -> None:
        f = self.faults
        if f.error_frame_hz > 0:
            if self._next_error_ns is None:
                self._next_error_ns = now
            while self._next_error_ns <= now:
                self._emit_raw(can.Message(is_error_frame=True, arbitration_id=f.error_class, data=bytes(8)))
                self._next_error_ns += int(NS / f.error_frame_hz)
        else:
            self._next_error_ns = None
        if self._tpdo_period_ns and self._next_tpdo_ns <= now:
            while self._next_tpdo_ns <= now:  # one frame for this instant, as for the compass
                self._next_tpdo_ns += self._tpdo_period_ns
            self._send_tpdos()
        if "compass" in f.silent:
            self._next_compass_ns = max(self._next_compass_ns, now)
            return
        while self._next_status_ns <= now:
            self._next_status_ns += self._status_period_ns
            self._emit_sbg(self._status, {
                "SOLUTION_MODE": 2, "ATTITUDE_VALID": 1, "HEADING_VALID": int(self.heading_valid),
                "SOLUTION_FLAGS": 0, "HEAVE_STATUS": 0,
            })  # fmt: skip
        if self._next_compass_ns <= now:
            # One sample for this instant, however many periods passed (a sensor does not replay).
            while self._next_compass_ns <= now:
                self._next_compass_ns += self._compass_period_ns
            c = self.config.compass
            s = self.profile.sbg
            heading = self.plant.heading_rad() + c.bias_rad
            if c.noise_std_rad:
                heading += self.rng.gauss(0.0, c.noise_std_rad)
            yaw = s.heading_sign * (heading - s.heading_offset_rad)
            yaw = math.atan2(math.sin(yaw), math.cos(yaw))
            yaw = max(-3.1416, min(3.1416, yaw))
            rate = s.rate_sign * self.plant.yaw_rate_rad_s()
            self._emit_sbg(self._gyro, {"GYRO_X": 0.0, "GYRO_Y": 0.0, "GYRO_Z": max(-32.0, min(32.0, rate))})
            sigma = max(c.noise_std_rad, 1e-4)
            self._emit_sbg(self._acc, {"ROLL_ACC": sigma, "PITCH_ACC": sigma, "YAW_ACC": min(sigma, 3.14)})
            self._emit_sbg(self._euler, {"ROLL": 0.0, "PITCH": 0.0, "YAW": yaw})

    def _send_tpdos(self) -> None:
        """Each controller's TPDO1: its mapped objects read now, as an SDO upload would read them."""
        for cob_id, k in self._tpdo_ids.items():
            if k.name in self.faults.silent:
                continue
            data = b"".join(k.node.get_data(i, sub) for i, sub in self.profile.roboteq.tpdo_map)
            self._emit(cob_id, data)

    def _emit_sbg(self, m: Any, values: dict[str, float]) -> None:
        self._emit(self._ids[m.name], m.encode(values, strict=True))

    # -- sending, through the faults -----------------------------------------------------------
    def _emit(self, can_id: int, data: bytes) -> None:
        if self.faults.corrupt_fraction > 0 and self.rng.random() < self.faults.corrupt_fraction:
            data = self._corrupt(can_id, data)
        self._emit_raw(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def _corrupt(self, can_id: int, data: bytes) -> bytes:
        if self.rng.random() < 0.5 or not data:
            return data[:-1]  # wrong length
        b = bytearray(data)
        if can_id == self._ids["SBG_ECAN_MSG_EKF_EULER"]:
            b[4:6] = (0x7FFF).to_bytes(2, "little")  # yaw 3.2767 rad: beyond ±π
        elif can_id in self._tpdo_ids:  # every mapped object absurd (a speed of 0x7F7F7F7F)
            b[:] = b"\x7f" * len(b)
        elif len(b) == 8 and b[0] >> 5 == 2:  # an SDO upload answer: an absurd speed
            b[4:8] = (0x7FFFFFFF).to_bytes(4, "little")
        else:
            return data[:-1]
        return bytes(b)

    def _emit_raw(self, msg: can.Message) -> None:
        if self.faults.delay_s > 0:
            release = self.now_ns + int(self.faults.delay_s * NS)
            heapq.heappush(self._delayed, (release, next(self._order), msg))
            return
        self._bus_send(msg)

    def _release_delayed(self, now: int) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            release, _, msg = heapq.heappop(self._delayed)
            self._bus_send(msg, release)

    def _bus_send(self, msg: can.Message, at_ns: int | None = None) -> None:
        # Stamped with the device's time (what the plant was stepped to): a bus that preserves
        # timestamps carries it, so a late emulator does not misdate the state it reports.
        msg.timestamp = (self.now_ns if at_ns is None else at_ns) / NS
        try:
            self.bus.send(msg)
            self.sent += 1
        except (can.CanError, OSError):
            self.send_errors += 1  # a device on a failing bus just loses the frame

    def next_due_ns(self) -> int:
        """When the emulator next has something to send on its own (for a real-time loop)."""
        due = [self._next_compass_ns, self._next_status_ns]
        if self._tpdo_period_ns:
            due.append(self._next_tpdo_ns)
        if self._next_error_ns is not None:
            due.append(self._next_error_ns)
        if self._delayed:
            due.append(self._delayed[0][0])
        return min(due)

    def run_realtime(self, stop: Any, clock: Any = time.monotonic_ns, max_wait_s: float = 0.01) -> None:
        """Serve the bus until `stop()` is true: block on receive until the next frame is due."""
        t0 = clock()
        while not stop():
            now = clock() - t0
            wait = min(max((self.next_due_ns() - now) / NS, 0.0), max_wait_s)
            try:
                msg = self.bus.recv(timeout=wait)
            except (can.CanError, OSError):
                self.send_errors += 1
                time.sleep(wait or 0.01)
                msg = None
            self.now_ns = clock() - t0
            if msg is not None:
                self.handle(msg)
            self.poll(clock() - t0)

    def summary(self) -> dict[str, Any]:
        return {
            "sent": self.sent,
            "send_errors": self.send_errors,
            "commands_received": len(self.command_log),
            "motor_commands": {f"{c}_{s}": v for (c, s), v in self.motor_commands().items()},
            "watchdog_tripped": {n: k.watchdog_tripped for n, k in self.controllers.items()},
            "pose": list(getattr(self.plant, "pose", lambda: (math.nan,) * 3)()),
        }


# -- standalone ----------------------------------------------------------------------------------
def parse_fault(text: str) -> tuple[float, str, str]:
    """`T:key=value` (T seconds after start), e.g. `2.5:silent=front`, `4:error_frame_hz=100`."""
    t, sep, rest = text.partition(":")
    key, eq, value = rest.partition("=")
    if not sep or (not eq and key != "clear"):
        raise argparse.ArgumentTypeError(f"fault {text!r}: expected T:key=value")
    return float(t), key, value


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    p.add_argument("--channel", default=None, help="CAN channel (default: can.channel from the config)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (default: until ^C)")
    p.add_argument("--fault", action="append", type=parse_fault, default=[], metavar="T:KEY=VALUE",
                   help="inject a fault T s after start: silent=front,back,compass | error_frame_hz=N | "
                        "error_class=0x40 | corrupt_fraction=F | delay_s=S | clear")  # fmt: skip
    p.add_argument("--log", metavar="FILE", help="write every received motor command as JSON lines at exit")
    p.add_argument("--control-stdin", action="store_true",
                   help="read faults from stdin, one KEY=VALUE a line (e.g. silent=back, clear=), applied at once")  # fmt: skip


def _run(args: argparse.Namespace) -> int:
    from tileloc.runtime.config import config_from_args

    config = config_from_args(args)
    if args.interface == "udp_multicast":
        print("can-emulator: udp_multicast is refused: its traffic leaves the host", file=sys.stderr)
        return 2
    channel = args.channel or config.can.channel
    try:
        bus = can.Bus(interface=args.interface, channel=channel, bitrate=config.can.bitrate)
    except Exception as exc:
        print(f"can-emulator: cannot open {args.interface}:{channel}: {exc}", file=sys.stderr)
        return 1
    emu = SaturnCanEmulator(bus, config)
    stopping = False

    def on_signal(*_: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    faults = sorted(args.fault)
    t0 = time.monotonic()
    pending: deque[str] = deque()
    if args.control_stdin:
        import threading

        def read_stdin() -> None:
            for line in sys.stdin:
                pending.append(line.strip())

        threading.Thread(target=read_stdin, daemon=True).start()
    print(json.dumps({"event": "ready", "interface": args.interface, "channel": channel}), flush=True)

    def stop() -> bool:
        elapsed = time.monotonic() - t0
        while faults and faults[0][0] <= elapsed:
            _, key, value = faults.pop(0)
            emu.faults.set(key, value)
            print(json.dumps({"event": "fault", "t_s": round(elapsed, 3), key: value}), flush=True)
        while pending:
            key, _, value = pending.popleft().partition("=")
            try:
                emu.faults.set(key, value)
            except ValueError as exc:
                print(json.dumps({"event": "error", "error": str(exc)}), flush=True)
                continue
            print(json.dumps({"event": "fault", "t_s": round(elapsed, 3), key: value}), flush=True)
        return stopping or (args.duration > 0 and elapsed >= args.duration)

    try:
        emu.run_realtime(stop)
    finally:
        if args.log:
            with open(args.log, "w") as f:
                for rec in emu.command_log:
                    f.write(json.dumps(rec._asdict()) + "\n")
        print(json.dumps({"event": "exit", **emu.summary()}), flush=True)
        bus.shutdown()
    return 0


def _command() -> Any:
    from tileloc.runtime.cli import Command

    return Command(
        help="emulate the Saturn CAN devices (2 Roboteq + SBG) on a CAN bus, in real time",
        run=_run,
        add_arguments=_add_arguments,
    )


COMMAND = _command()


def main(argv: list[str] | None = None) -> int:
    from tileloc.runtime.cli import add_config_arguments

    parser = argparse.ArgumentParser(prog="python -m tileloc.sim.can_emulator", description=COMMAND.help)
    add_config_arguments(parser)
    _add_arguments(parser)
    return _run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
