#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the main job. Extra arguments go to `safeplan`.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
# Default main job: train PPO-Buffer on goal_nav with a small budget and print a summary.
if [ "$#" -eq 0 ]; then set -- train --task goal_nav --algo ppo_buffer --steps 40000 --seed 0 --out "runs/main-$(date +%Y%m%d-%H%M%S)"; fi
exec safeplan "$@"
