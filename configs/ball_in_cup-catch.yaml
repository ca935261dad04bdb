# ball_in_cup-catch: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: ball_in_cup-catch
train:
  total_env_steps: 60000000
