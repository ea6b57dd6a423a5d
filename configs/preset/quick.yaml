# @package _global_
# The default: about 20 minutes on 2 CPU cores. Smaller world model and planner budget, short
# pretraining and 10k online steps (5k updates): enough to see the DP improve over its BC start
# on hopper (docs/history.md, "5. The quick preset on random data").
preset: quick
model:
  latent_dim: 50
  enc_dim: 128
  mlp_dim: 256
policy:
  hidden: 256
  emb_dim: 128
  mlp_dim: 256
planner:
  num_samples: 128
  num_prior_samples: 16
  num_elites: 16
  iterations: 3
optim:
  batch_size: 128
schedule:
  # The paper's beta/lambda ramps span 200k updates; this preset has 5k. They are compressed
  # to 2k updates, and the online share goes from 0.5 to 1: the data recorded locally when no
  # D4RL data is present comes from a random policy, which the DP should not stay anchored to.
  # For competent data, recipe=competent keeps the paper's shape instead.
  beta0: 0.5
  beta_final: 1.0
  beta_steps: 2000
  lambda_steps: 2000
offline:
  model_steps: 3000
  bc_steps: 3000
  log_every: 500
  checkpoint_every: 2500
online:
  total_steps: 10000
  updates_per_step: 0.5
  online_capacity: 100000
  log_every: 500
  checkpoint_every: 2500
eval:
  every: 2500
  episodes: 5
