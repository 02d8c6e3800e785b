#!/usr/bin/env bash
# Install a CPU Vulkan driver (Mesa's lavapipe) that SAPIEN can render with, idempotently.
# Why: SAPIEN (ManiSkill3) needs VK_KHR_external_semaphore_fd, which lavapipe has only from
# Mesa 24.3. Debian 12 (bookworm) ships Mesa 22.3, so on bookworm we take Mesa from the
# bookworm-backports suite; Debian 13 (trixie) ships Mesa 25 in main. Does nothing (and is fast)
# when a lavapipe from Mesa >= 24.3 is already installed.
set -euo pipefail

MIN_MAJOR=24
MIN_MINOR=3
SOURCES=/etc/apt/sources.list.d/debian.sources
BACKPORTS=/etc/apt/sources.list.d/skeptic-bookworm-backports.sources

fail() {
  echo "install_vulkan: $*" >&2
  echo "install_vulkan: ManiSkill rendering needs lavapipe from Mesa >= ${MIN_MAJOR}.${MIN_MINOR}" \
    "(package mesa-vulkan-drivers); install it by hand and re-run." >&2
  exit 1
}

# Installed version of mesa-vulkan-drivers (e.g. "25.0.7-2~bpo12+1"), empty if absent.
mesa_version() {
  dpkg-query -W -f='${db:Status-Abbrev} ${Version}\n' mesa-vulkan-drivers 2>/dev/null \
    | awk '$1 == "ii" { print $2 }' | sed -E 's/^[0-9]+://'
}

mesa_ok() {
  local v major minor
  v=$(mesa_version)
  [ -n "$v" ] || return 1
  major=${v%%.*}
  minor=${v#*.}
  minor=${minor%%[!0-9]*}
  [[ "$major" =~ ^[0-9]+$ && "$minor" =~ ^[0-9]+$ ]] || return 1
  # lavapipe's ICD must be there too (the package also ships other drivers).
  ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || return 1
  dpkg-query -W -f='${db:Status-Abbrev}\n' libvulkan1 2>/dev/null | grep -q '^ii' || return 1
  ((major > MIN_MAJOR || (major == MIN_MAJOR && minor >= MIN_MINOR)))
}

if mesa_ok; then
  echo "install_vulkan: lavapipe from Mesa $(mesa_version) already installed"
  exit 0
fi

command -v apt-get >/dev/null || fail "no apt-get: not a Debian system"
SUDO=()
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || fail "not root and no sudo"
  SUDO=(sudo)
fi

codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
case "$codename" in
  bookworm)
    if [ ! -f "$BACKPORTS" ]; then
      [ -f "$SOURCES" ] || fail "no $SOURCES to copy the Debian mirror's URIs from"
      # The URIs of the first entry whose suites include bookworm (not the security archive).
      uris=$(awk 'BEGIN { RS = ""; FS = "\n" }
        /Suites:[^\n]*bookworm([ \n]|$)/ {
          for (i = 1; i <= NF; i++) if ($i ~ /^URIs:/) { sub(/^URIs:[ \t]*/, "", $i); print $i; exit }
        }' "$SOURCES")
      [ -n "$uris" ] || fail "found no URIs for suite bookworm in $SOURCES"
      signed=$(awk '/^Signed-By:/ { sub(/^Signed-By:[ \t]*/, ""); print; exit }' "$SOURCES")
      echo "install_vulkan: adding bookworm-backports from $uris"
      {
        echo "Types: deb"
        echo "URIs: $uris"
        echo "Suites: bookworm-backports"
        echo "Components: main"
        if [ -n "$signed" ]; then echo "Signed-By: $signed"; fi
      } | "${SUDO[@]}" tee "$BACKPORTS" >/dev/null
    fi
    "${SUDO[@]}" apt-get update -q || fail "apt-get update failed"
    DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q -t bookworm-backports \
      mesa-vulkan-drivers libvulkan1 || fail "installing Mesa from bookworm-backports failed"
    ;;
  trixie | forky | sid)
    "${SUDO[@]}" apt-get update -q || fail "apt-get update failed"
    DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q mesa-vulkan-drivers \
      libvulkan1 || fail "installing mesa-vulkan-drivers failed"
    ;;
  *)
    fail "unsupported release '${codename:-unknown}' (known: bookworm, trixie)"
    ;;
esac

mesa_ok || fail "mesa-vulkan-drivers $(mesa_version) installed, still older than" \
  "${MIN_MAJOR}.${MIN_MINOR} or without lavapipe"
echo "install_vulkan: lavapipe from Mesa $(mesa_version) installed"
