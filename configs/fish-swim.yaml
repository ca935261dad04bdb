# fish-swim: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: fish-swim
train:
  total_env_steps: 100000000
