# cartpole-swingup: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: cartpole-swingup
train:
  total_env_steps: 60000000
