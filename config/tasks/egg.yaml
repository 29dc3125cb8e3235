# EggNoCrush: in-hand egg manipulation without crushing or dropping it.
# Values mirror the config dataclass defaults (safeplan_sim.manipulation.EggConfig);
# edit here to change what make_task('egg') builds. The danger threshold ablation sweeps
# danger_radius (navigation), height_margin (Fetch, Pen) or force_margin (Egg).
task: safeplan/EggNoCrush-v0
parameters:
  danger_threshold: 0.5
  max_episode_steps: 100
  render_size: 480
  terminal_penalty: true
  reward_floor: -8.0
  force_limit: 20.0
  force_margin: 12.0
  fail_height: 0.1
  control: relative
  action_step: 0.3
