# @package _global_
# Table 2/3: terminal estimate Q(z, pi(z)) instead of V(z) (the DP is sampled at every
# candidate's terminal latent).
ablation: terminal_q
planner:
  terminal: q
policy:
  condition: latent  # sampled at imagined latents: there is no observation
