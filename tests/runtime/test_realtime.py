"""The real-time runtime's process set-up (runtime/realtime.py)."""

from __future__ import annotations


def test_node_processes_run_opencv_on_one_thread() -> None:
    import cv2

    from tileloc.runtime.realtime import one_opencv_thread

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(2)
        one_opencv_thread()
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(before)
