#!/bin/sh
# The service image's entry point: on a deployment's first start, write its bearer token into
# $SKEPTIC_TOKEN_FILE (the shared `token` volume) unless it is there; then run the command.
# Atomic (service/fronts/auth.py links a complete file into place), so workers starting together agree
# on one token, and no one-shot container has to exit first.
set -e
if [ -n "${SKEPTIC_TOKEN_FILE:-}" ]; then
  python -m service.fronts.auth --generate "$SKEPTIC_TOKEN_FILE" --mode 0644
fi
exec "$@"
