#!/usr/bin/env bash
# Install HAProxy (the fleet's HTTP proxy with active health checks, docker/haproxy/) and iptables
# (tests/test_failover.py drops a worker's loopback packets with it) from Debian's packages,
# idempotently. Both run only as children of the tests and benchmarks, on loopback: the packaged
# haproxy service is disabled. Does nothing (and is fast) when both are already there.
set -euo pipefail

have() { command -v "$1" >/dev/null || [ -x "/usr/sbin/$1" ]; }
if have haproxy && have iptables; then
  echo "install_haproxy: haproxy and iptables already installed"
  exit 0
fi
fail() {
  echo "install_haproxy: $*; install them by hand (Debian: apt-get install haproxy iptables)" >&2
  exit 1
}
command -v apt-get >/dev/null || fail "no apt-get: not a Debian system"
SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || fail "not root and no sudo"
  SUDO=(sudo)
fi
"${SUDO[@]}" apt-get update -q || fail "apt-get update failed"
DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q haproxy iptables \
  || fail "installing haproxy and iptables failed"
if command -v systemctl >/dev/null && systemctl is-active --quiet haproxy 2>/dev/null; then
  "${SUDO[@]}" systemctl disable --now haproxy || true
fi
echo "install_haproxy: $(/usr/sbin/haproxy -v 2>&1 | head -1) installed"
