#!/usr/bin/env bash
# Set up everything Skeptic needs on a fresh machine, idempotently: a virtualenv in .venv with the
# CPU build of torch (installed first, so nothing pulls a CUDA build) and the project with all
# extras, after the system packages it needs, with apt-get when missing (Mesa's lavapipe for
# ManiSkill, nginx and HAProxy for the fleet's HTTP proxy, iptables
# for its failover tests). Re-running it on a set-up machine takes a few
# seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
bash scripts/install_vulkan.sh
bash scripts/install_nginx.sh
bash scripts/install_operator.sh
bash scripts/install_haproxy.sh
VENV=${SKEPTIC_VENV:-.venv}

if [ ! -x "$VENV/bin/python" ]; then
  echo "setup: creating $VENV"
  "$PY" -m venv "$VENV"
fi
pip_q() { "$VENV/bin/python" -m pip install --disable-pip-version-check -q "$@"; }
if ! "$VENV/bin/python" -c 'import torch, sys; sys.exit(torch.__version__.split("+")[0] != "2.13.0")' 2>/dev/null; then
  echo "setup: installing torch 2.13.0 (CPU)"
  pip_q "torch==2.13.0"
fi
stamp="$VENV/.skeptic-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "setup: installing skeptic[all]"
  pip_q -e ".[all]"
  touch "$stamp"
fi
echo "setup: ready ($("$VENV/bin/python" --version), $VENV)"
