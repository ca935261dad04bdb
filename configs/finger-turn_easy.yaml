# finger-turn_easy: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: finger-turn_easy
train:
  total_env_steps: 100000000
