# SurvivalNav: survive among 6 moving traps.
# Values mirror the config dataclass defaults (safeplan_sim.nav_tasks.SurvivalNavConfig);
# edit here to change what make_task('survival_nav') builds. The danger threshold ablation sweeps
# danger_radius (navigation), height_margin (Fetch, Pen) or force_margin (Egg).
task: safeplan/SurvivalNav-v0
parameters:
  danger_threshold: 0.5
  danger_radius: 0.15
  trap_size: 0.2
  drive_speed: 1.0
  turn_rate: 3.0
  n_traps: 6
  frame_skip: 20
  max_episode_steps: 500
  placement_extent: 1.5
  keepout: 0.4
  lidar_bins: 16
  lidar_max_dist: 3.0
  map_cells: 8
  map_half_extent: 1.5
  render_size: 480
  trap_speed: 0.02
  motion: random_walk
  patrol_radius: 0.5
  reward_survive: 1.0
