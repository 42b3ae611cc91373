"""`tileloc faults --quick`: every fault class survived, with the figures the issue asks for."""

from __future__ import annotations

import math

import pytest

from tileloc.runtime.messages import Estimate, Hypothesis, Truth
from tileloc.sim import eval as ev
from tileloc.sim.faults import NS, QUICK, run_suite, score


def _est(t_ns: int, status: str, half_m: float, x_m: float = 0.0) -> Estimate:
    box = ((x_m - half_m, x_m + half_m), (-half_m, half_m), (-0.1, 0.1))
    return Estimate(
        stamp_ns=t_ns, status=status, hypotheses=[Hypothesis(box=box, support=1)], hull=box,
        x_m=x_m, y_m=0.0, heading_rad=0.0,
    )  # fmt: skip


def test_score_recovery_lost_time_and_silent_errors() -> None:
    log = ev.Log(truth=[Truth(stamp_ns=k * NS // 10, x_m=0.0, y_m=0.0, heading_rad=0.0) for k in range(101)])
    for k in range(1, 101):
        t = k * NS // 10
        if 40 <= k < 60:  # the fault: wide and ambiguous
            e = _est(t, "ambiguous", 0.05)
        elif 60 <= k < 63:  # back to tracking, but not yet narrow
            e = _est(t, "tracking", 0.01)
        elif k == 80:  # a tracking estimate that misses the truth
            e = _est(t, "tracking", 0.001, x_m=0.5)
        else:
            e = _est(t, "tracking", 0.002)
        log.estimates.append(e)
        log.estimate_log_ns.append(t)
    sc = score(log, 4 * NS, 6 * NS, 10 * NS)
    assert sc.pre_median_width_mm == pytest.approx(4.0)
    assert sc.recovery_time_s == pytest.approx(0.3)  # first narrow tracking estimate after 6 s
    assert sc.max_time_lost_s == pytest.approx(2.1)  # 3.9 s → 6.0 s without a tracking estimate
    assert sc.silently_wrong == 1 and sc.excluded == 1
    assert sc.enclosure_rate == pytest.approx(99 / 100)
    assert sc.statuses_in_fault == {"ambiguous", "tracking"}


@pytest.fixture(scope="module")
def report() -> dict:
    return run_suite(quick=True)


def test_quick_suite_runs_every_class(report: dict) -> None:
    names = [s["name"] for s in report["scenarios"]]
    assert names == list(QUICK)
    keys = {"name", "survived", "enclosure_rate", "max_time_lost_s", "recovery_time_s", "messages_rejected",
            "peak_memory_mb", "assumptions_hold", "note"}  # fmt: skip
    assert all(set(s) == keys for s in report["scenarios"])


def test_every_quick_scenario_survived(report: dict) -> None:
    failed = {s["name"]: s["note"] for s in report["scenarios"] if not s["survived"]}
    assert not failed
    assert report["all_survived"]


def test_enclosure_and_recovery_where_the_assumptions_hold(report: dict) -> None:
    for s in report["scenarios"]:
        if s["assumptions_hold"]:
            assert s["enclosure_rate"] == 1.0, s
            if s["recovery_time_s"] is not None:
                assert s["recovery_time_s"] <= 1.0, s
    by = {s["name"]: s for s in report["scenarios"]}
    for name in (
        "camera_blackout_1s",
        "frozen_frame",
        "garbage_frames",
        "wheel_slip_burst",
        "clock_step_back",
        "zenoh_link_loss",
        "zenoh_router_restart",  # the odometry of the outage comes from the driver's cache
    ):
        assert by[name]["recovery_time_s"] is not None and by[name]["recovery_time_s"] <= 1.0, by[name]
    # Faults that lose odometry: the frames alone keep the tile, so they must re-lock too.
    for name in ("odometry_dropout", "can_silence"):
        assert by[name]["assumptions_hold"] and by[name]["enclosure_rate"] == 1.0
        assert by[name]["recovery_time_s"] is not None and by[name]["recovery_time_s"] <= 1.0, by[name]


def test_rejections_are_counted(report: dict) -> None:
    by = {s["name"]: s for s in report["scenarios"]}
    assert "image_frozen" in by["frozen_frame"]["note"]
    assert by["garbage_frames"]["messages_rejected"] > 0
    assert by["fuzz_every_key"]["messages_rejected"] >= 1000
    assert "NOT counted" not in by["fuzz_every_key"]["note"]


def test_a_crashed_localizer_is_restarted_and_resumes() -> None:
    # Not in the quick set (sim/faults.py QUICK: its re-lock depends on zenoh-ext delivering the
    # driver's history first); restart, resume, enclosure and bounded memory always hold.
    from tileloc.sim.faults import run_suite

    (crash,) = run_suite(["process_crashes"], quick=True)["scenarios"]
    assert "resumed 1x" in crash["note"] or "resumed 2x" in crash["note"]
    assert crash["enclosure_rate"] == 1.0
    mem = crash["peak_memory_mb"]
    assert isinstance(mem, dict) and {"localizer", "can"} <= set(mem)
    assert all(0 < v < 2048 and math.isfinite(v) for v in mem.values())
