# acrobot-swingup_sparse: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: acrobot-swingup_sparse
train:
  total_env_steps: 100000000
