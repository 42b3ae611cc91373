"""`tileloc foxglove`: the robot's Zenoh traffic as a Foxglove WebSocket server (foxglove-sdk).

Foxglove (or Lichtblick) opens `ws://127.0.0.1:8765` ("Foxglove WebSocket" connection) and sees
the channels a recording has: every tileloc key by its path (`state/estimate`, ... JSON with the
flat schemas), `camera/image` as foxglove.RawImage (no encoding work: loopback has the bandwidth), and the derived `/tf`, `/estimate/pose`,
`/estimate/set`, `/scene/*` (foxglove_scene.py). Log times are the wall clock at receipt.

Two servers: by default `foxglove.websocket.v1` (the open ws-protocol spec, which Lichtblick and
Foxglove both speak) on the `websockets` package; `--protocol sdk` the foxglove-sdk's own server,
whose protocol is `foxglove.sdk.v1` (current Foxglove only).

Zenoh callbacks only enqueue; one thread converts and logs (bounded queue: a slow viewer or a
burst drops and counts, never stalls Zenoh). The server binds loopback by default: on the robot,
reach it through an SSH tunnel, or bind another address on purpose with `--host`.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import queue
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

from tileloc.runtime.cli import Command
from tileloc.runtime.framework.config import Config

DEFAULT_PORT = 8765


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    encoding: str  # message encoding: json, protobuf
    schema_name: str
    schema_encoding: str  # jsonschema, protobuf, or "" (schemaless)
    schema: bytes


class SdkSink:
    """Channels on a foxglove-sdk Context, served by the SDK's own server (foxglove.sdk.v1)."""

    def __init__(self) -> None:
        import foxglove

        self.context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        # Zenoh calls log from several threads: two first samples of one topic must not each make a
        # channel (the one dropped is unadvertised, and a client that subscribed to it gets nothing).
        self._channels_lock = threading.Lock()

    def log(self, spec: ChannelSpec, data: bytes, t_ns: int) -> None:
        self.open(spec).log(data, log_time=t_ns)

    def open(self, spec: ChannelSpec) -> Any:
        """`spec`'s channel, made the first time."""
        ch = self._channels.get(spec.topic)
        if ch is None:
            with self._channels_lock:
                ch = self._channels.get(spec.topic) or self._new_channel(spec)
        return ch

    def _new_channel(self, spec: ChannelSpec) -> Any:
        import foxglove

        schema = (
            foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema)
            if spec.schema_encoding
            else None
        )
        ch = self._channels[spec.topic] = foxglove.Channel(
            spec.topic, message_encoding=spec.encoding, schema=schema, context=self.context
        )
        return ch


class WsV1Server:
    """The Foxglove WebSocket protocol `foxglove.websocket.v1` (foxglove/ws-protocol), the one
    Lichtblick and Foxglove both open, on the `websockets` package: serverInfo and advertise on
    connect, subscribe/unsubscribe, binary message data (opcode 1, u32 subscription id, u64 log
    time, payload). Each client has a bounded queue; a slow one loses its oldest messages,
    counted in `dropped`."""

    SUBPROTOCOL = "foxglove.websocket.v1"

    def __init__(self, host: str, port: int, name: str, client_queue: int = 512) -> None:
        self.host, self.name = host, name
        self._requested_port = port
        self.port = 0
        self._client_queue = client_queue
        self._specs: dict[int, ChannelSpec] = {}
        self._ids: dict[str, int] = {}
        self._clients: dict[Any, dict[str, Any]] = {}
        self.dropped = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="foxglove-ws", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # bind failures reach the constructor
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        import websockets

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with websockets.serve(
            self._client, self.host, self._requested_port, subprotocols=[self.SUBPROTOCOL]  # type: ignore[list-item]
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def _channel_json(self, cid: int, spec: ChannelSpec) -> dict[str, Any]:
        schema = base64.b64encode(spec.schema).decode() if spec.schema_encoding == "protobuf" else spec.schema.decode()
        out = {"id": cid, "topic": spec.topic, "encoding": spec.encoding, "schemaName": spec.schema_name, "schema": schema}
        if spec.schema_encoding:
            out["schemaEncoding"] = spec.schema_encoding
        return out

    async def _client(self, ws: Any) -> None:
        if ws.subprotocol != self.SUBPROTOCOL:
            await ws.close(1002, f"subprotocol {self.SUBPROTOCOL} required")
            return
        state: dict[str, Any] = {"subs": {}, "queue": asyncio.Queue(self._client_queue)}
        self._clients[ws] = state
        sender = asyncio.create_task(self._send_loop(ws, state["queue"]))
        try:
            await ws.send(
                json.dumps(
                    {"op": "serverInfo", "name": self.name, "capabilities": [], "supportedEncodings": [],
                     "metadata": {}, "sessionId": str(id(self))}
                )
            )
            if self._specs:
                chans = [self._channel_json(c, s) for c, s in self._specs.items()]
                await ws.send(json.dumps({"op": "advertise", "channels": chans}))
            async for frame in ws:
                if isinstance(frame, str):
                    self._on_request(state, frame)
        except Exception:  # a client going away mid-send is not the server's problem
            pass
        finally:
            sender.cancel()
            self._clients.pop(ws, None)

    def _on_request(self, state: dict[str, Any], frame: str) -> None:
        try:
            req = json.loads(frame)
            if req.get("op") == "subscribe":
                for sub in req.get("subscriptions", []):
                    state["subs"][int(sub["channelId"])] = int(sub["id"])
            elif req.get("op") == "unsubscribe":
                gone = {int(i) for i in req.get("subscriptionIds", [])}
                state["subs"] = {c: i for c, i in state["subs"].items() if i not in gone}
        except (ValueError, KeyError, TypeError, AttributeError):  # a bad request is ignored
            pass

    async def _send_loop(self, ws: Any, q: asyncio.Queue[Any]) -> None:
        while True:
            await ws.send(await q.get())

    def _enqueue(self, q: asyncio.Queue[Any], item: Any) -> None:
        if q.full():  # the oldest goes: a viewer wants what is happening now
            q.get_nowait()
            self.dropped += 1
        q.put_nowait(item)

    def _deliver(self, cid: int, data: bytes, t_ns: int, new: ChannelSpec | None) -> None:  # loop thread
        advert = None if new is None else json.dumps({"op": "advertise", "channels": [self._channel_json(cid, new)]})
        for state in list(self._clients.values()):
            if advert is not None:
                self._enqueue(state["queue"], advert)
            sub = state["subs"].get(cid)
            if sub is not None:
                self._enqueue(state["queue"], struct.pack("<BIQ", 1, sub, t_ns) + data)

    def log(self, spec: ChannelSpec, data: bytes, t_ns: int) -> None:
        """Any thread: publish on `spec`'s channel (advertised to every client the first time)."""
        cid = self._ids.get(spec.topic)
        new = None
        if cid is None:
            cid = self._ids[spec.topic] = len(self._ids) + 1
            self._specs[cid] = new = spec
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._deliver, cid, data, t_ns, new)

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout=10)


class FoxgloveBridge:
    """Zenoh samples in (`on_sample`), Foxglove channels out, on a sink (WsV1Server or SdkSink)."""

    def __init__(self, config: Config, sink: Any, image_format: str = "raw", queue_size: int = 256) -> None:
        from tileloc.runtime.bridges.foxglove_scene import FloorSpec, FoxgloveScene

        self.config = config
        self.sink = sink
        self.image_format = image_format
        self.scene = FoxgloveScene(FloorSpec.from_config(config), 0)
        self._specs: dict[str, ChannelSpec] = {}
        self._queue: queue.Queue[tuple[str, bytes, int] | None] = queue.Queue(maxsize=queue_size)
        self.dropped = 0
        self.logged = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name="foxglove-bridge", daemon=True)
        self._thread.start()

    def on_sample(self, full_key: str, payload: bytes) -> None:  # Zenoh thread: enqueue only
        try:
            self._queue.put_nowait((full_key, payload, time.time_ns()))
        except queue.Full:
            self.dropped += 1

    def _protobuf_spec(self, topic: str, cls: type) -> ChannelSpec:
        spec = self._specs.get(topic)
        if spec is None:
            s = cls.get_schema()  # type: ignore[attr-defined]
            spec = self._specs[topic] = ChannelSpec(topic, "protobuf", s.name, s.encoding, bytes(s.data))
        return spec

    def _json_spec(self, path: str) -> ChannelSpec:
        from tileloc.runtime.bridges.foxglove_scene import flat_schema
        from tileloc.runtime.framework.keys import message_type

        spec = self._specs.get(path)
        if spec is None:
            try:
                mt = message_type(path)
                schema = json.dumps(flat_schema(mt)).encode()
                spec = ChannelSpec(path, "json", f"tileloc.{mt.__name__}", "jsonschema", schema)
            except KeyError:
                spec = ChannelSpec(path, "json", "", "", b"")
            self._specs[path] = spec
        return spec

    def known_specs(self) -> list[ChannelSpec]:
        """The channels every robot has (the scene's topics and the key table's fixed keys), so a
        sink can make them before any client connects: the SDK's server can lose a channel made
        while a client is connecting (its subscription then names a channel it does not know)."""
        from tileloc.runtime.bridges.foxglove_scene import TOPICS
        from tileloc.runtime.framework.keys import KEYS

        specs = [self._protobuf_spec(topic, cls) for topic, cls in TOPICS.items()]
        return specs + [self._json_spec(path) for path in KEYS if "*" not in path and path != "camera/image"]

    def handle(self, full_key: str, payload: bytes, t_ns: int) -> None:
        """Log one Zenoh sample (and what derives from it) on the sink's channels."""
        import foxglove.messages as fm

        from tileloc.runtime.bridges.foxglove_scene import TOPICS
        from tileloc.runtime.bridges.recording import image_message, key_path

        path = key_path(full_key)
        if path == "camera/image":
            cls = fm.RawImage if self.image_format == "raw" else fm.CompressedImage
            data = image_message(payload, self.image_format)  # type: ignore[arg-type]
            self.sink.log(self._protobuf_spec(path, cls), data, t_ns)
            self.logged += 1
            return
        self.sink.log(self._json_spec(path), payload, t_ns)
        self.logged += 1
        for topic, msg in self.scene.derive(path, payload, t_ns):
            self.sink.log(self._protobuf_spec(topic, TOPICS[topic]), msg.encode(), t_ns)  # type: ignore[attr-defined]
            self.logged += 1

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            try:
                self.handle(*item)
            except Exception:  # a malformed sample must not end the bridge
                self.failed += 1

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=5)


def _foxglove(args: argparse.Namespace) -> int:
    from tileloc.runtime.cli.tools import _open_bus, _Stopper
    from tileloc.runtime.framework.config import config_from_args
    from tileloc.runtime.framework.keys import key

    config = config_from_args(args)
    bus = _open_bus(config, args.wait, "foxglove")
    if bus is None:
        return 1
    name = f"tileloc {config.robot.id}"
    server: Any
    try:
        if args.protocol == "sdk":
            import foxglove

            sink: Any = SdkSink()
            bridge = FoxgloveBridge(config, sink, image_format=args.image_format)
            for spec in bridge.known_specs():
                sink.open(spec)
            server = foxglove.start_server(name=name, host=args.host, port=args.port, context=sink.context)
        else:
            server = sink = WsV1Server(args.host, args.port, name)
            bridge = FoxgloveBridge(config, sink, image_format=args.image_format)
    except Exception as exc:  # port in use, bad address
        print(f"tileloc foxglove: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        bus.close()
        return 1
    bus.subscribe(key(config.robot.id, "**"), bridge.on_sample)
    stop = _Stopper(args.duration)
    print(
        f"tileloc foxglove: serving ws://{args.host}:{server.port} ({args.protocol}), ^C to stop",
        file=sys.stderr,
        flush=True,
    )
    try:
        while not stop.stopped.wait(0.2) and stop.left() > 0:
            pass
    finally:
        bus.close()
        bridge.close()
        server.stop()
    print(json.dumps({"logged": bridge.logged, "dropped": bridge.dropped, "failed": bridge.failed}), flush=True)
    return 0


def _foxglove_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0: any free)")
    p.add_argument("--image-format", choices=["raw", "png", "jpeg"], default="raw")
    p.add_argument(
        "--protocol",
        choices=["v1", "sdk"],
        default="v1",
        help="v1: foxglove.websocket.v1 (Lichtblick, Foxglove; default); sdk: the foxglove-sdk's own "
        "server (foxglove.sdk.v1, current Foxglove only)",
    )
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (default: ^C)")
    p.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the router (default 5)")


FOXGLOVE = Command(
    help="serve the robot's keys to Foxglove over its WebSocket protocol (ws://127.0.0.1:8765)",
    run=_foxglove,
    add_arguments=_foxglove_args,
)
