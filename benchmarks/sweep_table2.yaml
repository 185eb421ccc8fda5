# wandb sweep running the Table 2 grid of the paper (benchmarks/run_grid.py --grid table2) on as many
# machines as there are agents:
#
#   wandb sweep benchmarks/sweep_table2.yaml          # once: prints ENTITY/PROJECT/SWEEP_ID
#   wandb agent ENTITY/PROJECT/SWEEP_ID               # on each machine, from the repository root,
#                                                     # with the project's .venv active
#
# Each grid point runs `python benchmarks/sweep_entry.py --algo=... --env_id=... --seed=...`, which
# maps the algorithm to its script and flags and writes the run directory where run_grid.py would
# (results/runs/<env>/<cell>/seed<k>/, skipping a finished run and resuming an interrupted one),
# with --track so the metrics go to this sweep. 4 algos x 4 envs x 5 seeds = 80 points, of which the
# 10 of sac on the discrete envs only log an empty run marked "skipped" (SAC has no discrete
# version). Gather the results/runs of all machines into one tree, then:
#   python benchmarks/report.py --root results/runs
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
