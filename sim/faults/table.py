"""The one table of fault scenarios: name -> entry, filled by the family modules as they import.

As python-can keeps its interfaces (a table of the built-in ones, plus the `can.interface` entry
point group for others), the suite knows no scenario by name: each family module (camera.py,
clock.py, ...) calls `register(...)` for its scenarios, `FAMILIES` lists the built-in modules, and
a package outside this one adds a family through the `tileloc.faults` entry point group (a module
that registers when imported). Adding a scenario to a family edits that family's module only.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Protocol

from tileloc.sim.faults.score import ScenarioResult

# Built-in families, in the order the suite runs them.
FAMILIES = ("camera", "odometry", "clock", "can", "fuzz", "zenoh", "processes", "world")
ENTRY_POINT_GROUP = "tileloc.faults"


class Scenario(Protocol):
    """What the suite needs of a scenario: a name, whether `--quick` runs it, and how to run it."""

    name: str
    quick: bool

    def run(self, quick: bool) -> ScenarioResult: ...


@dataclass(frozen=True, kw_only=True)
class Entry:
    scenario: Any  # a Scenario
    family: str


SCENARIOS: dict[str, Entry] = {}


def register(scenario: Any, family: str) -> Any:
    """Add `scenario` (a Scenario) to the table under its name; returns it, for use at module level."""
    if scenario.name in SCENARIOS:
        raise ValueError(f"fault scenario {scenario.name!r} registered twice")
    SCENARIOS[scenario.name] = Entry(scenario=scenario, family=family)
    return scenario


@dataclass(frozen=True, kw_only=True)
class CustomScenario:
    """A scenario that runs itself (its own processes, or its own rig): `fn(quick)` returns the result."""

    name: str
    fn: Callable[[bool], ScenarioResult]
    quick: bool = False

    def run(self, quick: bool) -> ScenarioResult:
        return self.fn(quick)


_loaded = False


def load() -> dict[str, Entry]:
    """Import every family (built-in, then entry points) once; the filled table."""
    global _loaded
    if not _loaded:
        _loaded = True
        for fam in FAMILIES:
            importlib.import_module(f"tileloc.sim.faults.{fam}")
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            ep.load()
    return SCENARIOS


def scenario_names() -> list[str]:
    return list(load())


def quick_names() -> list[str]:
    return [name for name, e in load().items() if e.scenario.quick]
