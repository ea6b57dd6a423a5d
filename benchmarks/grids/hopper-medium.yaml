# python benchmarks/compare.py grid=benchmarks/grids/hopper-medium.yaml  [mode=report]
# Seeds, budget, evaluation and each method's settings: GridConfig's defaults (benchmarks/compare.py).
task: hopper
dataset: local/hopper/medium-v0
grid_dir: runs/compare/hopper-medium
