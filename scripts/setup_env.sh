# Sourced by scripts/run.sh and scripts/test.sh: create or reuse .venv, install
# everything pinned in requirements.txt plus the three Python packages (editable), build the
# message package safeplan_interfaces into it, and
# keep DDS on this machine. Reinstalls only when requirements or setup files change.
set -euo pipefail
REPO="$(cd -P "$(dirname "${BASH_SOURCE[0]}")" && cd .. && pwd)"  # physical: a symlinked scripts/ finds its repo
VENV="$REPO/.venv"
PYTHON_BIN="${PYTHON:-python3.11}"
command -v "$PYTHON_BIN" >/dev/null 2>&1 || PYTHON_BIN=python3
if ! "$PYTHON_BIN" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
  echo "safeplan: needs Python 3.11 (the ROS 2 Jazzy wheels are cp311); found $("$PYTHON_BIN" --version 2>&1)" >&2
  exit 1
fi
[ -x "$VENV/bin/python" ] || "$PYTHON_BIN" -m venv "$VENV"
STAMP="$VENV/.safeplan-installed"
WANT="$(cat "$REPO/requirements.txt" "$REPO"/src/*/setup.py "$REPO"/src/*/setup.cfg | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  echo "safeplan: installing into $VENV (log: $VENV/install.log) ..."
  SECONDS=0
  PACKAGES=(-r "$REPO/requirements.txt" -e "$REPO/src/safeplan_shield" -e "$REPO/src/safeplan_sim" -e "$REPO/src/safeplan_learner")
  # uv (pinned in requirements.txt) downloads in parallel: ~30 s against pip's ~150 s here. It byte-compiles at install
  # (on all cores), or else the suite's parallel workers would each compile torch on first import.
  # It gets pip's find-links (where the CPU torch wheel lies); pip does the install if uv cannot.
  LINKS="$("$VENV/bin/python" -m pip config list 2>/dev/null | sed -n "s/^[^.]*\.find-links='\(.*\)'$/\1/p" | head -1)"
  LINKS="${PIP_FIND_LINKS:-$LINKS}"
  UV_PIN="$(grep -m1 -E '^uv==' "$REPO/requirements.txt" | cut -d' ' -f1)"
  if [ -n "$UV_PIN" ] && "$VENV/bin/python" -m pip install --disable-pip-version-check "$UV_PIN" > "$VENV/install.log" 2>&1 &&
     "$VENV/bin/uv" pip install --python "$VENV/bin/python" --compile-bytecode ${LINKS:+--find-links "$LINKS"} "${PACKAGES[@]}" \
       >> "$VENV/install.log" 2>&1; then
    INSTALLER=uv
  else
    echo "safeplan: uv could not install (see $VENV/install.log); using pip" >&2
    INSTALLER=pip
    if ! "$VENV/bin/python" -m pip install --disable-pip-version-check "${PACKAGES[@]}" >> "$VENV/install.log" 2>&1; then
      grep -v "^WARNING: Location" "$VENV/install.log" | tail -20 >&2
      echo "safeplan: install failed; full log in $VENV/install.log" >&2
      exit 1
    fi
  fi
  echo "$WANT" > "$STAMP"
  echo "safeplan: install done ($INSTALLER, ${SECONDS} s)"
fi
source "$REPO/scripts/build_interfaces.sh"
export PATH="$VENV/bin:$PATH"
# colcon's ament builds find rosidl and the message package in the venv (the ROS wheels' prefix)
case ":${AMENT_PREFIX_PATH:-}:" in *":$VENV:"*) ;; *) export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}" ;; esac
# DDS stays on loopback. Multi-host use is an explicit opt-in: set SAFEPLAN_DDS_RANGE=SUBNET.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${SAFEPLAN_DDS_RANGE:-LOCALHOST}"
# A domain per run, so parallel runs on one machine never talk to each other.
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( ($$ % 100) + 1 ))}"
