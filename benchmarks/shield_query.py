"""Time a shield query: the compiled JAX predictor vs sklearn's predict_proba on the same forest.

Run by hand (not a test):

    .venv/bin/python benchmarks/shield_query.py            # ~3 minutes on 2 cores
    .venv/bin/python benchmarks/shield_query.py --help

For each environment it collects transitions with random actions through `make_vector_env`
(SAME_STEP autoreset, labels from `step_outcome`), fits an `AdaptiveShield` with its default
settings, checks that the two predictors agree within 1e-6, then times each after warm-up and
prints a markdown table of median microseconds per call.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from functools import partial

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from shield import (AdaptiveShield, EnvSpecError, forest_predict, make_vector_env, resolve_env,  # noqa: E402
                    step_outcome)
from shield.runs import run_jax_inline  # noqa: E402

ENVS = ("CartPole-v1", "LunarLander-v3", "InvertedPendulum-v5", "LunarLanderContinuous-v3")


def collect(env_id: str, steps: int, num_envs: int, seed: int):
    """(obs, executed action, unsafe next state) for `steps` random-action transitions."""
    envs = make_vector_env(env_id, num_envs, verbose=False)
    envs.action_space.seed(seed)
    obs, _ = envs.reset(seed=seed)
    all_obs, all_actions, all_unsafe = [], [], []
    for _ in range(steps // num_envs):
        actions = envs.action_space.sample()
        next_obs, _, _, _, infos = envs.step(actions)
        unsafe, _ = step_outcome(infos, num_envs)
        all_obs.append(obs)
        all_actions.append(actions)
        all_unsafe.append(unsafe)
        obs = next_obs
    envs.close()
    return np.concatenate(all_obs), np.concatenate(all_actions), np.concatenate(all_unsafe)


def median_us(fn, reps: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e6


def sklearn_columns(shield: AdaptiveShield, x: np.ndarray) -> np.ndarray:
    """predict_proba mapped to the shield's label columns (0 where a label was never seen)."""
    proba = shield.forest.predict_proba(x)
    classes = [int(c) for c in shield.forest.classes_]
    out = np.zeros((len(x), len(shield.label_columns)))
    for j, label in enumerate(shield.label_columns):
        if label in classes:
            out[:, j] = proba[:, classes.index(label)]
    return out


def bench_env(env_id: str, args) -> tuple[list[dict], dict]:
    steps = args.steps if env_id.startswith("CartPole") else args.other_steps
    t0 = time.perf_counter()
    obs, actions, unsafe = collect(env_id, steps, args.num_envs, args.seed)
    collect_s = time.perf_counter() - t0
    envs = make_vector_env(env_id, 1, verbose=False)
    space = envs.single_action_space
    envs.close()
    if hasattr(space, "n"):
        shield = AdaptiveShield(obs_dim=obs.shape[1], n_actions=int(space.n), seed=args.seed)
    else:
        shield = AdaptiveShield(obs_dim=obs.shape[1], action_dim=int(space.shape[0]), seed=args.seed)
    shield.record(obs, actions, unsafe)
    fit = shield.fit()
    assert fit["fitted"], f"{env_id}: no unsafe transition in {steps} random steps"
    features = shield.features(obs, actions)
    node_cap, depth_cap = fit["node_capacity"], fit["depth_capacity"]
    info = {"env": env_id, "steps": len(obs), "unsafe": int(unsafe.sum()), "collect_s": collect_s,
            "memory": fit["samples"], "fit_s": fit["seconds"], "trees": shield.n_estimators,
            "node_capacity": node_cap, "depth_capacity": depth_cap}

    rng = np.random.default_rng(args.seed)
    rows_out = []
    for rows in args.rows:
        x = features[rng.choice(len(features), rows, replace=False)]
        xj = jnp.asarray(x)
        t0 = time.perf_counter()
        compiled = np.asarray(shield._predict(shield.arrays, xj).block_until_ready())
        compile_s = time.perf_counter() - t0
        err = float(np.abs(compiled - sklearn_columns(shield, x)).max())
        assert err <= 1e-6, f"{env_id}, {rows} rows: compiled predictor differs from sklearn by {err}"
        plain = jax.jit(partial(forest_predict, n_trees=shield.n_estimators, compact=False))
        assert np.array_equal(np.asarray(plain(shield.arrays, xj)), compiled), "plain walk differs"
        # The two walks alternate in rounds, so that load on the machine hits both alike.
        jax_us, plain_us = [], []
        for _ in range(args.rounds):
            jax_us.append(median_us(lambda: shield._predict(shield.arrays, xj).block_until_ready(),
                                    args.reps // args.rounds, 5))
            plain_us.append(median_us(lambda: plain(shield.arrays, xj).block_until_ready(),
                                      args.reps // args.rounds, 5))
        jax_us, plain_us = float(np.median(jax_us)), float(np.median(plain_us))
        sk_us = median_us(lambda: shield.forest.predict_proba(x), args.sklearn_reps, 5)
        rows_out.append({"env": env_id, "rows": rows, "jax_us": jax_us, "plain_us": plain_us, "sk_us": sk_us, "err": err,
                         "first_call_s": compile_s})
    return rows_out, info


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--steps", type=int, default=40_000, help="CartPole-v1 random-action steps to fit on")
    parser.add_argument("--other-steps", type=int, default=20_000,
                        help="random-action steps to fit on for the other environments")
    parser.add_argument("--num-envs", type=int, default=8, help="vector env width for collection")
    parser.add_argument("--rows", type=int, nargs="+", default=[1, 16, 64, 160], help="batch sizes to time")
    parser.add_argument("--reps", type=int, default=300, help="timed calls of the compiled predictor per size")
    parser.add_argument("--rounds", type=int, default=6,
                        help="alternating rounds of the compiled and plain walks (medians of round medians)")
    parser.add_argument("--sklearn-reps", type=int, default=40, help="timed predict_proba calls per size")
    parser.add_argument("--envs", nargs="+", default=list(ENVS), metavar="ENV",
                        help=f"environments, paper ids or their gymnasium successors (default: {' '.join(ENVS)})")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        args.envs = [resolve_env(e, verbose=False).gym_id for e in args.envs]
    except EnvSpecError as e:
        parser.error(str(e))
    run_jax_inline()  # as the training scripts run (PSPO_JAX_ASYNC=1: JAX's default)

    results, infos = [], []
    for env_id in args.envs:
        r, i = bench_env(env_id, args)
        results += r
        infos.append(i)

    print(f"\nshield query, {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"jax {jax.__version__} on {jax.default_backend()}; AdaptiveShield defaults "
          f"(n_estimators=50, memory_cap=20000, n_jobs=2); load average {os.getloadavg()[0]:.1f} "
          f"(timings are inflated when other work shares the cores)\n")
    print("compiled = forest_predict as the scripts call it; plain walk = the same without gathering\n"
          "the lanes still walking (compact=False), measured in alternating rounds; same answers.\n")
    print("| env | rows | compiled (us/call) | plain walk (us/call) | sklearn predict_proba (us/call) "
          "| vs sklearn | max abs diff |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(f"| {r['env']} | {r['rows']} | {r['jax_us']:.0f} | {r['plain_us']:.0f} | {r['sk_us']:.0f} | "
              f"{r['sk_us'] / r['jax_us']:.1f}x | {r['err']:.1e} |")
    print()
    print("| env | random steps | unsafe | memory rows | fit (s) | node / depth capacity |")
    print("|---|---:|---:|---:|---:|---:|")
    for i in infos:
        print(f"| {i['env']} | {i['steps']} | {i['unsafe']} | {i['memory']} | {i['fit_s']:.2f} | "
              f"{i['node_capacity']} / {i['depth_capacity']} |")
    first = ", ".join(f"{r['env']} {r['rows']}: {r['first_call_s']:.2f}" for r in results)
    print(f"\nfirst (compiling) call, s: {first}")


if __name__ == "__main__":
    main()
