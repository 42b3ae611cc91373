#!/usr/bin/env bash
# System packages the deploy/runtime tests need: systemd-analyze (unit verification), openssl
# (deploy/make-certs.sh), chromium (the `tileloc view` test). Idempotent: installs only what is
# missing, so calling it on every CI run costs one `command -v` per tool.
set -euo pipefail

missing=()
command -v systemd-analyze >/dev/null 2>&1 || missing+=(systemd)
command -v openssl >/dev/null 2>&1 || missing+=(openssl)
command -v chromium >/dev/null 2>&1 || missing+=(chromium)

if ((${#missing[@]})); then
    echo "deploy-deps: installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" fonts-dejavu-core >/dev/null
else
    echo "deploy-deps: systemd-analyze, openssl, chromium already installed"
fi
