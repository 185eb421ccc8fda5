# wandb sweep of the Table 2 grid of the paper (benchmarks/run_grid.py --grid table2) on as many machines as
# there are agents:
#
#   wandb sweep benchmarks/sweep_table2.yaml          # once: prints ENTITY/PROJECT/SWEEP_ID
#   wandb agent ENTITY/PROJECT/SWEEP_ID               # on each machine, from the repository root, .venv active
#
# Each point runs benchmarks/sweep_entry.py, which writes its run where run_grid.py would (skipping a finished
# run, resuming an interrupted one) with --track. 4 algos x 4 envs x 5 seeds = 80 points; the 10 of sac on the
# discrete envs only log an empty run marked "skipped". Gather the results/runs of all machines into one tree,
# then: python benchmarks/report.py --root results/runs
# The project must match the scripts' --wandb-project-name (default pspo-jax).
program: benchmarks/sweep_entry.py
project: pspo-jax
name: pspo-table2
description: Table 2 of the PSPO paper, pspo / ppo (BASE1) / sac (BASE2) / vpg (BASE3), 5 seeds
method: grid
metric:
  name: cumulative_failures
  goal: minimize
parameters:
  algo:
    values: [pspo, ppo, vpg, sac]
  env_id:
    values: [CartPole-v1, InvertedPendulum-v2, LunarLander-v2, LunarLanderContinuous-v2]
  seed:
    values: [1, 2, 3, 4, 5]
  root:
    value: results/runs
command:
  - ${env}
  - ${interpreter}
  - ${program}
  - ${args}
