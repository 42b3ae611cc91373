"""The `tileloc_local` python-can interface: a broadcast medium between buses (and processes)."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid

import can

from tileloc.sim.canbus import bus_dir


def _channel() -> str:
    return "t-" + uuid.uuid4().hex[:8]


def test_frames_reach_every_other_bus_but_not_the_sender() -> None:
    ch = _channel()
    a, b, c = (can.Bus(interface="tileloc_local", channel=ch, bitrate=500000) for _ in range(3))
    try:
        a.send(can.Message(arbitration_id=0x601, data=b"\x40\x03\x21\x01\0\0\0\0", is_extended_id=False))
        for rx in (b, c):
            msg = rx.recv(timeout=2.0)
            assert (
                msg is not None
                and msg.arbitration_id == 0x601
                and bytes(msg.data) == b"\x40\x03\x21\x01\0\0\0\0"
            )
            assert not msg.is_extended_id and not msg.is_error_frame
        assert a.recv(timeout=0) is None
        b.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))
        got = a.recv(timeout=2.0)
        assert got is not None and got.is_extended_id and got.arbitration_id == 0x1ABCDE and got.dlc == 0
    finally:
        for bus in (a, b, c):
            bus.shutdown()
    assert not list(bus_dir(ch).glob("*.sock"))  # shutdown removes its socket


def test_between_processes() -> None:
    ch = _channel()
    rx = can.Bus(interface="tileloc_local", channel=ch)
    code = (
        "import can, time\n"
        f"b = can.Bus(interface='tileloc_local', channel={ch!r})\n"
        "b.send(can.Message(arbitration_id=0x181, data=b'\\x07', is_extended_id=False))\n"
        "b.shutdown()\n"
    )
    try:
        subprocess.run([sys.executable, "-c", code], check=True, timeout=60, env=dict(os.environ))
        msg = rx.recv(timeout=5.0)
        assert msg is not None and msg.arbitration_id == 0x181 and bytes(msg.data) == b"\x07"
    finally:
        rx.shutdown()


def test_a_dead_peer_is_forgotten() -> None:
    ch = _channel()
    a = can.Bus(interface="tileloc_local", channel=ch)
    stale = bus_dir(ch) / "999999-0.sock"
    stale.touch()  # a socket file nobody listens on (a bus killed without shutdown)
    try:
        a.send(can.Message(arbitration_id=1, data=b"\x00", is_extended_id=False))  # must not raise
        assert not stale.exists()
    finally:
        a.shutdown()
