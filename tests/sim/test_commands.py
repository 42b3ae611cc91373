"""`tileloc sim --fast`'s process setup: OpenCV's workers told to poll, before cv2 loads, and only then."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tileloc.sim.commands import spin_opencv_workers

PROBE = """
import os, sys
from tileloc.sim.commands import spin_opencv_workers
print(spin_opencv_workers(), "cv2" in sys.modules, os.environ.get("OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER"))
"""


def _probe(env_value: str | None = None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER"}
    if env_value is not None:
        env["OPENCV_THREAD_POOL_ACTIVE_WAIT_WORKER"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.processes
def test_applied_before_cv2_loads_and_not_left_for_child_processes() -> None:
    assert _probe() == "True True None"


@pytest.mark.processes
def test_a_setting_of_the_user_is_kept() -> None:
    assert _probe("2000") == "True True 2000"


def test_too_late_once_cv2_is_loaded() -> None:
    import cv2  # noqa: F401

    assert spin_opencv_workers() is False
