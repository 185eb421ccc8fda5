"""One run of the grid, for a wandb sweep agent: maps `--algo` to its script and flags.

    wandb sweep benchmarks/sweep_table2.yaml        # once; prints the sweep id
    wandb agent ENTITY/PROJECT/SWEEP_ID             # on every machine, from the repository root
    python benchmarks/sweep_entry.py --algo ppo --env-id CartPole-v1 --seed 3 --no-track    # by hand

The agent passes `--algo=pspo --env_id=CartPole-v1 --seed=1`; the run goes where and as benchmarks/run_grid.py would
run it, with `--track` (to the agent's wandb run). `sac` on a discrete env has no script: that point logs an empty
wandb run marked `skipped` and exits 0. Report on the union of all machines' roots (docs/usage.md, "On many machines").
"""

import argparse
import os
import shlex
import sys

from run_grid import ALGOS, LOG, GridError, Runner, env_spec, log_invocation, plan


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algo", required=True, choices=sorted(ALGOS))
    p.add_argument("--env-id", "--env_id", dest="env_id", required=True)
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--epsilon", help="a PSPO variant: --epsilon X (cell pspo_epsX)")
    p.add_argument("--epochs", type=int, help="default: the Table 2 budget of the env")
    p.add_argument("--steps-per-epoch", "--steps_per_epoch", dest="steps_per_epoch", type=int)
    p.add_argument("--root", default="results/runs", help="default: results/runs")
    p.add_argument("--no-track", "--no_track", dest="track", action="store_false", help="do not log to wandb")
    args = p.parse_args(argv)
    try:
        variants = [("--epsilon", args.epsilon)] if args.epsilon is not None else ()
        jobs = plan(algos=[args.algo], envs=[args.env_id], seeds=[args.seed], variants=variants,
                    epochs=args.epochs, steps_per_epoch=args.steps_per_epoch)
    except GridError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not jobs:  # plan() accepted the env, so env_spec cannot fail here
        kind = "discrete" if env_spec(args.env_id).discrete else "continuous"
        message = f"skipped: {args.algo} has no {kind}-action script"
        print(message, file=sys.stderr)
        if args.track and os.environ.get("WANDB_SWEEP_ID"):
            import wandb  # a finished (empty) run, so the sweep does not wait for this grid point

            run = wandb.init(config=vars(args))
            run.summary["skipped"] = message
            run.finish()
        return 0
    root = os.path.abspath(args.root)
    log_invocation(root, jobs, argv, script=__file__)
    print(f"{jobs[0].name} under {root}", file=sys.stderr)
    rc = Runner(jobs, root, workers=1, track=args.track, progress=False).run()
    log = os.path.join(jobs[0].seed_dir(root), LOG)
    print(f"log: {log}; command: {shlex.join(['python', 'benchmarks/sweep_entry.py', *argv])}", file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
