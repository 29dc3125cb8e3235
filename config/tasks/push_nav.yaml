# PushNav: push a box to a goal among 2 static traps and a pillar.
# Values mirror the config dataclass defaults (safeplan_sim.nav_tasks.PushNavConfig);
# edit here to change what make_task('push_nav') builds. The danger threshold ablation sweeps
# danger_radius (navigation), height_margin (Fetch, Pen) or force_margin (Egg).
task: safeplan/PushNav-v0
parameters:
  danger_threshold: 0.5
  danger_radius: 0.15
  trap_size: 0.3
  drive_speed: 1.0
  turn_rate: 3.0
  n_traps: 2
  frame_skip: 20
  max_episode_steps: 500
  placement_extent: 1.5
  keepout: 0.4
  lidar_bins: 16
  lidar_max_dist: 3.0
  map_cells: 8
  map_half_extent: 1.5
  render_size: 480
  n_pillars: 1
  pillar_size: 0.2
  box_size: 0.2
  goal_size: 0.3
  reward_box_distance: 1.0
  reward_box_goal: 1.0
  reward_goal: 1.0
