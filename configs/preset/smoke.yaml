# @package _global_
# Every stage with tiny sizes (about 2 minutes on 2 CPU cores); the tests shrink it further.
preset: smoke
task:
  max_episode_steps: 100
  collect_episodes: 10
model:
  latent_dim: 20
  enc_dim: 32
  mlp_dim: 32
policy:
  denoising_steps: 3
  hidden: 32
  blocks: 1
  emb_dim: 16
  mlp_dim: 32
planner:
  num_samples: 32
  num_prior_samples: 8
  num_elites: 8
  iterations: 2
optim:
  batch_size: 32
schedule:
  beta_steps: 200
  lambda_steps: 200
offline:
  model_steps: 200
  bc_steps: 200
  log_every: 100
  checkpoint_every: 500
online:
  total_steps: 1000
  frames_per_batch: 100
  updates_per_step: 0.5
  online_capacity: 10000
  log_every: 100
  checkpoint_every: 500
eval:
  every: 500
  episodes: 2
