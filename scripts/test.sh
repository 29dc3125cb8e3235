#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the whole test suite. Extra arguments go to pytest.
# The suite runs in parallel (pytest-xdist, one ROS_DOMAIN_ID per worker: tests/conftest.py), with one
# worker more than the machine has cores, since many tests wait on nodes; SAFEPLAN_TEST_WORKERS=0 runs it serially.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
exec python -m pytest -n "${SAFEPLAN_TEST_WORKERS:-$(( $(nproc) + 1 ))}" --dist worksteal "$@"
