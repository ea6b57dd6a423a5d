# python benchmarks/compare.py grid=benchmarks/grids/lift-scripted.yaml  [mode=report]
# Seeds and evaluation: GridConfig's defaults (benchmarks/compare.py); the rest is set here.
task: lift
dataset: datasets/lift_scripted10.hdf5
grid_dir: runs/compare/lift-scripted
# Finished runs' results (committed) and the data they are on: the scripted_lift command of
# docs/results.md prints this fingerprint (its recording is deterministic).
results_dir: benchmarks/results/lift-scripted
dataset_fingerprint: 07d6e5fcf625ae98
# 5k online env steps (20k are for the dense tasks): 3 seeds of every method take about 4
# run-hours on CPU (docs/history.md "4. The 10-demo Lift grid"). Demos succeed in 25-45 steps.
total_steps: 5000
eval_every: 2500
# The preset's own 3k model updates (hopper's 20k were for a critic on 2*10^5 transitions; these
# demos hold 310): the 10-demo BC rate was chosen with this pretraining (docs/history.md
# "1.1 The DP ignored its condition").
# The kept results were made before optim.policy_step=any became the default (the DP then
# trained on the first step of each slice): pinned so that the grid finishes as it began.
# The kept results ran App. A's selection, recipe=competent's before one normalised elite:
# pinned with it.
modip: [preset=quick, recipe=competent, optim.policy_step=first, planner.readout=mean, planner.score_norm=false, planner.temperature=0.01]
# RLPD's 5k random warm-up would be the whole budget; 1k leaves it 4k steps of its own policy.
# finished as it began: RLPD at UTD 5 with 0/1 rewards and 2x256 critics (its runs are kept)
rlpd: [utd=5, warmup=1000, reward_offset=0, "critic_hidden=[256,256]"]
# the kept re-reads ran their episodes one after another (evaluate num_envs=1)
reread_num_envs: 1
