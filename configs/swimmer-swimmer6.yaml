# swimmer-swimmer6: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: swimmer-swimmer6
train:
  total_env_steps: 100000000
