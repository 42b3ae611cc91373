"""Zenoh faults on a real-time `tileloc sim`: every link stalled (router process stopped), the
router killed and started again."""

from __future__ import annotations

import os
import signal
import time

from tileloc.sim import eval as ev
from tileloc.sim.faults import harness as hn
from tileloc.sim.faults.score import NS, ScenarioResult, nonzero, progress, rejections, rounded
from tileloc.sim.faults.table import CustomScenario, register

FAMILY = "zenoh"


def run_link_loss(quick: bool) -> ScenarioResult:
    """SIGSTOP the process hosting the Zenoh router for a few seconds, then SIGCONT it.

    Every link between the nodes goes through that router, so this is a link loss for all of them;
    the nodes keep publishing, and what queued up arrives in a burst. The localizer must take it by
    stamp (no estimate older than a published one, stale inputs counted), and re-lock within
    RELOCK_S of the link's return.
    """
    name = "zenoh_link_loss"
    stall_s = 3.0
    stall_ns: list[int] = []

    def fault(run: hn.RealRun) -> None:
        time.sleep(5.0)
        run.w.sample_memory()
        progress(f"zenoh_link_loss: SIGSTOP the router process for {stall_s:g} s")
        os.kill(run.proc.pid, signal.SIGSTOP)
        time.sleep(stall_s)
        os.kill(run.proc.pid, signal.SIGCONT)
        stall_ns.append(time.time_ns())

    run = hn.real_run("link", 14.0 if quick else 18.0, fault)
    why = run.why
    if (failed := run.failed(name)) is not None:
        return failed
    loc = run.health("localizer")
    sc, recs, log = hn.real_score(run.rec, stall_ns, run.end_ns)
    stamps = [e.stamp_ns for e in log.estimates]
    backwards = sum(1 for a, b in zip(stamps, stamps[1:], strict=False) if b < a)
    if backwards:
        why.append(f"{backwards} estimates older than the one before")
    hn.relock_check(why, recs, "the link's return")
    counters = {k: v for k, v in loc.detail.items() if k.endswith(("_stale", "out_of_order", "_invalid"))}
    n_rej, by = rejections({"localizer": loc})
    dropped = dict(loc.dropped)
    why += sc.truth_failures()
    note = (
        hn.failed_prefix(why)
        + f"router process stopped {stall_s:g} s; estimates never went back in time ({len(stamps)} checked); "
        f"localizer input counters {counters or 'none'}, dropped by the mailbox {dropped or 'none'}; "
        f"recovery {rounded(recs[0]) if recs else None} s; excluded {sc.excluded}/{sc.frames}"
    )
    return ScenarioResult(
        name=name,
        survived=not why,
        **sc.result_fields(),
        recovery_time_s=rounded(recs[0] if recs else None),
        messages_rejected=n_rej,
        rejected_by=nonzero(by),
        peak_memory_mb=dict(run.w.peak_mb),
        failures=why,
        figures={
            "stall_s": stall_s,
            "estimates_checked": len(stamps),
            "estimates_backwards": backwards,
            "localizer_input_counters": counters,
            "localizer_dropped": dropped,
        },
        note=note,
    )


def run_router_restart(quick: bool) -> ScenarioResult:
    """SIGKILL the Zenoh router (on the robot its own service), start it again 1 s later.

    The nodes and the recorder are clients of a `tileloc router` process (`tileloc sim --no-router`).
    What is published while it is down is lost to plain subscriptions; the localizer's odometry
    subscription recovers it from the CAN driver's cache, so the gap is integrated from odometry
    (no a-priori span: the localizer's `gaps` counter must not move) and it re-locks within
    RELOCK_S of the link's return (the first estimate recorded again; the clients' reconnect time
    after the router listens is reported beside it).
    """
    name = "zenoh_router_restart"
    down_s = 1.0
    private = hn.private_sets()
    routers = [hn.start_router(private[0])]
    back_ns: list[int] = []
    gaps_before: list[int | None] = []

    def fault(run: hn.RealRun) -> None:
        time.sleep(5.0)
        run.w.sample_memory()
        gaps_before.append(run.w.estimates[-1][1].counters.get("gaps") if run.w.estimates else None)
        progress(f"zenoh_router_restart: SIGKILL the router, restart it after {down_s:g} s")
        routers[-1].kill()
        routers[-1].wait(10)
        time.sleep(down_s)
        routers.append(hn.start_router(run.sets))
        if not hn.router_listening(run.sets):
            run.why.append("the router did not come back")
        back_ns.append(time.time_ns())

    def cleanup() -> None:
        for r in routers:
            hn.stop_proc(r)

    run = hn.real_run(
        "router",
        14.0 if quick else 18.0,
        fault,
        private=private,
        extra_args=("--no-router",),
        cleanup=cleanup,
    )
    why = run.why
    if (failed := run.failed(name)) is not None:
        return failed
    before = gaps_before[0] if gaps_before else None
    after = run.w.estimates[-1][1].counters.get("gaps") if run.w.estimates else None
    log = ev.load_log(run.rec)
    # The clients (nodes, recorder) reconnect after the router's return: counted apart, as the
    # link's figure; the method's recovery counts from the first estimate recorded again.
    relinked_ns = [hn.first_estimate_after(log, t, 0) for t in back_ns]
    sc, recs, _ = hn.real_score(run.rec, relinked_ns, run.end_ns, log)
    reconnect_s = (relinked_ns[0] - back_ns[0]) / NS if back_ns else None
    hn.relock_check(why, recs, "the link's return")
    if before is None or after != before:
        why.append(f"the localizer predicted a-priori spans across the restart (gaps {before} -> {after})")
    n_rej, by = rejections({"localizer": run.health("localizer")})
    why += sc.truth_failures()
    note = (
        hn.failed_prefix(why)
        + f"router killed, back {down_s:g} s later; the localizer's a-priori spans (gaps) {before} before, "
        f"{after} after: the odometry of the outage came from the driver's cache; estimates recorded again "
        f"{rounded(reconnect_s)} s after the router listened (reconnects), tracking "
        f"{rounded(recs[0]) if recs else None} s after that; scored {sc.frames} estimates (those in the "
        f"recording's hole are not)"
    )
    return ScenarioResult(
        name=name,
        survived=not why,
        **sc.result_fields(),
        recovery_time_s=rounded(recs[0] if recs else None),
        messages_rejected=n_rej,
        rejected_by=nonzero(by),
        peak_memory_mb=dict(run.w.peak_mb),
        failures=why,
        figures={
            "router_down_s": down_s,
            "gaps_before": before,
            "gaps_after": after,
            "reconnect_s": rounded(reconnect_s),
        },
        note=note,
    )


register(CustomScenario(name="zenoh_link_loss", fn=run_link_loss, quick=True), FAMILY)
register(CustomScenario(name="zenoh_router_restart", fn=run_router_restart, quick=True), FAMILY)
