# manipulator-bring_ball: overrides of configs/defaults.yaml (keys documented in stmax_mjx/config.py).
task: manipulator-bring_ball
train:
  total_env_steps: 100000000
