"""`tileloc up`: every node its own process, under one asyncio supervisor.

The supervisor holds the Zenoh router session the nodes connect to, restarts a node that dies
with exponential backoff (reset once it has run for `stable_s`), publishes `health/supervisor`,
and on SIGINT/SIGTERM stops every node (SIGTERM, then SIGKILL after a grace period).
"""

from __future__ import annotations

import asyncio
import logging
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from tileloc.runtime.config import Config, dump_yaml
from tileloc.runtime.keys import key
from tileloc.runtime.messages import Health
from tileloc.runtime.zenoh_session import ZenohBus, open_session

log = logging.getLogger("tileloc.supervisor")


@dataclass
class Child:
    spec: str
    name: str
    proc: asyncio.subprocess.Process | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = 0.1
    exits: list[int] = field(default_factory=list)


class Supervisor:
    def __init__(
        self,
        config: Config,
        nodes: list[str],
        *,
        router: bool = True,
        stable_s: float = 10.0,
        max_backoff_s: float = 5.0,
        grace_s: float = 3.0,
        verbose: int = 0,
    ) -> None:
        self.config = config
        self.children = [Child(spec, spec.rpartition(":")[2].lower() or spec) for spec in nodes]
        self.router = router
        self.stable_s = stable_s
        self.max_backoff_s = max_backoff_s
        self.grace_s = grace_s
        self.verbose = verbose
        self._stopping = asyncio.Event()
        self._config_dir = tempfile.TemporaryDirectory(prefix="tileloc-up-")
        self.config_path = Path(self._config_dir.name) / "config.yaml"
        self.config_path.write_text(dump_yaml(config))

    def request_stop(self) -> None:
        self._stopping.set()

    def _argv(self, child: Child) -> list[str]:
        verbosity = ["-" + "v" * self.verbose] if self.verbose else []
        return [
            sys.executable,
            "-m",
            "tileloc.runtime.cli",
            *verbosity,
            "run",
            child.spec,
            "--config",
            str(self.config_path),
        ]

    async def _spawn(self, child: Child) -> None:
        child.proc = await asyncio.create_subprocess_exec(*self._argv(child))
        child.started_at = time.monotonic()
        log.info("started %s (pid %d)", child.spec, child.proc.pid)

    async def _watch(self, child: Child) -> None:
        await self._spawn(child)
        while True:
            assert child.proc is not None
            rc = await child.proc.wait()
            if self._stopping.is_set():
                return
            child.exits.append(rc)
            ran_s = time.monotonic() - child.started_at
            if ran_s >= self.stable_s:
                child.backoff_s = 0.1
            log.warning(
                "%s exited with %s after %.1f s; restarting in %.1f s", child.spec, rc, ran_s, child.backoff_s
            )
            try:
                await asyncio.wait_for(self._stopping.wait(), timeout=child.backoff_s)
                return
            except TimeoutError:
                pass
            child.backoff_s = min(child.backoff_s * 2, self.max_backoff_s)
            child.restarts += 1
            await self._spawn(child)

    async def _health(self, bus: ZenohBus) -> None:
        seq = 0
        t0 = time.time_ns()
        while True:
            now = time.time_ns()
            bus.publish(
                key(self.config.robot.id, "health/supervisor"),
                Health(
                    stamp_ns=now,
                    seq=seq,
                    node="supervisor",
                    uptime_s=(now - t0) / 1e9,
                    detail={f"restarts.{c.name}": c.restarts for c in self.children}
                    | {f"pid.{c.name}": (c.proc.pid if c.proc else 0) for c in self.children},
                ),
            )
            seq += 1
            await asyncio.sleep(1.0)

    async def _terminate(self) -> None:
        live = [c.proc for c in self.children if c.proc and c.proc.returncode is None]
        for proc in live:
            proc.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(asyncio.gather(*(p.wait() for p in live)), timeout=self.grace_s)
        except TimeoutError:
            for proc in live:
                if proc.returncode is None:
                    log.warning("pid %d ignored SIGTERM for %.1f s: killing it", proc.pid, self.grace_s)
                    proc.kill()
            await asyncio.gather(*(p.wait() for p in live))

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop)
        bus = None
        if self.router:
            session = await asyncio.to_thread(open_session, self.config.zenoh, "router")
            bus = ZenohBus(session)
            log.info("Zenoh router listening on %s", ", ".join(self.config.zenoh.router_listen))
        tasks = [asyncio.create_task(self._watch(c)) for c in self.children]
        if bus is not None:
            tasks.append(asyncio.create_task(self._health(bus)))
        try:
            await self._stopping.wait()
        finally:
            log.info("stopping %d nodes", len(self.children))
            await self._terminate()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if bus is not None:
                bus.close()
            self._config_dir.cleanup()
        return 0
