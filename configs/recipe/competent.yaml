# @package _global_
# Fine-tuning a DP cloned from competent data (D4RL medium/expert, proficient demos); measured on
# hopper-medium (docs/design.md, "Recipes"). Three changes to the preset's settings:
recipe: competent
planner:
  # Every candidate comes from the DP. A world model and critic trained on one policy's data
  # score actions it never took above its own: with the preset's 112 Gaussian candidates of
  # 128 the planner falls within 25 steps (remade hopper-medium: return 1.7 against 1,193.3
  # for the DP alone; docs/history.md "2.2 Why every candidate comes from the DP").
  # With no Gaussian candidates left, iterations after the first rescore the same draws and
  # change nothing: the plan is the weighted mean (or one, per planner.readout) of the K best.
  num_prior_samples: ${planner.num_samples}
  # One draw executed, chosen with weights on each state's normalised scores (TD-MPC2's τ = 0.5
  # on its own scale): the one selection not below the DP alone at online step 0 on hopper- and
  # halfcheetah-medium; App. A's elite mean averages a multimodal DP's draws into an action
  # none of them is, and loses halfcheetah's gait (docs/results.md, "The planner against its
  # prior at step 0").
  readout: sample
  score_norm: true
  temperature: 0.5
schedule:
  # The paper's shares (App. D): half of each batch stays offline. Both ramps span the whole
  # online run (the paper's span 200k of its 10^6 updates), not the first 2k updates as the
  # quick preset's do for random data, after which the DP trained on planner data alone.
  beta0: 0.05
  beta_final: 0.5
  beta_steps: ${online_updates:}
  lambda_steps: ${online_updates:}
