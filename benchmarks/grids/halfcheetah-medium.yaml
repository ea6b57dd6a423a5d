# python benchmarks/compare.py grid=benchmarks/grids/halfcheetah-medium.yaml  [mode=report]
# Seeds, budget, evaluation and each method's settings: GridConfig's defaults (benchmarks/compare.py).
task: halfcheetah
dataset: local/halfcheetah/medium-v0
grid_dir: runs/compare/halfcheetah-medium
# Finished runs' results (committed), and the data they are on, recorded (3-5 min) by
#   python -m torchrl_modip.collect task=halfcheetah dataset_id=local/halfcheetah/medium-v0
#   episodes=200 policy=sac:benchmarks/behaviour/halfcheetah-s0-return_4500.pt action_noise=0.1
results_dir: benchmarks/results/halfcheetah-medium
dataset_fingerprint: 69414032ba1dfe00
