"""Odometry over Zenoh survives a link loss and a subscriber restart (keys.RECOVERY).

A real `tileloc router` process (on the robot, its own systemd service) is killed and restarted
while a publisher keeps publishing odometry at 100 Hz: what was published without a router is lost
on a plain subscription, and a recovering one must still get every sample, in order. (A router
only stopped, SIGSTOP, loses nothing of a stream this small: the sockets buffer it; the fault
suite's `zenoh_link_loss` covers that case end to end.)
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

from tileloc.runtime.config import load_config
from tileloc.runtime.keys import RECOVERY, key
from tileloc.runtime.messages import Odometry, decode
from tileloc.runtime.zenoh_session import ZenohBus, open_session


def _odometry(seq: int) -> Odometry:
    return Odometry(
        stamp_ns=time.time_ns(), seq=seq, v_left_m_s=0.1, v_right_m_s=0.1, speed_m_s=0.1, turn_rate_rad_s=0.0
    )


def _router(sets: list[str]) -> subprocess.Popen[bytes]:
    args = [a for s in sets for a in ("--set", s)]
    return subprocess.Popen(
        [sys.executable, "-m", "tileloc.runtime.cli", "router", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


class Received:
    def __init__(self) -> None:
        self.seqs: list[int] = []
        self.lock = threading.Lock()

    def __call__(self, _key: str, payload: bytes) -> None:
        with self.lock:
            self.seqs.append(decode(payload, Odometry).seq)

    def snapshot(self) -> list[int]:
        with self.lock:
            return list(self.seqs)


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def test_recovering_subscriber_gets_every_odometry_sample_across_a_router_restart(zenoh_overrides) -> None:
    config = load_config(overrides=zenoh_overrides)
    odo_key = key(config.robot.id, "sensors/odometry")
    router = _router(zenoh_overrides)
    pub_bus = sub_bus = None
    stop = threading.Event()
    try:
        pub_bus = ZenohBus(open_session(config.zenoh, "client", 30.0))
        sub_bus = ZenohBus(open_session(config.zenoh, "client", 30.0))
        recovering, plain = Received(), Received()
        sub_bus.subscribe(odo_key, recovering, recover=True)
        sub_bus.subscribe(odo_key, plain)
        sent: list[int] = []

        def publish() -> None:
            seq = 0
            while not stop.is_set():
                pub_bus.publish(odo_key, _odometry(seq))
                sent.append(seq)
                seq += 1
                time.sleep(0.01)

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        _wait(lambda: len(recovering.snapshot()) >= 50, 20, "samples before the restart")
        router.kill()
        router.wait(10)
        time.sleep(1.0)
        router = _router(zenoh_overrides)
        time.sleep(3.0)
        stop.set()
        thread.join(5)
        last = sent[-1]
        _wait(lambda: (recovering.snapshot() or [-1])[-1] >= last, 20, "the recovered tail")
        got = recovering.snapshot()
        first = got[0]
        assert got == list(range(first, last + 1)), "recovered samples missing or out of order"
        # The restart did lose samples on a plain subscription: the recovery is what closed the gap.
        lost_plain = (last - plain.snapshot()[0] + 1) - len(set(plain.snapshot()))
        print(
            f"router killed and restarted after 1 s: recovering subscriber "
            f"{len(got)} samples, gap-free; plain one lost {lost_plain}"
        )
        assert lost_plain > 0
    finally:
        stop.set()
        for bus in (pub_bus, sub_bus):
            if bus is not None:
                bus.close()
        router.terminate()
        router.wait(10)


def test_a_late_recovering_subscriber_gets_the_publishers_recent_history(zenoh_overrides) -> None:
    config = load_config(overrides=zenoh_overrides)
    odo_key = key(config.robot.id, "sensors/odometry")
    router = _router(zenoh_overrides)
    pub_bus = sub_bus = None
    try:
        pub_bus = ZenohBus(open_session(config.zenoh, "client", 30.0))
        n = RECOVERY["sensors/odometry"].history_samples + 100
        for seq in range(n):
            pub_bus.publish(odo_key, _odometry(seq))
        time.sleep(0.3)
        sub_bus = ZenohBus(open_session(config.zenoh, "client", 30.0))
        late = Received()
        sub_bus.subscribe(odo_key, late, recover=True)
        want = list(range(n - RECOVERY["sensors/odometry"].history_samples, n))
        _wait(lambda: len(late.snapshot()) >= len(want), 20, "history")
        assert late.snapshot() == want
    finally:
        for bus in (pub_bus, sub_bus):
            if bus is not None:
                bus.close()
        router.terminate()
        router.wait(10)
