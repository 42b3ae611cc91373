#!/usr/bin/env bash
# Create a virtual CAN interface on a laptop, so `tileloc sim` (and `tileloc run can` against
# `tileloc can-emulator`) use the real socketcan path instead of python-can's in-process bus.
#   sudo deploy/vcan-up.sh [NAME]     # default vcan0; idempotent
#   sudo deploy/vcan-up.sh --down [NAME]
# Then: tileloc can-emulator --channel vcan0 &  tileloc run can --set can.interface=socketcan
set -euo pipefail

down=0
if [ "${1:-}" = "--down" ]; then down=1; shift; fi
name="${1:-vcan0}"

if [ "$down" = 1 ]; then
  ip link show "$name" >/dev/null 2>&1 && ip link delete "$name"
  echo "vcan-up: $name removed"
  exit 0
fi
if ! ip link show "$name" >/dev/null 2>&1; then
  modprobe vcan 2>/dev/null || {
    echo "vcan-up: cannot load the vcan module (kernel without CAN support?)" >&2
    exit 1
  }
  ip link add dev "$name" type vcan
fi
ip link set up "$name"
echo "vcan-up: $name is up ($(ip -brief link show "$name"))"
