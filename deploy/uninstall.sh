#!/usr/bin/env bash
# Remove what install.sh installed: units, the CAN .network file, /opt/tileloc.
#
#   sudo deploy/uninstall.sh [--purge] [--root DIR]
#
# The config (/etc/tileloc), the state (/var/lib/tileloc) and the `tileloc` user stay unless --purge.
set -euo pipefail

root=""
purge=0
while (($#)); do
    case "$1" in
        --root) root="$2"; shift 2 ;;
        --purge) purge=1; shift ;;
        -h|--help) sed -n '2,7p' "$0"; exit 0 ;;
        *) echo "uninstall.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
live=1
[[ -n "$root" ]] && live=0
if ((live)) && ((EUID != 0)); then
    echo "uninstall.sh: run as root (or use --root DIR)" >&2
    exit 1
fi

units="$root/etc/systemd/system"
if ((live)); then
    systemctl disable --now tileloc.target 2>/dev/null || true
    systemctl stop 'tileloc@*.service' tileloc-router.service 2>/dev/null || true
fi
rm -rf "$units/tileloc.target" "$units/tileloc-router.service" "$units/tileloc@.service" \
    "$units/tileloc@can.service.d" "$units/tileloc@camera.service.d" "$units/tileloc@localizer.service.d"
rm -f "$root"/etc/systemd/network/80-tileloc-*.network
rm -rf "$root/opt/tileloc"
if ((purge)); then
    rm -rf "$root/etc/tileloc" "$root/var/lib/tileloc"
    if ((live)) && id -u tileloc >/dev/null 2>&1; then
        userdel tileloc
    fi
fi
if ((live)); then
    systemctl daemon-reload
    systemctl reload-or-restart systemd-networkd.service 2>/dev/null || true
fi
echo "tileloc uninstalled"
