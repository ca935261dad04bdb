# humanoid-stand: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: humanoid-stand
train:
  total_env_steps: 100000000
