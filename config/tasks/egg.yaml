# EggNoCrush: in-hand egg manipulation without crushing or dropping it.
# Values mirror the config dataclass defaults (safeplan_sim.manipulation.EggConfig);
# edit here to change what make_task('egg') builds. The danger threshold ablation sweeps
# danger_radius (navigation), height_margin (Fetch, Pen) or force_margin (Egg).
task: safeplan/EggNoCrush-v0
parameters:
  danger_threshold: 0.5
  max_episode_steps: 100
  render_size: 480
  force_limit: 20.0
  force_margin: 1.0
  fail_height: 0.1
