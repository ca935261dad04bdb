# reacher-easy: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: reacher-easy
train:
  total_env_steps: 20000000
