"""The suite: run the scenarios of the table (table.py) by name, each result tagged with its family."""

from __future__ import annotations

import dataclasses
import tempfile
from typing import Any

from tileloc.sim.faults import harness
from tileloc.sim.faults.score import ScenarioResult, progress
from tileloc.sim.faults.table import load, quick_names, scenario_names


def run_suite(only: list[str] | None = None, quick: bool = False) -> dict[str, Any]:
    """Run `only` (or the quick set, or everything); the report `tileloc faults --json` prints."""
    table = load()
    names = only or (quick_names() if quick else scenario_names())
    unknown = sorted(set(names) - set(table))
    if unknown:
        raise ValueError(f"unknown scenarios {unknown}; known: {', '.join(table)}")
    with tempfile.TemporaryDirectory(prefix="tileloc-faults-") as root:
        harness.TMP_ROOT = root
        try:
            results = [run_one(name, quick) for name in names]
        finally:
            harness.TMP_ROOT = None
    return {"scenarios": [r.as_dict() for r in results], "all_survived": all(r.survived for r in results)}


def run_one(name: str, quick: bool) -> ScenarioResult:
    entry = load()[name]
    progress(f"{name} ...")
    try:
        r = entry.scenario.run(quick)
    except Exception as exc:  # a broken scenario is a result, not the end of the suite
        r = ScenarioResult.broken(name, [f"scenario raised {exc!r}"])
    progress(f"{name}: {'survived' if r.survived else 'NOT SURVIVED'}")
    return dataclasses.replace(r, family=entry.family)
