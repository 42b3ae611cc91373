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


def test_realtime_priority_reaches_every_thread_or_says_why_not() -> None:
    # In a child process: the test process itself must stay on the normal scheduler.
    import subprocess
    import sys

    code = (
        "import os, threading, time\n"
        "from tileloc.runtime.realtime import realtime_priority\n"
        "t = threading.Thread(target=time.sleep, args=(2,), daemon=True); t.start()\n"
        "print(realtime_priority(7))\n"
        "print(sorted({(os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority)\n"
        "              for tid in os.listdir('/proc/self/task')}))\n"
        "print(realtime_priority(0))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    said, threads, off = out.stdout.splitlines()
    assert off == "normal"
    import os

    if said == "fifo:7":
        assert threads == f"[({os.SCHED_FIFO}, 7)]"  # both threads, not just the caller
    else:  # without CAP_SYS_NICE: refused, named, and nothing changed
        assert said.startswith("normal (fifo:7 refused:") and threads == f"[({os.SCHED_OTHER}, 0)]"
