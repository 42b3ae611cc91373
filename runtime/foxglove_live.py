"""`tileloc foxglove`: the robot's Zenoh traffic as a Foxglove WebSocket server (foxglove-sdk).

Foxglove (or Lichtblick) opens `ws://127.0.0.1:8765` ("Foxglove WebSocket" connection) and sees
the channels a recording has: every tileloc key by its path (`state/estimate`, ... JSON with the
flat schemas), `camera/image` as foxglove.RawImage (no encoding work: loopback has the bandwidth), and the derived `/tf`, `/estimate/pose`,
`/estimate/set`, `/scene/*` (foxglove_scene.py). Log times are the wall clock at receipt.

Zenoh callbacks only enqueue; one thread converts and logs (bounded queue: a slow viewer or a
burst drops and counts, never stalls Zenoh). The server binds loopback by default: on the robot,
reach it through an SSH tunnel, or bind another address on purpose with `--host`.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import threading
import time
from typing import Any

from tileloc.runtime.cli import Command
from tileloc.runtime.config import Config

DEFAULT_PORT = 8765


class FoxgloveBridge:
    """Zenoh samples in (`on_sample`), Foxglove channels out, on a foxglove-sdk Context."""

    def __init__(self, config: Config, image_format: str = "raw", queue_size: int = 256) -> None:
        import foxglove

        from tileloc.runtime.foxglove_scene import FloorSpec, FoxgloveScene

        self.config = config
        self.context = foxglove.Context()
        self.image_format = image_format
        self.scene = FoxgloveScene(FloorSpec.from_config(config), 0)
        self._channels: dict[str, Any] = {}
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

    def _channel(self, topic: str, build: Any) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = build()
        return ch

    def _protobuf_channel(self, topic: str, cls: type) -> Any:
        import foxglove

        def build() -> Any:
            s = cls.get_schema()  # type: ignore[attr-defined]
            schema = foxglove.Schema(name=s.name, encoding=s.encoding, data=bytes(s.data))
            return foxglove.Channel(topic, message_encoding="protobuf", schema=schema, context=self.context)

        return self._channel(topic, build)

    def _json_channel(self, path: str) -> Any:
        import foxglove

        from tileloc.runtime.foxglove_scene import flat_schema
        from tileloc.runtime.keys import message_type

        def build() -> Any:
            try:
                mt = message_type(path)
            except KeyError:
                return foxglove.Channel(path, message_encoding="json", context=self.context)
            schema = foxglove.Schema(
                name=f"tileloc.{mt.__name__}", encoding="jsonschema", data=json.dumps(flat_schema(mt)).encode()
            )
            return foxglove.Channel(path, message_encoding="json", schema=schema, context=self.context)

        return self._channel(path, build)

    def handle(self, full_key: str, payload: bytes, t_ns: int) -> None:
        """Log one Zenoh sample (and what derives from it) on the server's channels."""
        import foxglove.messages as fm

        from tileloc.runtime.foxglove_scene import TOPICS
        from tileloc.runtime.recording import image_message, key_path

        path = key_path(full_key)
        if path == "camera/image":
            cls = fm.RawImage if self.image_format == "raw" else fm.CompressedImage
            data = image_message(payload, self.image_format)  # type: ignore[arg-type]
            self._protobuf_channel(path, cls).log(data, log_time=t_ns)
            self.logged += 1
            return
        self._json_channel(path).log(payload, log_time=t_ns)
        self.logged += 1
        for topic, msg in self.scene.derive(path, payload, t_ns):
            self._protobuf_channel(topic, TOPICS[topic]).log(msg.encode(), log_time=t_ns)  # type: ignore[attr-defined]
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
    import foxglove

    from tileloc.runtime.config import config_from_args
    from tileloc.runtime.keys import key
    from tileloc.runtime.tools import _open_bus, _Stopper

    config = config_from_args(args)
    bus = _open_bus(config, args.wait, "foxglove")
    if bus is None:
        return 1
    bridge = FoxgloveBridge(config, image_format=args.image_format)
    try:
        server = foxglove.start_server(
            name=f"tileloc {config.robot.id}", host=args.host, port=args.port, context=bridge.context
        )
    except Exception as exc:  # port in use, bad address
        print(f"tileloc foxglove: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        bus.close()
        bridge.close()
        return 1
    bus.subscribe(key(config.robot.id, "**"), bridge.on_sample)
    stop = _Stopper(args.duration)
    print(
        f"tileloc foxglove: serving ws://{args.host}:{server.port} (Foxglove WebSocket), ^C to stop",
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
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (default: ^C)")
    p.add_argument("--wait", type=float, default=5.0, help="seconds to wait for the router (default 5)")


FOXGLOVE = Command(
    help="serve the robot's keys to Foxglove over its WebSocket protocol (ws://127.0.0.1:8765)",
    run=_foxglove,
    add_arguments=_foxglove_args,
)
