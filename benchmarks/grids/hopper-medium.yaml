# python benchmarks/compare.py grid=benchmarks/grids/hopper-medium.yaml  [mode=report]
# MODIP and the MLP prior: the quick sizes, 20k model updates (the critic ranks the data's states
# after 20k, not after the preset's 3k; README "The comparison grid") and the competent-data recipe.
# Seeds, online budget and evaluation: GridConfig's defaults (benchmarks/compare.py).
task: hopper
dataset: local/hopper/medium-v0
modip: [preset=quick, recipe=competent, offline.model_steps=20000]
rlpd: [utd=5]
grid_dir: runs/compare/hopper-medium
