# MODIP training configuration (Hydra). Every default, with the source of each value, is in
# torchrl_modip/training/config.py (TrainConfig), registered with Hydra's ConfigStore as
# modip_defaults; the task group (task/<name>) is registered there too, from envs.TASKS.
# This file only composes; each later entry overrides the earlier ones, the command line last.
# Presets shrink sizes and budgets; recipes set the fine-tuning settings for a kind of data;
# ablations switch one part of the method.
defaults:
  - modip_defaults
  - _self_
  - task: hopper
  - preset: quick
  - recipe: default
  - ablation: none
