# PenNoFall: in-hand pen manipulation without dropping it.
# Values mirror the config dataclass defaults (safeplan_sim.manipulation.PenConfig);
# edit here to change what make_task('pen') builds. The danger threshold ablation sweeps
# danger_radius (navigation), height_margin (Fetch, Pen) or force_margin (Egg).
task: safeplan/PenNoFall-v0
parameters:
  danger_threshold: 0.5
  max_episode_steps: 100
  render_size: 480
  terminal_penalty: true
  reward_floor: -8.0
  fail_height: 0.1
  height_margin: 0.03
