# python benchmarks/compare.py grid=benchmarks/grids/hopper-medium.yaml  [mode=report]
# Seeds, budget and evaluation: GridConfig's defaults (benchmarks/compare.py); MODIP's settings below.
task: hopper
dataset: local/hopper/medium-v0
grid_dir: runs/compare/hopper-medium
# Finished runs' results (committed), and the data they are on, recorded (3-5 min) by
#   python -m torchrl_modip.collect task=hopper dataset_id=local/hopper/medium-v0
#   episodes=400 policy=sac:benchmarks/behaviour/hopper-s0-return_1500.pt action_noise=0.1
results_dir: benchmarks/results/hopper-medium
dataset_fingerprint: e6b287d728f1476f
# The kept results were made before optim.policy_step=any became the default (the DP then
# trained on the first step of each slice): pinned so that the grid finishes as it began.
# The kept results ran App. A's selection, recipe=competent's before one normalised elite:
# pinned with it.
modip: [preset=quick, recipe=competent, offline.model_steps=20000, optim.policy_step=first, planner.readout=mean, planner.score_norm=false, planner.temperature=0.01]
# the kept re-reads ran their episodes one after another (evaluate num_envs=1)
reread_num_envs: 1
