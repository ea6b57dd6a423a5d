# python benchmarks/compare.py grid=benchmarks/grids/lift-scripted5.yaml  [mode=report]
# The Lift grid again, with the DP trained on every step of the demos (optim.policy_step=any, the
# default): on the 10 demos of lift-scripted.yaml its BC reads 0.78 over 50 episodes, above the
# 20-60 % band this comparison targets, so this grid is on 5 (docs/design.md "Every step of an
# episode trains the DP"). Seeds and evaluation: GridConfig's defaults (benchmarks/compare.py).
task: lift
dataset: datasets/lift_scripted5.hdf5
grid_dir: runs/compare/lift-scripted5
# python -m torchrl_modip.data.scripted_lift out=datasets/lift_scripted5.hdf5 demos=5 seed=0
#   successful_only=true  (155 transitions, deterministic: it prints this fingerprint)
results_dir: benchmarks/results/lift-scripted5
dataset_fingerprint: b0f8f6289657fc6a
# lift-scripted.yaml's budget and settings, but for the policy step.
total_steps: 5000
eval_every: 2500
# The kept results ran App. A's selection, recipe=competent's before one normalised elite:
# pinned with it.
modip: [preset=quick, recipe=competent, planner.readout=mean, planner.score_norm=false, planner.temperature=0.01]
# finished as it began: RLPD at UTD 5 with 0/1 rewards and 2x256 critics (its runs are kept)
rlpd: [utd=5, warmup=1000, reward_offset=0, "critic_hidden=[256,256]"]
# the kept re-reads ran their episodes one after another (evaluate num_envs=1)
reread_num_envs: 1
