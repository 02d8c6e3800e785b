#!/usr/bin/env bash
# Install nginx from Debian's packages, idempotently: the fleet's HTTP proxy (docker/nginx/), which
# tests/test_fleet_http.py, `python -m clients.demo_fleet --transport http` and
# `benchmarks.fleet --workers` run as a child process on loopback (never as the system service).
# Does nothing (and is fast) when an nginx binary is already there.
set -euo pipefail

if command -v nginx >/dev/null || [ -x /usr/sbin/nginx ]; then
  echo "install_nginx: $( (command -v nginx || echo /usr/sbin/nginx) | head -1) already installed"
  exit 0
fi
fail() {
  echo "install_nginx: $*; install nginx by hand (Debian: apt-get install nginx) and re-run." >&2
  exit 1
}
command -v apt-get >/dev/null || fail "no apt-get: not a Debian system"
SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || fail "not root and no sudo"
  SUDO=(sudo)
fi
"${SUDO[@]}" apt-get update -q || fail "apt-get update failed"
DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q nginx \
  || fail "installing nginx failed"
# Debian starts the packaged service on port 80; Skeptic only runs its own instances
if command -v systemctl >/dev/null && systemctl is-active --quiet nginx 2>/dev/null; then
  "${SUDO[@]}" systemctl disable --now nginx || true
fi
echo "install_nginx: $(/usr/sbin/nginx -v 2>&1) installed"
