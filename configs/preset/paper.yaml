# @package _global_
# Appendix D hyper-parameters, 10^6 online steps. Meant for a GPU machine: add device=cuda.
preset: paper
offline:
  model_steps: 100000
  bc_steps: 100000
online:
  total_steps: 1000000
  updates_per_step: 1.0
eval:
  every: 50000
