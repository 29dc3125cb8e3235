#!/usr/bin/env bash
# Build src/safeplan_interfaces (ament_cmake + rosidl) and install it into the venv prefix:
# the Python module lands in the venv's site-packages and the C libraries in .venv/lib, which
# the ROS wheels' bootstrapper already puts on LD_LIBRARY_PATH, so nothing needs sourcing.
# Sourced by setup_env.sh (VENV and REPO set); rebuilds only when the package's files change.
set -euo pipefail
PKG="$REPO/src/safeplan_interfaces"
IF_STAMP="$VENV/.safeplan-interfaces-built"
IF_WANT="$(cd "$PKG" && find . -type f -not -name '*~' | LC_ALL=C sort | xargs sha256sum | cat - "$REPO/requirements.txt" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$IF_STAMP" 2>/dev/null)" != "$IF_WANT" ] || ! "$VENV/bin/python" -c 'import safeplan_interfaces.msg' 2>/dev/null; then
  echo "safeplan: building safeplan_interfaces (about 20 s; log: $VENV/interfaces-build.log) ..."
  BUILD="$VENV/build/safeplan_interfaces"
  rm -rf "$BUILD" && mkdir -p "$BUILD"
  if ! ( cd "$BUILD" && export AMENT_PREFIX_PATH="$VENV" &&
         cmake "$PKG" -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF &&
         cmake --build . -j "$(nproc)" && cmake --install . ) > "$VENV/interfaces-build.log" 2>&1; then
    tail -20 "$VENV/interfaces-build.log" >&2
    echo "safeplan: building safeplan_interfaces failed; full log in $VENV/interfaces-build.log" >&2
    exit 1
  fi
  echo "$IF_WANT" > "$IF_STAMP"
  echo "safeplan: safeplan_interfaces built"
fi
