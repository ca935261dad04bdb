# acrobot-swingup: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: acrobot-swingup
train:
  total_env_steps: 100000000
