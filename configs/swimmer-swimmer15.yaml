# swimmer-swimmer15: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: swimmer-swimmer15
train:
  total_env_steps: 100000000
