#!/usr/bin/env bash
# Install the operator views' system packages from Debian, idempotently: chromium (headless, for
# screenshots of Rerun's web viewer and the dashboards: clients/screenshot.py) and prometheus
# (tests/test_operator_views.py and clients/prometheus_local.py run it as a child process on
# loopback, never as the system service). Does nothing (and is fast) when both are there.
set -euo pipefail

want=()
command -v chromium >/dev/null || want+=(chromium)
command -v prometheus >/dev/null || [ -x /usr/bin/prometheus ] || want+=(prometheus)
if [ ${#want[@]} -eq 0 ]; then
  echo "install_operator: chromium and prometheus already installed"
  exit 0
fi
fail() {
  echo "install_operator: $*; install ${want[*]} by hand (Debian: apt-get install ${want[*]})" \
    "and re-run." >&2
  exit 1
}
command -v apt-get >/dev/null || fail "no apt-get: not a Debian system"
SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || fail "not root and no sudo"
  SUDO=(sudo)
fi
"${SUDO[@]}" apt-get update -q || fail "apt-get update failed"
DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q "${want[@]}" \
  || fail "installing ${want[*]} failed"
# Debian starts the packaged prometheus on port 9090; Skeptic only runs its own instances
if command -v systemctl >/dev/null && systemctl is-active --quiet prometheus 2>/dev/null; then
  "${SUDO[@]}" systemctl disable --now prometheus || true
fi
echo "install_operator: installed ${want[*]}"
