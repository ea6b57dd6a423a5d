# MODIP training configuration (Hydra). Composition order: this file, then task/, preset/,
# ablation/ (each later one overrides the earlier), then the command line.
# Each model/algorithm value says where it comes from, once: [D] the paper's Appendix D table,
# [C] the paper's text (App. C / Sec. 4), [TD-MPC2] or [IDQL] or [AFU] their public code where the
# paper gives no value, [ours] our choice. Presets shrink sizes and budgets.
defaults:
  - _self_
  - task: hopper
  - preset: quick
  - ablation: none

seed: 0
device: cpu              # cpu | cuda | cuda:N
logger: csv              # csv | tensorboard | mlflow | wandb | none
runs_root: runs          # run directories go to <runs_root>/<task>-<preset>-<ablation>-s<seed>/<time>
run_dir: null            # explicit run directory (also: which run resume=true continues)
resume: false            # continue the latest (or run_dir's) run from its last checkpoint
checkpoint_every: 50000  # env steps (offline: updates) between checkpoints; also after each stage
log_every: 1000          # env steps between training-metric log lines
progress: true           # tqdm progress bars

model:                   # latent world model (TOLD-style)
  latent_dim: 50         # [D]
  enc_dim: 256           # [D]
  mlp_dim: 512           # [D] dynamics and reward MLPs (and the critic's heads)
  simnorm_dim: 5         # [D]

policy:                  # chunk policy used as planner prior and distilled online
  prior: diffusion       # diffusion | mlp (Gaussian MLP prior ablation, Table 2)
  chunk: 4               # [D] action chunk size
  denoising_steps: 5     # [IDQL] K (the paper gives no value)
  hidden: 256            # [IDQL] LN-ResNet width (the paper gives no value)
  blocks: 3              # [D]
  dropout: 0.1           # [D]
  emb_dim: 256           # [D] diffusion step embedding
  mlp_dim: 512           # [ours] Gaussian MLP prior width (TD-MPC2's MLP width)

planner:                 # DP-guided MPPI
  horizon: 4             # [D] prediction horizon (execution horizon 1)
  num_samples: 512       # [D]
  num_prior_samples: 24  # [ours] N_pi, DP proposals among the samples (the paper gives none)
  num_elites: 64         # [D]
  iterations: 6          # [D]
  temperature: 0.01      # [D]
  min_std: 0.05          # [TD-MPC2] std clamp
  max_std: 2.0           # [TD-MPC2]
  terminal: value        # value (Eq. (6)) | q | none (Table 3 ablations)
  policy_only: false
  exploration_std: 0.0    # [ours] std of Gaussian noise on executed actions during collection
  precision: auto         # auto | float32 | bfloat16 (autocast); auto: bf16 on CUDA or AMX CPUs
  compile: auto           # auto | true | false: torch.compile the planner (auto: where bf16 is)

loss:                    # MODIPLoss, Eq. (3)
  gamma: 0.99            # [D]
  rollout_coef: 0.99     # [D]
  consistency_coef: 4.0  # [D]
  reward_coef: 0.5       # [D]
  value_coef: 0.1        # [D]
  rho: 0.8               # [D] "gradient reduction"; its reading: the next two keys
  rho_means: kept        # [AFU] kept: rho of V's gradient is kept where I is on (AFU's code) | reduced: Eq. (13) literally
  indicator_vs: target   # [AFU] target: I = 1[V + A < y] (AFU's code) | q: Eq. (14), I = 1[V + A < Q]
  tau: 0.01              # [TD-MPC2] EMA rate of the target networks (the paper gives none)
  policy_coupled_targets: false  # Table 4 ablation

optim:
  lr: 3.0e-4             # [D] Adam
  batch_size: 256        # [D]
  grad_clip: 10.0        # [D]
  sampler: episode       # [TD-MPC2] episode | transition (RLPD): how replay sequences are drawn
  precision: auto        # auto | float32 | bfloat16: autocast of the updates (auto as planner's)
  max_nonfinite: 10      # [ours] consecutive non-finite updates (each skipped) before the run stops

schedule:                # [C] beta(t) online fraction, lambda(t) BC-regulariser weight; values [D]
  beta0: 0.05
  beta_final: 0.5
  beta_steps: 200000
  lambda0: 1.0
  lambda_final: 0.0
  lambda_steps: 200000

offline:
  pretrain: true         # false: world model + critic start from scratch online (ablation)
  model_steps: 100000    # [ours] world model + critic pretraining updates (the paper gives none)
  bc_steps: 100000       # [ours] DP behaviour-cloning updates

online:
  total_steps: 1000000   # [C] env steps of online fine-tuning (Table 1: 10^6)
  frames_per_batch: 1000 # [ours] env steps per collector batch (updates run after each batch)
  num_envs: 1            # [ours] envs stepped in one process, planned for in one batched call
  collector: sync        # sync: collect, then update | async: a worker collects while the learner updates | ray: one Ray actor per env
  ray_address: null      # collector=ray: null starts a local Ray; auto or host:port joins a running cluster
  updates_per_step: 1.0  # [TD-MPC2] gradient updates per env step
  online_capacity: 1000000  # [TD-MPC2] online buffer size

eval:
  every: 50000           # [ours] env steps between evaluations
  episodes: null         # null: the task's eval_episodes
  modes: [policy, planner]
