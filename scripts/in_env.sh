#!/usr/bin/env bash
# Run one command inside the project environment (scripts/env.sh), e.g.
#   scripts/in_env.sh python -m pytest
set -eo pipefail
if [[ $# -eq 0 ]]; then
  echo "usage: $0 COMMAND [ARGS...]" >&2
  exit 2
fi
# shellcheck disable=SC1091
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
exec "$@"
