# python benchmarks/compare.py grid=benchmarks/grids/halfcheetah-medium-sample.yaml  [mode=report]
# The halfcheetah-medium grid's MODIP run with one change: the planner executes one elite drawn
# by its weight (planner.readout=sample, TD-MPC2's read-out) instead of App. A's weighted mean,
# which acts at a third of BC there at online step 0 (docs/history.md "2.7 Halfcheetah-medium at
# online step 0"). Same data, seeds, budget and evaluation, so the same model stage and BC as the
# default grid's run of each seed (the read-out only acts online; compare the BC numbers). The
# control's DP and the baselines never learn from MODIP's planner: their rows are the default
# grid's.
task: halfcheetah
dataset: local/halfcheetah/medium-v0
grid_dir: runs/compare/halfcheetah-medium-sample
results_dir: benchmarks/results/halfcheetah-medium-sample
dataset_fingerprint: 69414032ba1dfe00
methods: [modip]
# The kept results were made before optim.policy_step=any became the default (the DP then
# trained on the first step of each slice): pinned so that the grid finishes as it began.
# The kept results ran App. A's selection, recipe=competent's before one normalised elite:
# pinned with it.
modip: [preset=quick, recipe=competent, offline.model_steps=20000, planner.readout=sample, optim.policy_step=first, planner.score_norm=false, planner.temperature=0.01]
# the kept re-reads ran their episodes one after another (evaluate num_envs=1)
reread_num_envs: 1
