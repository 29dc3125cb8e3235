#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the whole test suite. Extra arguments go to pytest.
# Without arguments: every test but those marked `alone` in parallel (pytest-xdist, one worker more than
# the machine has cores, one ROS_DOMAIN_ID each: tests/conftest.py), then the `alone` ones serially: the
# one-robot graph bounds the steps simulated past its last update, which a loaded machine stretches.
# With arguments: one parallel pytest run of what they name. SAFEPLAN_TEST_WORKERS=0 runs serially.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
WORKERS=(-n "${SAFEPLAN_TEST_WORKERS:-$(( $(nproc) + 1 ))}" --dist worksteal)
if [ "$#" -gt 0 ]; then
  exec python -m pytest "${WORKERS[@]}" "$@"
fi
status=0
python -m pytest "${WORKERS[@]}" -m "not alone" || status=$?
ALONE=$(grep -l "pytest.mark.alone" tests/test_*.py)  # only their files are collected again
python -m pytest -n 0 -m alone $ALONE || status=$(( status ? status : $? ))
exit "$status"
