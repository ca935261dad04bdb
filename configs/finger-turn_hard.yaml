# finger-turn_hard: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: finger-turn_hard
train:
  total_env_steps: 100000000
