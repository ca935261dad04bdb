# humanoid-walk: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: humanoid-walk
train:
  total_env_steps: 100000000
