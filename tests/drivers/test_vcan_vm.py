"""The CAN driver and the Saturn emulator as separate processes on a real vcan0, in a virtme-ng VM.

The host kernel has no CAN, so the test boots Debian's kernel under qemu (software emulation: KVM
crashes the guest here) with the host's filesystem, creates vcan0 there and runs
`vcan_vm_scenario.py`, which drives the router, `tileloc run can` and the emulator over Zenoh and
socketcan. Install what it needs with `.ci/vcan-deps.sh`; select it with `pytest -m vcan`.
"""

from __future__ import annotations

import glob
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).parent
ROOT = HERE.parent.parent

pytestmark = [pytest.mark.vcan, pytest.mark.processes]  # a virtme-ng VM


def _missing() -> str | None:
    for tool in ("vng", "qemu-system-x86_64"):
        if shutil.which(tool) is None:
            return f"{tool} not found: run .ci/vcan-deps.sh (virtme-ng, qemu-system-x86) for the vcan VM test"
    if not glob.glob("/boot/vmlinuz-*"):
        return "no /boot/vmlinuz-*: install linux-image-amd64 (.ci/vcan-deps.sh) for the vcan VM test"
    if shutil.which("busybox") is None:
        return "busybox not found: install busybox-static (.ci/vcan-deps.sh) for the vcan VM test"
    return None


@pytest.fixture(scope="module")
def vm_result(tmp_path_factory: pytest.TempPathFactory) -> dict:
    why = _missing()
    if why:
        pytest.skip(why)
    kernel = sorted(glob.glob("/boot/vmlinuz-*"))[-1]
    script = (
        "modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 && "
        f"cd {ROOT} && {sys.executable} {HERE / 'vcan_vm_scenario.py'}"
    )
    cmd = ["vng", "--run", kernel, "--disable-kvm", "--user", "root", "--memory", "2G", "--exec", script]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1500, cwd=ROOT)
    took = time.monotonic() - t0
    out = proc.stdout + proc.stderr
    lines = [ln for ln in out.splitlines() if ln.startswith("VCAN-RESULT ")]
    log = tmp_path_factory.mktemp("vcan") / "vm.log"
    log.write_text(out)  # the guest's whole story: the driver's and the emulator's logs too
    print(out[-6000:])
    print(f"vcan VM test: the guest's whole output is in {log}")
    print(f"vcan VM test: {took:.0f} s in all (boot + scenario)")
    assert lines, f"the guest printed no result (exit {proc.returncode}); output tail:\n{out[-4000:]}"
    result = json.loads(lines[-1].removeprefix("VCAN-RESULT "))
    result["vm_wall_s"] = took
    return result


@pytest.mark.timeout(1600)
def test_driver_commands_reach_both_controllers(vm_result: dict) -> None:
    cmds = {tuple(c) for c in vm_result["drive_commands"]}
    # 0.3 m/s: command 286 on the left channels, −286 on the mirrored right ones, front and back.
    assert {(1, 1, 286), (1, 2, -286), (2, 1, 286), (2, 2, -286)} <= cmds


@pytest.mark.timeout(1600)
def test_feedback_and_compass_come_back(vm_result: dict) -> None:
    assert vm_result["odometry_n"] > 10
    left, right = vm_result["odometry_last"]
    assert left == pytest.approx(0.3, abs=0.03) and right == pytest.approx(0.3, abs=0.03)
    assert vm_result["feedback"] == ["tpdo", "tpdo"]  # the emulated controllers send TPDO1
    assert vm_result["compass_n"] > 30  # 10 Hz in the guest (see OVERRIDES) over 12 s


@pytest.mark.timeout(1600)
def test_nmt_start_brings_controllers_booted_preoperational_up(vm_result: dict) -> None:
    # The emulator boots them pre-operational (no TPDOs): TPDO feedback above needs the NMT Start.
    assert vm_result["nmt_after_start"] == ["operational", "operational"]
    assert vm_result["heartbeat_after_start"] == ["ok", "ok"]


@pytest.mark.timeout(1600)
def test_heartbeat_loss_holds_the_other_controller_at_zero(vm_result: dict) -> None:
    assert "lost" in vm_result["silent_heartbeat"]
    assert vm_result["silent_front_commands"] > 0 and vm_result["silent_front_nonzero"] == 0


@pytest.mark.timeout(1600)
def test_deadman_zeroes_every_channel_within_250_ms(vm_result: dict) -> None:
    assert vm_result["deadman_channels"] == 4
    assert vm_result["deadman_latency_s"] <= 0.25


@pytest.mark.timeout(1600)
def test_emulator_faults_show_in_health(vm_result: dict) -> None:
    assert ("degraded", 1) in [tuple(h) for h in vm_result["silent_health"]]
    assert "bus-error" in vm_result["error_health"]
    assert vm_result["error_frames"] > 0 and vm_result["bad_frames"] > 0


@pytest.mark.timeout(1600)
def test_link_down_is_survived_and_recovered(vm_result: dict) -> None:
    assert set(vm_result["link_down_health"]) & {"bus-error", "bus-down"}
    assert "ok" in vm_result["after_up_health"][-3:]
    assert vm_result["after_up_odometry_n"] > 10
    assert vm_result["can_alive"]


@pytest.mark.timeout(1600)
def test_estop_and_shutdown_leave_the_motors_at_zero(vm_result: dict) -> None:
    assert vm_result["estop_nonzero_after"] == 0 and vm_result["estop_zero_after"] > 0
    assert vm_result["can_exit"] == 0
    assert vm_result["stop_zeros"] >= 4
