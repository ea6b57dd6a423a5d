# @package _global_
# The control for the DP alone: the DP keeps behaviour-cloning the offline data (Eq. (4)) for as
# many updates as MODIP distils, on the same encoder, while the planner collects and the world
# model and critic train as in the full method. Its planner reads MODIP without distillation.
ablation: bc_continued
online:
  policy_target: offline
