# finger-spin: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: finger-spin
train:
  total_env_steps: 100000000
