# @package _global_
# The paper's fine-tuning settings as the preset sets them: hybrid planner proposal (DP and
# Gaussian candidates), the preset's beta/lambda schedules.
recipe: default
