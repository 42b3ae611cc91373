"""`tileloc faults`: the fault-injection suite, with figures per scenario.

Why a suite and not a handful of unit tests: a fault is survived or not by the whole node set
(sim world, CAN driver + emulator, localizer, controller) working together, so every scenario runs
the real nodes. Fast-mode scenarios run them in lockstep (`tileloc.sim.run.build_lockstep`) and put
the fault between publishers and subscribers with `Lockstep.intercept` (or into the Saturn CAN
emulator's `faults`); real-process scenarios run `tileloc sim` / `tileloc run localizer` as
processes under the supervisor and do to them what happens on a robot (SIGKILL, SIGSTOP, floods).

Figures (per scenario; `None` where a figure has no data):
- `enclosure_rate`: fraction of the run's estimates (fault included) whose union of boxes holds the
  true pose (`tileloc.sim.eval.encloses`, truth from `eval.TruthTrack`) at the estimate's `stamp_ns`,
  the time its set holds, as `eval.metrics` scores it (`figures.eval_enclosure_rate`, a cross-check);
- `max_time_lost_s`: the longest stretch (log time) without a `tracking` estimate after the first
  one: silence, `ambiguous` and `lost` all count as lost;
- `recovery_time_s`: fault end → first `tracking` estimate whose best box (most supported, larger
  of its x/y sides) is at most 2x the median of the pre-fault tracking estimates, and after which
  every estimate of the next second is `tracking` too;
- `messages_rejected`: every payload or input refused and counted: decode/handler rejections of all
  nodes plus the nodes' own stamp/plausibility counters (image_out_of_order, *_stale, bad_frame:*...);
- `peak_memory_mb`: VmHWM of /proc/<pid>/status: the suite's own process in fast mode (reset before
  each scenario through /proc/self/clear_refs), per node for real processes.

Scenarios whose fault only breaks tracking (odometry lost: the tile index is not observable)
still require enclosure_rate = 1.0 (`must_enclose`).

"survived" for a scenario whose fault leaves the method's assumptions intact: no node died, no
handler raised, enclosure_rate = 1.0, recovered within the scenario's limit, and the fault showed in
a status or counter. For a scenario that breaks an assumption (`assumptions_hold: false`): no crash,
the fault shows in a status or counter, no estimate says `tracking` while it excludes the truth
(never silently wrong), and recovery as far as the method allows (the note says how far).

The package: `score.py` (results, figures), `rig.py` (the lockstep rig of fast scenarios),
`harness.py` (real processes), `fuzz.py`, one module per fault family (camera, odometry, clock,
can, zenoh, processes) registering its scenarios in the one table of `table.py`, `suite.py` (runs
them) and `cli.py` (`tileloc faults`). docs/faults.md says how to add a scenario.
"""

from tileloc.sim.faults.cli import FAULTS, format_table
from tileloc.sim.faults.rig import FastFault, Rig, run_fast_fault
from tileloc.sim.faults.score import NS, ScenarioResult, Score, score, vm_hwm_mb
from tileloc.sim.faults.suite import run_one, run_suite
from tileloc.sim.faults.table import SCENARIOS, CustomScenario, quick_names, register, scenario_names

__all__ = [
    "FAULTS",
    "NS",
    "SCENARIOS",
    "CustomScenario",
    "FastFault",
    "Rig",
    "ScenarioResult",
    "Score",
    "format_table",
    "quick_names",
    "register",
    "run_fast_fault",
    "run_one",
    "run_suite",
    "scenario_names",
    "score",
    "vm_hwm_mb",
]
