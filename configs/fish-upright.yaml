# fish-upright: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: fish-upright
train:
  total_env_steps: 60000000
