task: cheetah-run
env:
  num_envs: 64
  reset_pool: 0
  stagger: true
network:
  policy_hidden:
  - 64
  - 64
  value_hidden:
  - 64
  - 64
  activation: swish
  init_log_std: 0.0
  min_std: 0.001
  state_dependent_std: true
ppo:
  num_steps: 32
  num_epochs: 8
  num_minibatches: 8
  learning_rate: 0.001
  gamma: 0.99
  gae_lambda: 0.95
  clip_eps: 0.2
  vf_coef: 0.5
  ent_coef: 0.0
  max_grad_norm: 1.0
  reward_scaling: 1.0
  normalize_obs: true
  normalize_advantages: true
  ratio_clip: parts
tree:
  depth: 0
  branching:
  - 8
  variant: C
  behaviour: proposal
  estimator: snis
  leaf: value
  update_leaf: current
  max_width: 0
  gaussian_sigma: 0.3
  edge_steps: 1
  beta_init: 1.0
  learn_beta: true
  distill_coef: 0.1
  leaf_hidden:
  - 256
  - 256
  memory_budget_gb: 16.0
eval:
  every: 10
  num_envs: 16
train:
  total_env_steps: 122880
  seed: 0
  num_seeds: 10
  checkpoint_every: 10
  keep_checkpoints: 3
  iterations_per_call: 10
  variance_every: 0
  devices: 0
