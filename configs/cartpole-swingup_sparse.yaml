# cartpole-swingup_sparse: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: cartpole-swingup_sparse
train:
  total_env_steps: 60000000
