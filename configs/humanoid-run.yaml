# humanoid-run: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: humanoid-run
train:
  total_env_steps: 100000000
