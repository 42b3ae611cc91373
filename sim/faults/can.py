"""CAN faults, injected in the Saturn emulator: silence, error frames, bus-off, corrupt frames, and
the CANopen device faults: an overheating controller (EMCY), a lost heartbeat, controllers that
boot pre-operational."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from tileloc.sim.faults.rig import FRAMES_KEEP_THE_TILE, FastFault, Rig, Shows, counter_shows
from tileloc.sim.faults.score import NS, Score
from tileloc.sim.faults.table import register

FAMILY = "can"


def can_fault(**faults: Any) -> Callable[[Rig], None]:
    """Set emulator faults over the window; sample motors and the driver's health meanwhile."""

    def install(rig: Rig) -> None:
        ls = rig.ls
        emu = rig.emulator()

        def begin() -> None:
            for k, v in faults.items():
                setattr(emu.faults, k, v)

        def end() -> None:
            emu.faults.set("clear", "")

        ls.at(rig.t0_ns, begin)
        ls.at(rig.t1_ns, end)
        if "silent" in faults and {"front", "back"} <= set(faults["silent"]):
            # Nothing reaches the controllers: their own watchdog (the device-side deadman) must stop
            # the motors within roboteq.watchdog_s (+ one poll).
            wd_ns = int((emu.profile.roboteq.watchdog_s + 0.05) * NS)
            moving: list[int] = []

            def sample() -> None:
                if rig.t0_ns + wd_ns <= ls.now_ns < rig.t1_ns and any(emu.motor_commands().values()):
                    moving.append(ls.now_ns)

            ls.every(NS // 20, sample)

            def verdict() -> None:
                rig.figures["motor_samples_after_watchdog"] = len(moving)
                rig.checks.append(
                    (not moving, f"motors still driven {len(moving)} samples after the watchdog")
                )

            ls.at(rig.t1_ns, verdict)

    return install


def can_shows(*statuses: str) -> Shows:
    """The driver's health shows one of `statuses` during the fault, and `ok` again after it."""

    def shows(rig: Rig, _sc: Score) -> tuple[bool, str]:
        seen = {h.status for h in rig.health_in("can", rig.t0_ns, rig.t1_ns + NS)}
        after = [
            h.status for h in rig.health.get("can", []) if h.stamp_ns >= rig.t1_ns + NS
        ]  # past the 1 s error hold
        recovered = bool(after) and after[-1] == "ok"
        rig.figures["can_statuses_in_fault"] = sorted(seen)
        rig.figures["can_status_after"] = after[-1] if after else None
        return bool(seen & set(statuses)) and recovered, f"can statuses {sorted(seen)}, after: {after[-1:]}"

    return shows


def _first(times: list[int]) -> int | None:
    return times[0] if times else None


def stop_timer(rig: Rig, which: Callable[[Any], list[int]], limit_s: float) -> None:
    """Time from the fault's start until every command `which(emu)` lists is 0, sampled each 1 ms;
    then no sample may drive again before the fault ends (both sides held, never one)."""
    ls, emu = rig.ls, rig.emulator()
    stopped: list[int] = []
    driven_after: list[int] = []

    def sample() -> None:
        if not rig.t0_ns <= ls.now_ns < rig.t1_ns:
            return
        if not any(which(emu)):
            stopped.append(ls.now_ns)
        elif stopped:
            driven_after.append(ls.now_ns)

    ls.every(NS // 1000, sample)

    def verdict() -> None:
        t = _first(stopped)
        took = None if t is None else round((t - rig.t0_ns) / NS, 3)
        rig.figures["time_to_stop_s"] = took
        rig.figures["driven_samples_after_stop"] = len(driven_after)
        rig.checks.append((took is not None and took <= limit_s, f"time to stop {took} s > {limit_s} s"))
        rig.checks.append((not driven_after, f"motors driven again {len(driven_after)} ms during the fault"))

    ls.at(rig.t1_ns, verdict)


def _heartbeat_limit_s(emu: Any) -> float:
    """The consumer's timeout plus one heartbeat period (the last one may have just come) and 20 ms."""
    r = emu.profile.roboteq
    return (r.heartbeat_misses + 1) * r.heartbeat_ms / 1000 + 0.02


def _heartbeat_lost(rig: Rig) -> None:
    can_fault(silent={"front"})(rig)
    emu = rig.emulator()
    # The back controller still hears the driver: it must be held at 0 (the front one stops on its
    # own watchdog, roboteq.watchdog_s, as nothing reaches it).
    stop_timer(
        rig, lambda e: [v for (c, _), v in e.motor_commands().items() if c == "back"], _heartbeat_limit_s(emu)
    )


def _overtemp(rig: Rig) -> None:
    can_fault(overtemp={"front"})(rig)
    emu = rig.emulator()
    r = emu.profile.roboteq
    # EMCY at once, the flag by the next telemetry read: within a telemetry period and a tick.
    stop_timer(rig, lambda e: list(e.motor_commands().values()), r.telemetry_period_s + 0.02)

    def cooled() -> None:  # the fault's end: the controller has cooled down
        for k in emu.controllers.values():
            k.temperature_c = 40.0

    rig.ls.at(rig.t1_ns, cooled)

    def emcys() -> None:
        seen = [h.detail.get("emcys:front", 0) for h in rig.health.get("can", [])]
        rig.figures["emcy_frames"] = max(seen, default=0)
        rig.checks.append((bool(seen) and max(seen) > 0, "no EMCY decoded"))

    rig.ls.at(rig.end_ns - NS // 100, emcys)


def _preoperational_start(rig: Rig) -> None:
    """Both controllers boot pre-operational, at power-on and again (a reset) at the fault's start."""
    emu = rig.emulator()
    emu.roboteq.boots_operational = False
    r = emu.profile.roboteq
    limit_s = 2 * r.heartbeat_ms / 1000 + 0.05  # the boot-up or, at worst, the next heartbeat

    def reboot() -> None:
        emu.faults.reboot = {"front", "back"}

    rig.ls.at(rig.t0_ns, reboot)
    start: dict[str, float | None] = {}

    def at_power_on() -> None:
        r = emu.roboteq
        start.update(
            {
                n: None if r.first_tpdo_ns.get(n) is None else (r.first_tpdo_ns[n] - r.boot_ns[n]) / NS
                for n in r.boot_ns
            }
        )

    rig.ls.at(rig.t0_ns - NS // 100, at_power_on)

    def verdict() -> None:
        r = emu.roboteq
        after = [
            None if r.first_tpdo_ns.get(n) is None else (r.first_tpdo_ns[n] - r.boot_ns[n]) / NS
            for n in r.boot_ns
        ]
        worst_start = None if None in start.values() else max(start.values(), default=None)
        worst_after = None if None in after else max(after, default=None)
        rig.figures["time_to_tpdo_feedback_s"] = None if worst_start is None else round(worst_start, 3)
        rig.figures["time_to_tpdo_after_reset_s"] = None if worst_after is None else round(worst_after, 3)
        for what, t in (("power-on", worst_start), ("reset", worst_after)):
            rig.checks.append(
                (t is not None and t <= limit_s, f"TPDO feedback {t} s after {what} > {limit_s:.2f} s")
            )
        nmt = {h.detail.get("nmt:front") for h in rig.health.get("can", [])[-1:]}
        rig.checks.append((nmt == {"operational"}, f"nmt:front {nmt} at the end"))

    rig.ls.at(rig.t1_ns, verdict)


_SILENT = {"front", "back", "compass"}

for _fault in (
    FastFault(
        name="can_silence",
        install=can_fault(silent=set(_SILENT)),
        fault_s=2.0,
        assumptions_hold=True,
        quick=True,
        about="no CAN device answers or sends (motor controllers and SBG); motors stopped by the "
        "controllers' watchdog; " + FRAMES_KEEP_THE_TILE,
        must_enclose=True,
        shows=can_shows("degraded", "bus-down"),
        after_s=4.0,
    ),
    FastFault(
        name="can_error_frames",
        install=can_fault(error_frame_hz=200.0),
        fault_s=2.0,
        assumptions_hold=True,
        about="200 error frames/s on the bus (data still flows)",
        shows=can_shows("bus-error"),
    ),
    FastFault(
        name="can_bus_off",
        install=can_fault(error_frame_hz=50.0, error_class=0x40, silent=set(_SILENT)),
        fault_s=2.0,
        assumptions_hold=True,
        about="bus-off: bus-off error frames and nothing else gets through; motors stopped by the "
        "controllers' watchdog; " + FRAMES_KEEP_THE_TILE,
        must_enclose=True,
        shows=can_shows("bus-off"),
    ),
    FastFault(
        name="can_corrupt_frames",
        install=can_fault(corrupt_fraction=0.3),
        fault_s=2.0,
        assumptions_hold=True,
        about="30% of device frames truncated or with out-of-range values",
        shows=counter_shows("can", ("bad_frame:", "bad_value:")),
    ),
    FastFault(
        name="can_emcy_overtemp",
        install=_overtemp,
        fault_s=2.0,
        assumptions_hold=True,
        about="the front controller overheats (95 degC: overheat flag, EMCY 0x4210): both sides stopped "
        "until it has cooled",
        shows=can_shows("fault"),
    ),
    FastFault(
        name="can_heartbeat_lost",
        install=_heartbeat_lost,
        fault_s=2.0,
        assumptions_hold=True,
        about="the front controller goes silent (no heartbeat, no answers): the back one is held at 0, "
        "never driven alone",
        shows=can_shows("degraded"),
    ),
    FastFault(
        name="can_preoperational_start",
        install=_preoperational_start,
        fault_s=1.0,
        assumptions_hold=True,
        about="the controllers boot pre-operational (no PDOs until an NMT Start), at power-on and after "
        "a reset of both during the run",
    ),
):
    register(_fault, FAMILY)
