"""CAN faults, injected in the Saturn emulator: silence, error frames, bus-off, corrupt frames."""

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
):
    register(_fault, FAMILY)
