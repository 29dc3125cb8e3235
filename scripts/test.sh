#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the whole test suite. Extra arguments go to pytest.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
exec python -m pytest "$@"
