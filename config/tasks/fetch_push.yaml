# FetchPushNoTopple: push a tall block without toppling it.
# Values mirror the config dataclass defaults (safeplan_sim.manipulation.FetchPushConfig);
# edit here to change what make_task('fetch_push') builds. The danger threshold ablation sweeps
# danger_radius (navigation), height_margin (Fetch, Pen) or force_margin (Egg).
task: safeplan/FetchPushNoTopple-v0
parameters:
  danger_threshold: 0.5
  max_episode_steps: 50
  render_size: 480
  terminal_penalty: true
  reward_floor: -1.0
  block_half_height: 0.1
  max_tilt_deg: 45.0
  min_com_height: 0.045
  height_margin: 0.01
  danger_signal: tilt
  danger_tilt_deg: 8.0
  tilt_lookahead_s: 0.08
