"""The systemd units in deploy/ pass `systemd-analyze verify`, as the robot's systemd would load them.

The units are laid into a scratch root (etc/systemd/system, the host's own system units beside them,
a stand-in /opt/tileloc/venv/bin/tileloc), so verification checks the exact files we ship, with
their drop-ins, without installing anything on this machine.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
SYSTEM_UNITS = Path("/usr/lib/systemd/system")
INSTANCES = [
    "tileloc@can.service",
    "tileloc@camera.service",
    "tileloc@localizer.service",
    "tileloc@controller.service",
]
UNITS = ["tileloc.target", "tileloc-router.service", *INSTANCES]

analyze = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(
    analyze is None, reason="systemd-analyze is missing: run .ci/deploy-deps.sh (apt-get install systemd)"
)


def _root(tmp_path: Path, executable: bool = True) -> Path:
    root = tmp_path / "root"
    etc = root / "etc/systemd/system"
    shutil.copytree(DEPLOY / "systemd", etc)
    shutil.copytree(SYSTEM_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    exe = root / "opt/tileloc/venv/bin/tileloc"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755 if executable else 0o644)
    return root


def _verify(root: Path, units: list[str]) -> subprocess.CompletedProcess[str]:
    assert analyze is not None
    return subprocess.run(
        [analyze, "verify", "--man=no", f"--root={root}", *units],
        cwd=root / "etc/systemd/system",
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.processes
def test_every_unit_verifies_without_warnings(tmp_path: Path) -> None:
    done = _verify(_root(tmp_path), UNITS)
    ours = [line for line in done.stderr.splitlines() if "tileloc" in line]
    assert done.returncode == 0, done.stderr
    assert ours == [], "\n".join(ours)


@pytest.mark.processes
def test_verification_catches_a_broken_unit(tmp_path: Path) -> None:
    """The check above can fail: a typo in a drop-in and a missing executable are both reported."""
    root = _root(tmp_path, executable=False)
    dropin = root / "etc/systemd/system/tileloc@camera.service.d/10-camera.conf"
    dropin.write_text(dropin.read_text() + "SupplementaryGroup=video\n")
    done = _verify(root, ["tileloc@camera.service"])
    assert done.returncode != 0
    assert "is not executable" in done.stderr
    assert "Unknown key" in done.stderr and "SupplementaryGroup" in done.stderr


def test_units_run_as_an_unprivileged_watchdogged_notify_service() -> None:
    for name in ("tileloc@.service", "tileloc-router.service"):
        text = (DEPLOY / "systemd" / name).read_text()
        for line in (
            "Type=notify",
            "User=tileloc",
            "Restart=on-failure",
            "NoNewPrivileges=yes",
            "ProtectSystem=strict",
            "PrivateTmp=yes",
            "CapabilityBoundingSet=",
        ):
            assert f"\n{line}\n" in text, f"{name}: no {line}"
        assert "\nWatchdogSec=" in text, name
    # numba keeps no cache where it cannot write: the localizer's compiled vision kernels need a
    # writable directory of their own under ProtectSystem=strict.
    loc = (DEPLOY / "systemd/tileloc@localizer.service.d/10-localizer.conf").read_text()
    assert "\nCacheDirectory=tileloc\n" in loc
    assert "\nEnvironment=NUMBA_CACHE_DIR=/var/cache/tileloc/numba\n" in loc
    can = (DEPLOY / "systemd/tileloc@can.service.d/10-can.conf").read_text()
    assert "After=sys-subsystem-net-devices-can0.device" in can
    assert "BitRate=" in (DEPLOY / "network/80-tileloc-can0.network").read_text()
