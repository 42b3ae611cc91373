"""`tileloc foxglove` end to end: a real-time sim over real Zenoh, the server as its own process,
and a WebSocket client speaking foxglove.websocket.v1 that subscribes to the estimate's pose and
decodes it with the schema the server advertised."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

pytestmark = pytest.mark.timeout(240)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cmd: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen(cmd, stdout=log.open("wb"), stderr=subprocess.STDOUT, start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _decoder(channel: dict):  # noqa: ANN202
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _first_pose(port: int, timeout_s: float, subprotocol: str) -> tuple[dict, object, set[str]]:
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[subprotocol]) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == subprotocol
        channels: dict[int, dict] = {}
        subscribed = None
        while time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                if msg.get("op") == "unadvertise":  # as a viewer does: forget it, take the new one
                    for cid in msg["channelIds"]:
                        channels.pop(cid, None)
                        if subscribed is not None and subscribed["id"] == cid:
                            subscribed = None
                pose = [c for c in channels.values() if c["topic"] == "/estimate/pose"]
                if pose and subscribed is None:
                    subscribed = pose[0]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": subscribed["id"]}]}))
                continue
            # Binary: opcode 1 = message data: u32 subscription id, u64 log time, payload.
            if frame[0] == 1 and subscribed is not None:
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub_id == 7
                msg = _decoder(subscribed).FromString(frame[13:])
                return subscribed, (log_time, msg), {c["topic"] for c in channels.values()}
    raise AssertionError(f"no pose within {timeout_s} s; channels: {sorted(c['topic'] for c in channels.values())}")


@pytest.mark.parametrize(
    ("protocol", "subprotocol"), [("v1", "foxglove.websocket.v1"), ("sdk", "foxglove.sdk.v1")]
)
def test_foxglove_server_streams_the_pose_of_a_running_sim(
    tmp_path: Path, zenoh_overrides: list[str], tileloc_cmd: list[str], protocol: str, subprotocol: str
) -> None:
    sets = [a for o in zenoh_overrides for a in ("--set", o)]
    port = free_port()
    sim = _start([*tileloc_cmd, "sim", "--duration", "120", "--quiet", *sets], tmp_path / "sim.log")
    server = None
    try:
        server = _start(
            [*tileloc_cmd, "foxglove", "--port", str(port), "--protocol", protocol, "--wait", "60", *sets], tmp_path / "foxglove.log"
        )
        deadline = time.monotonic() + 90
        while True:  # the server listens once it has a Zenoh session
            try:
                subscribed, (log_time, pose), topics = asyncio.run(_first_pose(port, 90, subprotocol))
                break
            except ConnectionError:  # refused: not listening yet
                assert server.poll() is None, (tmp_path / "foxglove.log").read_text()
                assert time.monotonic() < deadline, "the server never listened"
                time.sleep(0.5)
        assert subscribed["schemaName"] == "foxglove.PoseInFrame"
        assert pose.frame_id == "world"
        # The sim starts at robot.initial_pose (0.083, 0.083) and drives the controller's patch.
        assert -1.0 < pose.pose.position.x < 3.5 and -1.0 < pose.pose.position.y < 2.5
        q = pose.pose.orientation
        assert q.x == q.y == 0.0 and abs(q.z**2 + q.w**2 - 1.0) < 1e-9  # a rotation about z only
        assert abs(log_time - time.time_ns()) < 60 * 10**9  # wall-clock log times
        assert {"state/estimate", "/tf", "/estimate/set", "camera/image"} <= topics
    finally:
        if server is not None:
            _stop(server)
        _stop(sim)
