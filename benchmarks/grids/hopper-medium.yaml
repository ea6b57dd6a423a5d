# python benchmarks/compare.py grid=benchmarks/grids/hopper-medium.yaml  [mode=report]
# Seeds, budget, evaluation and each method's settings: GridConfig's defaults (benchmarks/compare.py).
task: hopper
dataset: local/hopper/medium-v0
grid_dir: runs/compare/hopper-medium
# Finished runs' results (committed), and the data they are on, recorded (3-5 min) by
#   python -m torchrl_modip.collect task=hopper dataset_id=local/hopper/medium-v0
#   episodes=400 policy=sac:benchmarks/behaviour/hopper-s0-return_1500.pt action_noise=0.1
results_dir: benchmarks/results/hopper-medium
dataset_fingerprint: e6b287d728f1476f
