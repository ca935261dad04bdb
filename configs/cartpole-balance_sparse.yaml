# cartpole-balance_sparse: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: cartpole-balance_sparse
train:
  total_env_steps: 20000000
presets:
  cpu:
    train:
      total_env_steps: 600000
