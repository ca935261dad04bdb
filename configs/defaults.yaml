# Shared defaults of every run; configs/<task>.yaml overrides them. Every key is documented in
# stmax_mjx/config.py. The top level gives GPU-sized runs (MuJoCo Playground's Brax PPO settings
# for the dm-control suite); `presets.cpu` is chosen automatically when JAX sees no GPU.
env:
  num_envs: 2048
  reset_pool: 0
network:
  policy_hidden: [32, 32, 32, 32]
  value_hidden: [256, 256, 256, 256, 256]
  activation: swish
  init_log_std: 0.0
  min_std: 0.001
  state_dependent_std: true
ppo:
  num_steps: 30
  num_epochs: 16
  num_minibatches: 32
  learning_rate: 0.001
  lr_schedule: constant
  gamma: 0.995
  gae_lambda: 0.95
  clip_eps: 0.3
  vf_coef: 0.5
  ent_coef: 0.01
  max_grad_norm: 1.0
  reward_scaling: 10.0
  normalize_obs: true
  normalize_advantages: true
tree:
  depth: 0
eval:
  every: 10
  num_envs: 128
train:
  total_env_steps: 60000000
  seed: 0
  num_seeds: 1
  checkpoint_every: 50
  keep_checkpoints: 3
presets:
  cpu:
    env:
      num_envs: 64
    ppo:
      num_steps: 32
      num_epochs: 4
      num_minibatches: 8
    eval:
      every: 20
      num_envs: 16
    train:
      total_env_steps: 1000000
      checkpoint_every: 20
