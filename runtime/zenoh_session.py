"""Zenoh sessions with a secure, quiet default: loopback only, no multicast scouting.

Nodes are clients of one router (started by the supervisor, or `tileloc router` on the robot) at
`tcp/127.0.0.1:7447`, so a stock Zenoh tool that connects there sees every key. Nothing listens
or connects elsewhere unless the config says so.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from tileloc.runtime.config import ConfigError, ZenohConfig
from tileloc.runtime.messages import IMAGE, JSON, encode

log = logging.getLogger("tileloc.zenoh")


def zenoh_config(cfg: ZenohConfig, mode: str | None = None) -> zenoh.Config:
    """A zenoh.Config from ours; `mode="router"` makes the one session the others connect to."""
    mode = mode or cfg.mode
    if cfg.config_file:
        path = Path(cfg.config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh.config_file: no such file {path}")
        zc = zenoh.Config.from_file(str(path))
    else:
        zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(mode))
    zc.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    # Gossip would advertise our locators to peers; with one router and clients it adds nothing.
    zc.insert_json5("scouting/gossip/enabled", "false")
    if mode == "router":
        zc.insert_json5("listen/endpoints", json.dumps(cfg.router_listen))
        zc.insert_json5("connect/endpoints", "[]")
    else:
        zc.insert_json5("connect/endpoints", json.dumps(cfg.connect))
        zc.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    return zc


def open_session(
    cfg: ZenohConfig,
    mode: str | None = None,
    wait_s: float = 0.0,
    on_wait: Callable[[str], None] | None = None,
) -> zenoh.Session:
    """Open a session; a client retries for up to `wait_s` while its router comes up."""
    zc = zenoh_config(cfg, mode)
    deadline = time.monotonic() + wait_s
    delay_s = 0.05
    while True:
        try:
            return zenoh.open(zc)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                where = ", ".join(cfg.router_listen if mode == "router" else cfg.connect)
                raise ConnectionError(
                    f"cannot open a Zenoh {mode or cfg.mode} session on {where}: {exc}. "
                    "Is a router running there (`tileloc up` or `tileloc router`)?"
                ) from None
            if on_wait:
                on_wait(str(exc))
            time.sleep(delay_s)
            delay_s = min(delay_s * 2, 1.0)
            zc = zenoh_config(cfg, mode)


class ZenohBus:
    """Publish/subscribe bytes on one session; publishers declared once per key."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._publishers: dict[str, Any] = {}
        self._subscribers: list[Any] = []

    def put(self, key: str, payload: bytes, encoding: str) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            enc = zenoh.Encoding.APPLICATION_JSON if encoding == JSON else zenoh.Encoding(encoding)
            pub = self._publishers[key] = self.session.declare_publisher(key, encoding=enc)
        pub.put(payload)

    def publish(self, key: str, msg: Any) -> None:
        payload, encoding = encode(msg)
        self.put(key, payload, encoding)

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> None:
        """`callback(key, payload)` runs on a Zenoh thread: bridge it, do no work there."""

        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        self._subscribers.append(self.session.declare_subscriber(key_expr, on_sample))

    def close(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass
        self._subscribers.clear()
        self._publishers.clear()
        self.session.close()


__all__ = ["IMAGE", "JSON", "ZenohBus", "open_session", "zenoh_config"]
