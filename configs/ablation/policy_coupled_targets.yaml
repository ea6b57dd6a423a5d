# @package _global_
# Table 4: policy-coupled TD targets r + gamma (1 - d) Qbar(z', pi(z')) instead of Eq. (9).
ablation: policy_coupled_targets
loss:
  policy_coupled_targets: true
policy:
  condition: latent  # sampled at the loss's target latents
