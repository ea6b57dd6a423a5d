# @package _global_
# Table 2: the planner's prior is a Gaussian MLP actor instead of the diffusion policy.
ablation: prior_mlp
policy:
  kind: gaussian
