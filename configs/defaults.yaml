# Shared defaults of every run; configs/<task>.yaml overrides them. Every key is documented in
# stmax_mjx/config.py. The top level gives GPU-sized runs (MuJoCo Playground's Brax PPO settings
# for the dm-control suite); `presets.cpu` is chosen automatically when JAX sees no GPU.
env:
  num_envs: 2048
  reset_pool: 0
  stagger: true
network:
  policy_hidden: [32, 32, 32, 32]
  value_hidden: [256, 256, 256, 256, 256]
  activation: swish
  init_log_std: 0.0
  min_std: 0.001
  state_dependent_std: true
ppo:
  # E=2048 x T=30 per iteration, 16 epochs x 2 minibatches of 30720 transitions: the same minibatch
  # size, sample reuse and SGD steps per env step as Brax PPO's 1024 x 32 minibatches of 30-step
  # unrolls with 16 updates per batch.
  num_steps: 30
  num_epochs: 16
  num_minibatches: 2
  learning_rate: 0.001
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
  # A full dm-control episode is 1000 sequential steps (seconds on a GPU, where the batch size hardly
  # matters): evaluating about 20 times per run keeps it a small part of the wall-clock.
  every: 50
  num_envs: 128
train:
  total_env_steps: 60000000
  seed: 0
  num_seeds: 1
  checkpoint_every: 50
  keep_checkpoints: 3
  iterations_per_call: 1
  devices: 0  # 0: every visible device
presets:
  # Small and sample-efficient, for a 2-core CPU: cartpole-balance reaches ~1000 in ~120k env steps.
  cpu:
    env:
      num_envs: 64
    network:
      policy_hidden: [64, 64]
      value_hidden: [64, 64]
    ppo:
      num_steps: 32
      num_epochs: 8
      num_minibatches: 8
      gamma: 0.99
      clip_eps: 0.2
      ent_coef: 0.0
      reward_scaling: 1.0
    eval:
      every: 20
      num_envs: 16
    train:
      total_env_steps: 1000000
      checkpoint_every: 20
      # One dispatch per 10 iterations: ~28% more env steps/s on a 2-core CPU (docs/benchmarks.md).
      iterations_per_call: 10
