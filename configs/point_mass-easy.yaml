# point_mass-easy: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: point_mass-easy
train:
  total_env_steps: 20000000
