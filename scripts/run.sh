#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the main job. Extra arguments go to `safeplan`.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
if [ "$#" -eq 0 ]; then set -- bench-shield; fi
exec safeplan "$@"
