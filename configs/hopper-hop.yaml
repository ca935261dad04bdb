# hopper-hop: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: hopper-hop
train:
  total_env_steps: 100000000
