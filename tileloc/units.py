"""Angles and time units, in one place, so every module wraps and converts the same way.

Time is carried as integer nanoseconds (`*_ns`), the unit Zenoh timestamps, MCAP log times and
`time.monotonic_ns()` share; seconds (`*_s`) are floats for arithmetic. Angles are radians,
counter-clockwise; a wrapped angle lies in [−π, π), so a heading error is always the short way round.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    import numpy as np

NS = 1_000_000_000  # nanoseconds per second
TWO_PI = 2.0 * math.pi
HALF_PI = math.pi / 2.0

A = TypeVar("A", float, "np.ndarray")


def wrap_pi(angle_rad: A) -> A:
    """Angle in [−π, π); element-wise for an array (the same floating-point steps either way)."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def wrap_pi_trig(angle_rad: float) -> float:
    """Angle in [−π, π] as atan2(sin, cos): the CAN driver's compass heading, kept in this form so
    that runs and recordings reproduce bit for bit (it differs from `wrap_pi` in the last bits, and
    at π, which it keeps)."""
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


def s_to_ns(seconds: float) -> int:
    """Seconds to the nearest integer nanosecond."""
    return int(round(seconds * NS))


def ns_to_s(nanoseconds: int | float) -> float:
    """Nanoseconds to seconds."""
    return nanoseconds / NS


def period_ns(rate_hz: float) -> int:
    """The period of a rate, to the nearest nanosecond."""
    return int(round(NS / rate_hz))


__all__ = ["HALF_PI", "NS", "TWO_PI", "ns_to_s", "period_ns", "s_to_ns", "wrap_pi", "wrap_pi_trig"]
