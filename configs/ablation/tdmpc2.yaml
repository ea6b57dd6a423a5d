# @package _global_
# Table 1's TD-MPC2, from the same pretraining as MODIP: a Gaussian MLP prior of single actions
# (TD-MPC2's policy; the planner samples it again at every imagined latent), behaviour-cloned
# offline like the DP; online the planner acts with the Q terminal Q(z_H, pi(z_H)) (Eq. (1)),
# the critic learns from policy-coupled targets, and the prior learns TD-MPC2's objective
# (max Q with its entropy bonus and Q scale) instead of distilling the planner (Eq. (5)).
ablation: tdmpc2
policy:
  kind: gaussian
  condition: latent  # sampled at imagined latents: there is no observation
  chunk: 1
planner:
  terminal: q
loss:
  policy_coupled_targets: true
online:
  policy_target: tdmpc2
