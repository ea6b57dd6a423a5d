# python benchmarks/compare.py grid=benchmarks/grids/halfcheetah-medium.yaml  [mode=report]
# Seeds, budget and evaluation: GridConfig's defaults (benchmarks/compare.py); MODIP's settings below.
task: halfcheetah
dataset: local/halfcheetah/medium-v0
grid_dir: runs/compare/halfcheetah-medium
# Finished runs' results (committed), and the data they are on, recorded (3-5 min) by
#   python -m torchrl_modip.collect task=halfcheetah dataset_id=local/halfcheetah/medium-v0
#   episodes=200 policy=sac:benchmarks/behaviour/halfcheetah-s0-return_4500.pt action_noise=0.1
results_dir: benchmarks/results/halfcheetah-medium
dataset_fingerprint: 69414032ba1dfe00
# The kept results were made before optim.policy_step=any became the default (the DP then
# trained on the first step of each slice): pinned so that the grid finishes as it began.
# The kept results ran App. A's selection, recipe=competent's before one normalised elite:
# pinned with it.
modip: [preset=quick, recipe=competent, offline.model_steps=20000, optim.policy_step=first, planner.readout=mean, planner.score_norm=false, planner.temperature=0.01]
# the kept re-reads ran their episodes one after another (evaluate num_envs=1)
reread_num_envs: 1
