# python benchmarks/compare.py grid=benchmarks/grids/halfcheetah-medium.yaml  [mode=report]
# Seeds, budget, evaluation and each method's settings: GridConfig's defaults (benchmarks/compare.py).
task: halfcheetah
dataset: local/halfcheetah/medium-v0
grid_dir: runs/compare/halfcheetah-medium
