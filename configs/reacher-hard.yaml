# reacher-hard: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: reacher-hard
train:
  total_env_steps: 40000000
