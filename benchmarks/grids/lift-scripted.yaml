# python benchmarks/compare.py grid=benchmarks/grids/lift-scripted.yaml  [mode=report]
# Seeds, budget, evaluation and each method's settings: GridConfig's defaults (benchmarks/compare.py).
task: lift
dataset: datasets/lift_scripted10.hdf5
grid_dir: runs/compare/lift-scripted
