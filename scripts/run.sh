#!/usr/bin/env bash
# Set up (.venv, pinned installs) and run the main job. Extra arguments go to `safeplan`.
source "$(dirname "${BASH_SOURCE[0]}")/setup_env.sh"
cd "$REPO"
# Default main job: PPO-Buffer on goal_nav through the whole ROS 2 node graph, small budget, summary at the end.
if [ "$#" -eq 0 ]; then set -- graph --task goal_nav --algo ppo_buffer --steps 20000 --seed 0 --out "runs/main-$(date +%Y%m%d-%H%M%S)"; fi
exec safeplan "$@"
