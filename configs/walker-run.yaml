# walker-run: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: walker-run
train:
  total_env_steps: 100000000
