# hopper-stand: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: hopper-stand
train:
  total_env_steps: 100000000
