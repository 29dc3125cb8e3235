#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the whole test suite. Extra arguments go to pytest.
# Without arguments: every test but the node-graph ones in parallel (pytest-xdist, one worker more than
# the machine has cores, one ROS_DOMAIN_ID each: tests/conftest.py), then tests/test_graph.py alone.
# Its five-process graphs time their stops and must not lose messages, so they run on a quiet machine.
# With arguments: one parallel pytest run of what they name. SAFEPLAN_TEST_WORKERS=0 runs serially.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
WORKERS=(-n "${SAFEPLAN_TEST_WORKERS:-$(( $(nproc) + 1 ))}" --dist worksteal)
if [ "$#" -gt 0 ]; then
  exec python -m pytest "${WORKERS[@]}" "$@"
fi
status=0
python -m pytest "${WORKERS[@]}" --ignore=tests/test_graph.py || status=$?
python -m pytest -n 0 tests/test_graph.py || status=$(( status ? status : $? ))
exit "$status"
