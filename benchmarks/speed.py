"""Speed of PSPO against its limits and its targets (issues 7 and 17), on the four paper environments.

Run by hand, never part of the tests:

    .venv/bin/python benchmarks/speed.py                        # all four envs, 4 measured epochs
    .venv/bin/python benchmarks/speed.py --envs CartPole-v1 --quick  # a smoke test (1 measured epoch)
    .venv/bin/python benchmarks/speed.py --table2-runs          # + the fit share of whole runs made here
    .venv/bin/python benchmarks/speed.py --table2-runs --vs-others  # + 100k CartPole steps against SB3 and SBX
    .venv/bin/python benchmarks/speed.py --run-dir runs/<a Table 2 run> --run-dir ...  # + fit share of those

It prints a markdown report and writes it to --out (default benchmarks/SPEED.md):

1. the limit: random actions (a seeded numpy rng) through the scripts' own vector env and safety wrapper
   (`make_vector_env`, default num_envs), env steps per second, median of a few repeats;
2. training speed: each script as a subprocess for 1 warm-up + M measured epochs, back to back: PSPO
   (defaults), shield only (`--no-aux`), the PPO ablation BASE1 (`--no-shield --no-aux`); where the Table 1
   epsilon is 1.0 (never blocks) PSPO with `--epsilon 0.85` too, and the PSPO run whose shield blocks with
   `--shield-memory 5000`. Medians over the measured epochs of metrics.csv's sps (compile excluded), collect
   and update seconds;
3. shield query: the compiled JAX predictor against sklearn's predict_proba on the same forest (the
   scripts' default shield, fitted on random-action data filling its memory), answers compared;
4. shield refit: seconds per fit at the memory cap and with smaller safe reservoirs (--fit-memories), and
   the share of a whole run's wall time spent fitting: of runs it makes (--table2-runs: PSPO's defaults at
   the Table 2 budget where the shield blocks, and the README's LunarLanderContinuous command) or --run-dir;
5. the paper's full CartPole experiment, `python pspo_discrete.py` (100 x 4000 steps as by default), process
   wall time from start to exit, with an empty JAX compilation cache, then warm (--no-full-run skips it);
6. process start to the first env step of the user commands (warm cache); --vs-others: 100k shielded CartPole
   steps against SB3 and SBX default PPO (4 envs), in a virtual environment built from pinned versions;

then checks the issues' targets (met / missed; for a missed one, where the measured time went). Timings on a
shared machine are inflated: the header records the load average before and after.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import datetime
import glob
import importlib.util
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from functools import partial

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from shield import AdaptiveShield, forest_predict, make_vector_env, resolve_env, step_outcome  # noqa: E402
from shield.runs import (ArgumentError, check_output_dir, check_output_file, package_versions,  # noqa: E402
                         run_jax_inline)

PAPER_ENVS = ("CartPole-v1", "LunarLander-v2", "InvertedPendulum-v2", "LunarLanderContinuous-v2")
WARMUP_EPOCHS = 1
EXTRA_EPSILON = 0.85  # measured as well where the Table 1 epsilon (1.0) never blocks
SMALL_MEMORY = 5000  # PSPO with this --shield-memory (safe reservoir) measured beside the defaults
COMMON_FLAGS = ("--eval-every", "0", "--quiet", "--checkpoint-every", "0")

# Targets of issue 7.
TARGET_PSPO_OVER_PPO = 0.70
TARGET_CARTPOLE_PPO_SPS = 15_000
TARGET_CARTPOLE_PSPO_SPS = 10_000
TARGET_LLC_PSPO_SPS = 4_000
TARGET_COLLECT_OVER_LIMIT = 0.25
COLLECT_TARGET_ENVS = ("LunarLander-v3", "LunarLanderContinuous-v3", "InvertedPendulum-v5")
TARGET_FIT_SHARE = 0.10
TARGET_QUERY_SPEEDUP = 20.0
TARGET_FULL_CARTPOLE_S = 60.0
TARGET_FIRST_STEP_S, TARGET_VS_OTHERS = 2.0, 4.0  # issue 17's (and the fit share and PSPO / PPO ratios above)
USER_EPSILON = {"LunarLanderContinuous-v3": 0.85}  # the README's user command: its whole run's fit share too
OURS_100K = ("pspo_discrete.py", "--epsilon", "0.6", "--epochs", "25", "--quiet")  # 100k CartPole steps, shield on
FIRST_STEP_RUNS = (("pspo_discrete.py", "--epsilon", "0.6"),
                   ("pspo_continuous.py", "--env-id", "LunarLanderContinuous-v2", "--epsilon", "0.85"))
# What users pick instead, in a virtual environment of its own (never the project's): default PPO, 4 envs.
OTHERS_PINS = ("torch==2.13.0+cpu", "stable-baselines3==2.9.2", "sbx-rl==0.28.0", "gymnasium==1.4.0", "numpy==2.4.6",
               "jax==0.10.2", "jaxlib==0.10.2", "ml_dtypes==0.6.0")
OTHERS_LEARN = ("import sys; from stable_baselines3.common.env_util import make_vec_env; "
                "PPO = __import__(sys.argv[1]).PPO; "
                "PPO('MlpPolicy', make_vec_env('CartPole-v1', n_envs=4, seed=1), seed=1).learn(100_000)")
OTHERS = (("Stable-Baselines3 PPO", "stable_baselines3"), ("SBX PPO", "sbx"))
# Process start to the first env step: the script runs until its vector env's first step, then exits.
FIRST_STEP_PROBE = ("import os, sys; sys.argv = sys.argv[1:]; sys.path.insert(0, os.getcwd()); import shield.envs as E; "
                    "E.SafeVectorEnv.step = lambda self, a: (print('FIRST STEP', flush=True), os._exit(0)); "
                    "import runpy; runpy.run_path(sys.argv[0], run_name='__main__')")


def log(msg: str) -> None:
    print(f"[speed {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def fmt(x, spec=",.0f", none="n/a"):
    return none if x is None else format(x, spec)


# -- the scripts' defaults ------------------------------------------------------------------------
_ARGS_CACHE: dict = {}


def script_for(spec) -> str:
    return "pspo_discrete.py" if spec.discrete else "pspo_continuous.py"


def script_defaults(script: str):
    """The script's Args dataclass defaults (num_envs, steps_per_epoch, shield_trees, ...), read by
    importing the script (its main() is behind `if __name__ == "__main__"`)."""
    if script not in _ARGS_CACHE:
        path = os.path.join(REPO, script)
        mod_spec = importlib.util.spec_from_file_location(f"_speed_{script[:-3]}", path)
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules[mod_spec.name] = module  # dataclasses look their module up while building Args
        mod_spec.loader.exec_module(module)
        _ARGS_CACHE[script] = module.Args()
    return _ARGS_CACHE[script]


# -- 1. the random-action limit ---------------------------------------------------------------------
def random_actions(space, rng, n):
    if hasattr(space, "n"):
        return rng.integers(0, int(space.n), size=n)
    return rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(space.dtype)


def random_limit(gym_id: str, num_envs: int, env_steps: int, repeats: int, seed: int) -> dict:
    """Env steps per second with random actions through make_vector_env (the safety wrapper
    included), median over `repeats` timed runs of `env_steps` env steps after a short warm-up."""
    envs = make_vector_env(gym_id, num_envs, verbose=False)
    space = envs.single_action_space
    vec_steps = max(1, env_steps // num_envs)
    rates = []
    for r in range(repeats + 1):  # r == 0: warm-up
        rng = np.random.default_rng(seed + r)
        envs.reset(seed=seed + r)
        actions = [random_actions(space, rng, num_envs) for _ in range(vec_steps if r else 20)]
        start = time.perf_counter()
        for a in actions:
            envs.step(a)
        elapsed = time.perf_counter() - start
        if r:
            rates.append(len(actions) * num_envs / elapsed)
    envs.close()
    return {"sps": median(rates), "all": rates, "env_steps": vec_steps * num_envs, "repeats": repeats}


# -- 2. the scripts' training speed --------------------------------------------------------------
def variants(spec) -> list[tuple[str, str, tuple[str, ...]]]:
    """(key, label, extra flags), run back to back in this order."""
    out = [("pspo", f"PSPO (defaults, Table 1 epsilon {spec.epsilon:g})", ())]
    eps = ()
    if spec.epsilon >= 1.0:
        eps = ("--epsilon", str(EXTRA_EPSILON))
        out.append(("pspo_eps", f"PSPO --epsilon {EXTRA_EPSILON}", eps))
    # The same active shield with a smaller safe reservoir (a semantic change: another forest).
    out.append(("pspo_mem", f"PSPO {' '.join(eps + ('--shield-memory', str(SMALL_MEMORY)))}",
                eps + ("--shield-memory", str(SMALL_MEMORY))))
    out += [("shield_only", "shield only (--no-aux)", ("--no-aux",)),
            ("ppo", "PPO ablation / BASE1 (--no-shield --no-aux)", ("--no-shield", "--no-aux"))]
    return out


def run_dir_context(keep_dir: str | None, prefix: str):
    """A fresh run directory: temporary (removed afterwards), or kept under `keep_dir`."""
    if keep_dir is None:
        return tempfile.TemporaryDirectory(prefix=f"pspo_{prefix}_")
    os.makedirs(keep_dir, exist_ok=True)
    return contextlib.nullcontext(tempfile.mkdtemp(prefix=f"{prefix}_", dir=keep_dir))


def run_training(cmd: list[str], timeout: float) -> tuple[object, str]:
    """Run a training command from the repository root: (exit code, or why it timed out; its stderr)."""
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
        return proc.returncode, proc.stderr
    except subprocess.TimeoutExpired as e:
        err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        return f"timeout after {timeout:.0f} s", err


def last_line(text: str | None) -> str:
    """The last non-blank line of a process's stderr (its error message), at most 200 characters."""
    lines = [line for line in (text or "").strip().splitlines() if line.strip()]
    return lines[-1][:200] if lines else ""


def run_script(script: str, env_arg: str, flags: tuple[str, ...], epochs: int, measured: int, timeout: float,
               keep_dir: str | None = None) -> dict:
    """Run one training script for `epochs` epochs and summarise the last `measured` rows of its metrics.csv.
    The run directory goes to a temporary folder, or under `keep_dir` when given."""
    with run_dir_context(keep_dir, "run") as out_dir:
        cmd = [sys.executable, script, "--env-id", env_arg, "--epochs", str(epochs), *COMMON_FLAGS,
               "--output-dir", out_dir, *flags]
        shown = shlex.join(["python", script, "--env-id", env_arg, "--epochs", str(epochs), *COMMON_FLAGS, *flags])
        start = time.perf_counter()
        rc, err = run_training(cmd, timeout)
        process_s = time.perf_counter() - start
        result = {"command": shown, "process_seconds": process_s, "rc": rc, "output_dir": out_dir}
        paths = glob.glob(os.path.join(out_dir, "*", "metrics.csv"))
        rows = []
        if paths:
            with open(paths[0], newline="") as f:
                rows = list(csv.DictReader(f))
    if rc != 0 or len(rows) < epochs:
        result["error"] = f"rc={rc}, {len(rows)} of {epochs} epochs; {last_line(err)}"
        return result
    num = lambda r, k: float(r[k]) if r.get(k) not in (None, "") else None
    meas = rows[-measured:]
    steps = [num(r, "global_step") for r in rows]
    steps_per_epoch = steps[0] if steps else None
    collect = [num(r, "collect_seconds") for r in meas]
    fit = [num(r, "shield_fit_seconds") or 0.0 for r in meas]
    result.update({
        "epochs": len(rows), "measured": len(meas), "steps_per_epoch": steps_per_epoch,
        "sps": median(num(r, "sps") for r in meas),
        # The same with the refits taken out too: the per-step cost alone (sps already excludes compile).
        "sps_no_fit": median(steps_per_epoch / t for t in (
            steps_per_epoch / num(r, "sps") - (num(r, "shield_fit_seconds") or 0.0) for r in meas if num(r, "sps"))
            if t > 0),
        "collect_s": median(collect),
        "update_s": median(num(r, "update_seconds") for r in meas),
        "collect_sps": median(steps_per_epoch / c for c in collect if c),
        "collect_sps_no_fit": median(steps_per_epoch / (c - f) for c, f in zip(collect, fit) if c and c > f),
        "compile_total_s": sum(num(r, "compile_seconds") or 0.0 for r in rows),
        "compile_measured_s": sum(num(r, "compile_seconds") or 0.0 for r in meas),
        "fit_measured_s": sum(fit),
        "fits": int(num(rows[-1], "shield_fits") or 0),
        "blocked_measured": int(sum(num(r, "blocked_candidates") or 0 for r in meas)),
        "wall_time": num(rows[-1], "wall_time"),
    })
    return result


# -- 3 and 4. shield query and refit -------------------------------------------------------------
def sklearn_columns(shield: AdaptiveShield, x: np.ndarray) -> np.ndarray:
    """predict_proba mapped to the shield's label columns (0 where a label was never seen)."""
    proba = shield.forest.predict_proba(x)
    classes = [int(c) for c in shield.forest.classes_]
    out = np.zeros((len(x), len(shield.label_columns)))
    for j, label in enumerate(shield.label_columns):
        if label in classes:
            out[:, j] = proba[:, classes.index(label)]
    return out


def median_us(fn, reps: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e6


def fill_shield(spec, defaults, seed: int, max_steps: int) -> tuple[AdaptiveShield, dict]:
    """An AdaptiveShield with the script's defaults, fed random-action transitions through the
    scripts' vector env until its safe reservoir is full (and it holds an unsafe sample)."""
    E = defaults.num_envs
    envs = make_vector_env(spec.gym_id, E, verbose=False)
    space = envs.single_action_space
    obs_dim = envs.single_observation_space.shape[0]
    kind = {"n_actions": int(space.n)} if spec.discrete else {"action_dim": int(space.shape[0])}
    shield = AdaptiveShield(obs_dim, **kind, epsilon=spec.epsilon, n_estimators=defaults.shield_trees,
                            memory_cap=defaults.shield_memory, seed=seed, max_depth=defaults.shield_max_depth,
                            feature_names=list(spec.obs_names))
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)
    steps, start = 0, time.perf_counter()
    while (shield.n_safe < shield.memory_cap or shield.n_unsafe == 0) and steps < max_steps:
        actions = random_actions(space, rng, E)
        next_obs, _, _, _, info = envs.step(actions)
        unsafe, _ = step_outcome(info, E)
        shield.record(obs, actions, unsafe)
        obs, steps = next_obs, steps + E
    envs.close()
    return shield, {"random_steps": steps, "collect_s": time.perf_counter() - start,
                    "low": getattr(space, "low", None), "high": getattr(space, "high", None)}


def smaller_memory(shield: AdaptiveShield, safe_rows: int) -> AdaptiveShield:
    """A copy of `shield` whose safe reservoir holds `safe_rows` of its rows (every unsafe one kept):
    the shield a run with `--shield-memory safe_rows` would fit on the same stream. The slots of a
    uniform reservoir are exchangeable, so its first rows are a uniform sample of it."""
    small = copy.deepcopy(shield)
    small.memory_cap = small._safe_seen = min(safe_rows, shield.n_safe)
    small._safe_x = small._safe_x[: small.memory_cap].copy()
    return small


def bench_shield(spec, defaults, seed: int, fit_repeats: int, reps: int, sklearn_reps: int,
                 fit_memories=()) -> dict:
    shield, info = fill_shield(spec, defaults, seed, max_steps=50 * defaults.shield_memory)
    out = {"random_steps": info["random_steps"], "safe": shield.n_safe, "unsafe": shield.n_unsafe,
           "memory_cap": shield.memory_cap, "trees": shield.n_estimators, "queries": [], "fit_s": []}
    if shield.n_unsafe == 0:
        out["error"] = f"no unsafe transition in {info['random_steps']} random steps"
        return out
    for _ in range(fit_repeats):  # 4. refit at the memory cap
        fit = shield.fit()
        out["fit_s"].append(fit["seconds"])
    out["fit_median_s"] = median(out["fit_s"])
    out["fit_at"] = {}  # the same fit with a smaller safe reservoir: what --shield-memory would buy
    for m in sorted(m for m in fit_memories if m < shield.n_safe):
        small = smaller_memory(shield, m)
        out["fit_at"][m] = median([small.fit()["seconds"] for _ in range(fit_repeats)])
    out["node_capacity"], out["depth_capacity"] = fit["node_capacity"], fit["depth_capacity"]

    predict = jax.jit(partial(forest_predict, n_trees=shield.n_estimators))
    rng = np.random.default_rng(seed + 1)
    x_mem, _ = shield.memory()
    E = defaults.num_envs
    obs_rows = x_mem[rng.choice(len(x_mem), E, replace=False), : shield.obs_dim]
    if spec.discrete:
        batches = [(f"num_envs = {E} observations (every step)", obs_rows)]
    else:
        K = defaults.n_max_samp
        space_low, space_high = info["low"], info["high"]
        first = shield.features(obs_rows, rng.uniform(space_low, space_high, size=(E, shield.action_dim)))
        all_obs = np.repeat(obs_rows, K, axis=0)
        every = shield.features(all_obs, rng.uniform(space_low, space_high, size=(E * K, shield.action_dim)))
        batches = [(f"num_envs = {E}, first candidate (every step)", first),
                    (f"num_envs x n_max_samp = {E * K}, all candidates", every)]
    for label, x in batches:
        x = np.ascontiguousarray(x, np.float32)
        xj = jnp.asarray(x)
        compiled = np.asarray(predict(shield.arrays, xj).block_until_ready())
        err = float(np.abs(compiled - sklearn_columns(shield, x)).max())
        jax_us = median_us(lambda: predict(shield.arrays, xj).block_until_ready(), reps, 20)
        sk_us = median_us(lambda: shield.forest.predict_proba(x), sklearn_reps, 3)
        out["queries"].append({"batch": label, "rows": len(x), "jax_us": jax_us, "sk_us": sk_us,
                               "speedup": sk_us / jax_us, "err": err})
    return out


def fit_share(run_dir: str) -> list[dict]:
    """sum(shield_fit_seconds) / last wall_time of each metrics.csv in (or under) run_dir."""
    if os.path.isfile(os.path.join(run_dir, "metrics.csv")):
        paths = [os.path.join(run_dir, "metrics.csv")]
    else:
        paths = sorted(glob.glob(os.path.join(run_dir, "**", "metrics.csv"), recursive=True))
    if not paths:
        return [{"path": run_dir, "error": "no metrics.csv in or under it"}]
    out = []
    for path in paths:
        d = os.path.dirname(path)
        try:
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            config = {}
            if os.path.isfile(os.path.join(d, "config.json")):
                with open(os.path.join(d, "config.json")) as f:
                    config = json.load(f)
            if not rows or "shield_fit_seconds" not in rows[0]:
                out.append({"path": d, "error": "no shield_fit_seconds column (not a PSPO run)"})
                continue
            fit = sum(float(r["shield_fit_seconds"] or 0.0) for r in rows)
            wall = float(rows[-1]["wall_time"])
            fits = int(float(rows[-1]["shield_fits"])) if rows[-1].get("shield_fits") else None  # older runs: none
            flags = [("no shield" if config.get("shield") is False else None),
                     ("no aux" if config.get("aux") is False else None)]
            env = config.get("gym_id") or config.get("env_id", "?")
            try:
                spec = resolve_env(env, verbose=False)
                budget = spec.epochs
                defaults = script_defaults(script_for(spec))
                # Shield settings other than the script's defaults change what a fit costs.
                flags += [f"--{name.replace('_', '-')} {config[name]}" for name in ("shield_memory", "shield_trees")
                          if name in config and config[name] != getattr(defaults, name)]
            except ValueError:
                budget = None
            # A Table 2 run: the env's whole Table 2 budget at 4000 steps per epoch, every epoch logged.
            table2 = (budget is not None and len(rows) == budget and config.get("steps_per_epoch", 4000) == 4000)
            out.append({"path": d, "env": env, "table2": table2, "table2_budget": budget,
                        "epochs": len(rows), "budget": config.get("epochs"), "epsilon": config.get("epsilon"),
                        "flags": ", ".join(f for f in flags if f), "fit_s": fit, "wall_s": wall, "fits": fits,
                        "share": fit / wall if wall > 0 else None})
        except (OSError, ValueError, KeyError) as e:
            out.append({"path": d, "error": f"{type(e).__name__}: {e}"})
    return out


# -- report ---------------------------------------------------------------------------------------
def free_policy_bound(limit_sps, update_s, steps_per_epoch):
    """Steps/s a run would reach if choosing actions cost nothing: an epoch's env steps at the
    random-action limit, then its update. What no change to the per-step code can beat."""
    if not (limit_sps and update_s is not None and steps_per_epoch):
        return None
    return steps_per_epoch / (steps_per_epoch / limit_sps + update_s)


def table2_runs(env_specs, timeout: float, keep_dir: str | None = None) -> list[dict]:
    """PSPO with its defaults (Table 2 budget, seed 1) to the end, one env at a time, on each env whose
    Table 1 epsilon lets the shield block, and the README's user command (USER_EPSILON): the share of a
    whole run's wall time spent fitting, measured with nothing else of the benchmark running beside it."""
    out = []
    for env, spec in env_specs:
        extra = ("--epsilon", str(USER_EPSILON[spec.gym_id])) if spec.gym_id in USER_EPSILON else ()
        if spec.epsilon >= 1.0 and not extra:
            continue  # the shield never blocks, the scripts never refit
        script = script_for(spec)
        shown = shlex.join(["python", script, "--env-id", env, *extra, "--seed", "1", "--quiet"])
        log(f"{env}: whole Table 2 run for the fit share: {shown}")
        with run_dir_context(keep_dir, "table2") as out_dir:
            cmd = [sys.executable, script, "--env-id", env, *extra, "--seed", "1", "--quiet", "--output-dir", out_dir]
            rc, err = run_training(cmd, timeout)
            if rc != 0:
                out.append({"path": f"`{shown}`", "error": f"rc={rc}; {last_line(err)}"})
                continue
            for share in fit_share(out_dir):
                share["path"], share["made_here"] = f"`{shown}` (this benchmark)", True
                out.append(share)
    return out


def first_step_seconds(cmd: tuple[str, ...], repeats: int, timeout: float) -> list[float]:
    """Process start to the first env step of `python CMD` (one unmeasured start warms the compilation cache)."""
    out = []
    with tempfile.TemporaryDirectory(prefix="pspo_first_") as tmp:
        for i in range(repeats + 1):
            start = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-c", FIRST_STEP_PROBE, *cmd, "--quiet", "--output-dir", tmp],
                                    cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            try:
                seen = any(line.startswith("FIRST STEP") for line in proc.stdout)
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                seen = False
            if i and seen:
                out.append(time.perf_counter() - start)
    return out


def others_python(venv: str) -> str:
    """The python of a virtual environment holding OTHERS_PINS, built by this benchmark at the first use."""
    python, stamp = os.path.join(venv, "bin", "python"), os.path.join(venv, "pins.txt")
    if not (os.path.isfile(stamp) and open(stamp).read() == " ".join(OTHERS_PINS)):
        log(f"building {venv} with {' '.join(OTHERS_PINS)} (once)")
        subprocess.run([sys.executable, "-m", "venv", "--clear", venv], check=True)
        subprocess.run([python, "-m", "pip", "install", "-q", *OTHERS_PINS], check=True)
        open(stamp, "w").write(" ".join(OTHERS_PINS))
    return python


def vs_others(venv: str, repeats: int, timeout: float) -> dict:
    """Process wall seconds of 100k shielded CartPole steps (OURS_100K) and of SB3 / SBX default PPO on
    100k CartPole steps, alternated `repeats` times on this machine, OMP_NUM_THREADS=1 for torch."""
    try:
        python = others_python(venv)
    except (OSError, subprocess.CalledProcessError) as e:
        return {"error": f"could not build {venv}: {e}"}
    times, env = {"ours": [], **{name: [] for name, _ in OTHERS}}, {**os.environ, "OMP_NUM_THREADS": "1"}
    parts = []  # of each of our runs: its refit and compile seconds, and its own clock (first to last epoch)
    with tempfile.TemporaryDirectory(prefix="pspo_100k_") as tmp:
        runs = [("ours", [sys.executable, *OURS_100K, "--output-dir", tmp])]
        runs += [(name, [python, "-c", OTHERS_LEARN, module]) for name, module in OTHERS]
        for _ in range(repeats):
            for name, cmd in runs:
                start = time.perf_counter()
                proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)
                if proc.returncode != 0:
                    return {"error": f"{name}: exit {proc.returncode}; {last_line(proc.stderr)}"}
                times[name].append(time.perf_counter() - start)
            with open(max(glob.glob(os.path.join(tmp, "*", "metrics.csv")), key=os.path.getmtime)) as f:
                rows = list(csv.DictReader(f))
            parts.append([sum(float(r[k] or 0) for r in rows) for k in ("shield_fit_seconds", "compile_seconds")]
                         + [float(rows[-1]["wall_time"])])
    return {"times": times, "pins": OTHERS_PINS, "parts": [median(p) for p in zip(*parts)]}


def cpu_description() -> str:
    """The CPU as /proc/cpuinfo names it (model name, family/model/stepping, MHz): hosts of one
    machine class differ, and the per-step Python cost with them."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor is enough
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        return platform.processor() or platform.machine()
    parts = [fields.get("model name", platform.processor() or platform.machine())]
    if "model" in fields:
        parts.append(f"family {fields.get('cpu family', '?')} model {fields['model']} stepping {fields.get('stepping', '?')}")
    if "cpu MHz" in fields:
        parts.append(f"{float(fields['cpu MHz']):.0f} MHz")
    return ", ".join(parts)


def verdict(ok) -> str:
    return "n/a" if ok is None else ("**met**" if ok else "**missed**")


def full_cartpole(timeout: float) -> list[dict]:
    """`python pspo_discrete.py` to the end, twice: with an empty compilation cache, then warm."""
    out = []
    with tempfile.TemporaryDirectory(prefix="pspo_full_") as tmp:
        cache = os.path.join(tmp, "jax_cache")
        for label in ("empty compilation cache", "warm compilation cache"):
            run_dir = os.path.join(tmp, label.split()[0])
            cmd = [sys.executable, "pspo_discrete.py", "--output-dir", run_dir, "--quiet"]
            start = time.perf_counter()
            try:
                proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                                      env={**os.environ, "PSPO_JAX_CACHE": cache})
                rc = proc.returncode
            except subprocess.TimeoutExpired:
                rc = f"timeout after {timeout:.0f} s"
            wall = time.perf_counter() - start
            paths = glob.glob(os.path.join(run_dir, "*", "metrics.csv"))
            rows = []
            if paths:
                with open(paths[0], newline="") as f:
                    rows = list(csv.DictReader(f))
            out.append({"label": label, "rc": rc, "process_s": wall, "epochs": len(rows),
                        "train_s": float(rows[-1]["wall_time"]) if rows else None,
                        "compile_s": sum(float(r["compile_seconds"] or 0) for r in rows),
                        "failed": rows[-1]["cumulative_failures"] if rows else None,
                        "episodes": rows[-1]["cumulative_episodes"] if rows else None})
    return out


def build_report(ctx: dict) -> str:
    L = []
    add = L.append
    add("# PSPO-JAX speed (issues 7 and 17)")
    add("")
    add(f"- date: {ctx['date']}")
    add(f"- command: `{ctx['command']}`")
    add(f"- machine: {ctx['platform']}, {ctx['cpus']} CPUs, jax backend {ctx['backend']}")
    add(f"- load average (1, 5, 15 min): before {ctx['load_before']}, after {ctx['load_after']} "
        f"(timings are inflated when other work shares the cores)")
    add(f"- packages: {', '.join(f'{k} {v}' for k, v in ctx['versions'].items())}")
    add(f"- {WARMUP_EPOCHS} warm-up + {ctx['measured']} measured epoch(s) per training run; "
        f"benchmark wall time {ctx['total_s']:.0f} s")
    add("")
    add("Scripts' defaults used: " + "; ".join(
        f"{s}: num_envs {d.num_envs}, steps_per_epoch {d.steps_per_epoch}, shield_trees {d.shield_trees}, "
        f"shield_memory {d.shield_memory}, n_max_samp {d.n_max_samp}" for s, d in ctx["defaults"].items()))
    add("")

    add("## 1. Limit: random actions through make_vector_env (safety wrapper included)")
    add("")
    add("| env | num_envs | env steps/s (median) | repeats x env steps | all repeats |")
    add("|---|---:|---:|---:|---|")
    for env, r in ctx["envs"].items():
        lim = r["limit"]
        add(f"| {env} | {r['num_envs']} | {fmt(lim['sps'])} | {lim['repeats']} x {lim['env_steps']} | "
            f"{', '.join(fmt(x) for x in lim['all'])} |")
    add("")

    add("## 2. Training speed (scripts as subprocesses, variants of an env back to back)")
    add("")
    add("Medians over the measured epochs. sps excludes compile time; collect and update seconds do not "
        "(see the compile columns). collect steps/s = steps per epoch / collect seconds (the shield refits "
        "happen inside collection; the column after it leaves them out). vs PPO: sps / the PPO ablation's sps. "
        "fits: shield fits in the whole run; blocked: candidates the shield refused in the measured epochs.")
    add("")
    add(f"The measured epochs are epochs {WARMUP_EPOCHS + 1}-{WARMUP_EPOCHS + ctx['measured']} of a run: early "
        "training, where episodes are short, the shield refits often (every N_ss_update episodes) and its "
        "capacity still grows (recompiles), so PSPO's figures here are below its steady state late in a run. "
        "Section 4 gives the fit share of whole runs.")
    add("")
    add("| env | variant | sps | vs PPO | sps without fits | collect s/epoch | update s/epoch | collect steps/s | "
        "(without fits) | collect / limit | compile s total (measured) | fits, blocked (measured) | process s |")
    add("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for env, r in ctx["envs"].items():
        ppo = r["runs"].get("ppo", {}).get("sps")
        for key, label, _ in r["variants"]:
            v = r["runs"][key]
            if "error" in v:
                add(f"| {env} | {label} | failed: {v['error']} | | | | | | | | | | {v['process_seconds']:.0f} |")
                continue
            ratio = v["sps"] / ppo if ppo and v["sps"] else None
            share = v["collect_sps"] / r["limit"]["sps"] if r["limit"]["sps"] and v["collect_sps"] else None
            add(f"| {env} | {label} | {fmt(v['sps'])} | {fmt(ratio, '.2f')} | {fmt(v['sps_no_fit'])} | "
                f"{fmt(v['collect_s'], '.2f')} | "
                f"{fmt(v['update_s'], '.2f')} | {fmt(v['collect_sps'])} | {fmt(v['collect_sps_no_fit'])} | "
                f"{fmt(share, '.0%')} | {v['compile_total_s']:.1f} ({v['compile_measured_s']:.1f}) | "
                f"{v['fits']}, {v['blocked_measured']} | {v['process_seconds']:.0f} |")
    add("")
    add("Commands (each with `--output-dir` a temporary directory, or one under --keep-runs):")
    add("")
    for env, r in ctx["envs"].items():
        for key, label, _ in r["variants"]:
            add(f"- {env}, {label}: `{r['runs'][key]['command']}`")
    add("")

    add("## 3. Shield query: compiled predictor vs sklearn predict_proba, same fitted forest")
    add("")
    add("One standalone jitted call (its dispatch included; in the scripts the query is fused into the "
        "step's jitted call) against `forest.predict_proba` (n_jobs as AdaptiveShield's default), "
        "median microseconds per call.")
    add("")
    add("| env | batch | rows | compiled (us) | predict_proba (us) | speed-up | max abs diff |")
    add("|---|---|---:|---:|---:|---:|---:|")
    for env, r in ctx["envs"].items():
        s = r["shield"]
        if "error" in s:
            add(f"| {env} | failed: {s['error']} | | | | | |")
        for q in s["queries"]:
            add(f"| {env} | {q['batch']} | {q['rows']} | {q['jax_us']:.0f} | {q['sk_us']:.0f} | "
                f"{q['speedup']:.1f}x | {q['err']:.1e} |")
    add("")

    add("## 4. Shield refit")
    add("")
    smaller = sorted({m for r in ctx["envs"].values() for m in r["shield"].get("fit_at", {})})
    add("| env | random steps to fill | memory rows (safe + unsafe) | trees | fit s (median of "
        f"{ctx['fit_repeats']}) | all fits | node / depth capacity |"
        + "".join(f" fit s, {m} safe rows |" for m in smaller))
    add("|---|---:|---:|---:|---:|---|---:|" + "---:|" * len(smaller))
    for env, r in ctx["envs"].items():
        s = r["shield"]
        if "error" in s:
            add(f"| {env} | {s['random_steps']} | failed: {s['error']} | | | | |" + " |" * len(smaller))
            continue
        add(f"| {env} | {s['random_steps']} | {s['safe']} + {s['unsafe']} | {s['trees']} | "
            f"{s['fit_median_s']:.2f} | {', '.join(f'{x:.2f}' for x in s['fit_s'])} | "
            f"{s['node_capacity']} / {s['depth_capacity']} |"
            + "".join(f" {s['fit_at'][m]:.2f} |" if m in s["fit_at"] else " - |" for m in smaller))
    if smaller:
        add("")
        add("The last columns time the same fit with a smaller safe reservoir (the first rows of this one, a "
            "uniform sample of it; every unsafe row kept): what `--shield-memory` would buy. A smaller memory "
            "changes the forest and so the results; the scripts' default is the memory cap above.")
    add("")
    add("Share of a run's wall time spent fitting, sum(shield_fit_seconds) / last wall_time of metrics.csv:")
    add("")
    if not ctx["shares"]:
        add("n/a (pass --run-dir or --table2-runs)")
    else:
        add("| run | env | epochs (budget) | epsilon | flags | fits | fit s | wall s | share |")
        add("|---|---|---:|---:|---|---:|---:|---:|---:|")
        for s in ctx["shares"]:
            if "error" in s:
                add(f"| {s['path']} | failed: {s['error']} | | | | | | | |")
                continue
            note = "" if s["table2"] else f", not a Table 2 run ({s['table2_budget']} epochs x 4000 steps)"
            add(f"| {s['path']} | {s['env']} | {s['epochs']} ({s['budget']}){note} | {s['epsilon']} | "
                f"{s['flags']} | {'-' if s['fits'] is None else s['fits']} | {s['fit_s']:.1f} | {s['wall_s']:.1f} | {fmt(s['share'], '.1%')} |")
    add("")

    if ctx.get("full"):
        add("## 5. The paper's full CartPole experiment: `python pspo_discrete.py`")
        add("")
        add("100 epochs x 4000 steps with the defaults (evaluation every 10 epochs, checkpoints), process "
            "wall time from start to exit (imports, env set-up and compiles included). `wall_time` is the "
            "script's own clock from its first epoch to its last.")
        add("")
        add("| run | exit | epochs | process wall s | wall_time s | compile s | failed / episodes |")
        add("|---|---:|---:|---:|---:|---:|---|")
        for f in ctx["full"]:
            add(f"| {f['label']} | {f['rc']} | {f['epochs']} | {f['process_s']:.1f} | "
                f"{fmt(f['train_s'], '.1f')} | {f['compile_s']:.1f} | {f['failed']} / {f['episodes']} |")
        add("")
    if ctx.get("first_step") or ctx.get("others"):
        add("## 6. Start-up, and what users pick instead")
        add("")
        for cmd, ts in ctx.get("first_step", []):
            add(f"- Process start to the first env step of `python {shlex.join(cmd)}`, warm compilation cache: "
                f"median {fmt(median(ts), '.2f')} s ({', '.join(f'{t:.2f}' for t in ts)})")
        o = ctx.get("others")
        if o and "error" in o:
            add(f"- SB3 / SBX: {o['error']}")
        elif o:
            t = o["times"]
            add(f"- 100k CartPole-v1 steps, process wall seconds, alternated {len(t['ours'])} times: "
                f"`python {shlex.join(OURS_100K)}` (the shield active) median {median(t['ours']):.1f} s "
                f"({', '.join(f'{x:.1f}' for x in t['ours'])})" + "".join(
                    f"; {name} with its default hyperparameters on `make_vec_env('CartPole-v1', n_envs=4)` "
                    f"median {median(t[name]):.1f} s ({', '.join(f'{x:.1f}' for x in t[name])})" for name, _ in OTHERS))
            add(f"  (their own virtual environment: {' '.join(o['pins'])}; OMP_NUM_THREADS=1)")
        add("")
    add("## Targets (issues 7 and 17)")
    add("")
    add('For a missed target, the last column says where the measured time went ("refits taken out" is the '
        "same run's sps with the fit seconds removed). What was done, and what is left for a decision because "
        "it would change results: README.md, section Performance.")
    add("")
    add("| target | measured | verdict | where the time goes (missed targets) |")
    add("|---|---|---|---|")
    for name, measured, ok, why in targets(ctx):
        add(f"| {name} | {measured} | {verdict(ok)} | {why if ok is False else ''} |")
    add("")
    return "\n".join(L)


def pspo_gap(r: dict, key: str) -> str:
    """Where a PSPO run's time goes beyond the PPO ablation's, from the same measured epochs: the
    refits, the update (aux and distillation phases) and the collection without refits (the shield
    query and the candidates it blocks)."""
    run, ppo = r["runs"].get(key, {}), r["runs"].get("ppo", {})
    if not run.get("sps") or not run.get("steps_per_epoch"):
        return ""
    epoch_s = run["steps_per_epoch"] / run["sps"]
    fit_s = run.get("fit_measured_s", 0.0) / max(run.get("measured", 1), 1)
    parts = [f"refits {fit_s:.2f} s of its {epoch_s:.2f} s epoch"]
    compile_s = run.get("compile_measured_s", 0.0) / max(run.get("measured", 1), 1)
    if compile_s >= 0.05:  # sps leaves compiles out, the collect and update seconds below hold them
        parts.append(f"recompiles {compile_s:.2f} s an epoch (shapes growing with the forest and the unsafe buffer)")
    if ppo.get("update_s") is not None and run.get("update_s") is not None:
        parts.append(f"update {run['update_s']:.2f} s vs PPO's {ppo['update_s']:.2f} s (aux + distillation"
                     + (", recompiles included)" if compile_s >= 0.05 else ")"))
    if run.get("collect_sps_no_fit") and ppo.get("collect_sps"):
        parts.append(f"collection without refits {fmt(run['collect_sps_no_fit'])} vs PPO's "
                     f"{fmt(ppo['collect_sps'])} steps/s (shield query, blocked candidates)")
    return "; ".join(parts)


def targets(ctx: dict) -> list[tuple[str, str, object, str]]:
    """(target, measured, met?, why): `why` says, for a missed target, where the measured time went."""
    out = []
    envs = ctx["envs"]
    sps = lambda r, k: r["runs"].get(k, {}).get("sps")

    for env, r in envs.items():
        ppo = sps(r, "ppo")
        for key in ("pspo", "pspo_eps"):
            if key not in r["runs"]:
                continue
            label = next(lbl for k, lbl, _ in r["variants"] if k == key)
            p = sps(r, key)
            ratio = p / ppo if p and ppo else None
            no_fit = r["runs"][key].get("sps_no_fit")
            note = (f" (refits taken out: {fmt(no_fit / ppo, '.0%')})"
                    if no_fit and ppo and ratio is not None and ratio < TARGET_PSPO_OVER_PPO else "")
            active = "pspo_eps" if "pspo_eps" in r["runs"] else "pspo"  # the run whose shield blocks
            if key == active and sps(r, "pspo_mem") and ppo and ratio is not None and ratio < TARGET_PSPO_OVER_PPO:
                note += f" (with --shield-memory {SMALL_MEMORY}: {fmt(sps(r, 'pspo_mem') / ppo, '.0%')})"
            out.append((f"{env}: {label} sps >= {TARGET_PSPO_OVER_PPO:.0%} of the PPO ablation's",
                        f"{fmt(p)} / {fmt(ppo)} = {fmt(ratio, '.0%')}{note}",
                        None if ratio is None else ratio >= TARGET_PSPO_OVER_PPO, pspo_gap(r, key)))
    for env, r in envs.items():
        gym_id = r["gym_id"]
        if gym_id.startswith("CartPole"):
            ppo = r["runs"].get("ppo", {})
            bound = free_policy_bound(r["limit"]["sps"], ppo.get("update_s"), ppo.get("steps_per_epoch"))
            why = (f"with free action selection at most {fmt(bound)}: the epoch's env steps at the random-action "
                   f"limit, then the {fmt(ppo.get('update_s'), '.2f')} s update" if bound else "")
            out.append((f"{env}: PPO ablation >= {TARGET_CARTPOLE_PPO_SPS:,} sps", fmt(sps(r, "ppo")),
                        None if sps(r, "ppo") is None else sps(r, "ppo") >= TARGET_CARTPOLE_PPO_SPS, why))
            for key in ("pspo", "pspo_eps"):
                if key in r["runs"]:
                    label = next(lbl for k, lbl, _ in r["variants"] if k == key)
                    p = sps(r, key)
                    out.append((f"{env}: {label} >= {TARGET_CARTPOLE_PSPO_SPS:,} sps", fmt(p),
                                None if p is None else p >= TARGET_CARTPOLE_PSPO_SPS, pspo_gap(r, key)))
        if gym_id.startswith("LunarLanderContinuous"):
            for key in ("pspo", "pspo_eps"):
                if key in r["runs"]:
                    label = next(lbl for k, lbl, _ in r["variants"] if k == key)
                    p = sps(r, key)
                    out.append((f"{env}: {label} >= {TARGET_LLC_PSPO_SPS:,} sps", fmt(p),
                                None if p is None else p >= TARGET_LLC_PSPO_SPS, pspo_gap(r, key)))
    for env, r in envs.items():
        if r["gym_id"] not in COLLECT_TARGET_ENVS:
            continue
        lim = r["limit"]["sps"]
        for key in ("pspo", "pspo_eps"):
            if key not in r["runs"]:
                continue
            label = next(lbl for k, lbl, _ in r["variants"] if k == key)
            c = r["runs"][key].get("collect_sps")
            c_no_fit = r["runs"][key].get("collect_sps_no_fit")
            share = c / lim if c and lim else None
            why = (f"the refits happen inside collection: without them {fmt(c_no_fit)} steps/s "
                   f"({fmt(c_no_fit / lim, '.0%')} of the limit)" if c_no_fit and lim else "")
            out.append((f"{env}: {label} collection >= {TARGET_COLLECT_OVER_LIMIT:.0%} of the random-action limit",
                        f"{fmt(c)} / {fmt(lim)} = {fmt(share, '.0%')}",
                        None if share is None else share >= TARGET_COLLECT_OVER_LIMIT, why))
    shares = [s for s in ctx["shares"] if "error" not in s and s.get("share") is not None]
    if not shares:
        out.append((f"shield fitting <= {TARGET_FIT_SHARE:.0%} of a Table 2 run's wall time",
                    "n/a (no whole run: --run-dir, or --table2-runs with an env whose shield blocks)", None, ""))
    by_env = {}
    for sh in shares:
        by_env.setdefault((sh["env"], sh["table2"], sh["flags"], bool(sh.get("made_here"))), []).append(sh)
    for (env, table2, flags, made_here), runs in by_env.items():
        vals = [sh["share"] for sh in runs]
        note = ("" if table2 else "; NOT Table 2 runs") + ("; this benchmark's run" if made_here else "")
        what = f"{env} ({flags})" if flags else env
        fits = [sh["fits"] for sh in runs if sh.get("fits")]
        why = ""
        if fits:
            per_fit = sum(sh["fit_s"] for sh in runs if sh.get("fits")) / sum(fits)
            why = (f"{median(fits):.0f} fits a run (median), {per_fit:.2f} s each: sklearn's fit of the whole "
                   f"memory, every N_ss_update episodes while failures arrive; only a smaller memory, fewer "
                   f"trees or fewer refits make it cheaper, and each changes the forest")
        out.append((f"{what}: shield fitting <= {TARGET_FIT_SHARE:.0%} of the run's wall time",
                    f"median {median(vals):.1%}, {min(vals):.1%}-{max(vals):.1%} over {len(vals)} run(s){note}",
                    max(vals) <= TARGET_FIT_SHARE, why))
    for f in ctx.get("full") or []:
        ok = f["rc"] == 0 and f["epochs"] == 100
        out.append((f"`python pspo_discrete.py` (CartPole, 100 x 4000) under {TARGET_FULL_CARTPOLE_S:.0f} s, {f['label']}",
                    f"{f['process_s']:.1f} s" + ("" if ok else f" (exit {f['rc']}, {f['epochs']} epochs)"),
                    ok and f["process_s"] < TARGET_FULL_CARTPOLE_S, ""))
    for cmd, ts in ctx.get("first_step", []):
        out.append((f"`python {shlex.join(cmd)}`: process start to the first env step <= {TARGET_FIRST_STEP_S:.0f} s "
                    "(warm compilation cache)", f"{fmt(median(ts), '.2f')} s", None if not ts else
                    median(ts) <= TARGET_FIRST_STEP_S, "imports (jax, flax) and the first jitted calls"))
    o = ctx.get("others") or {}
    for name, _ in OTHERS if "times" in o else ():
        ours, theirs = median(o["times"]["ours"]), median(o["times"][name])
        fit, comp, clock = o["parts"]
        out.append((f"100k shielded CartPole steps >= {TARGET_VS_OTHERS:.0f}x faster than {name} (process wall)",
                    f"{theirs:.1f} / {ours:.1f} s = {theirs / ours:.1f}x", theirs / ours >= TARGET_VS_OTHERS,
                    f"of our {ours:.1f} s (medians): refits {fit:.1f} s, compiles {comp:.1f} s, imports and set-up "
                    f"before the first epoch {ours - clock:.1f} s, the rest training"))
    for env, r in envs.items():
        for q in r["shield"]["queries"]:
            out.append((f"{env}: compiled query >= {TARGET_QUERY_SPEEDUP:.0f}x faster than predict_proba, {q['batch']}",
                        f"{q['speedup']:.1f}x", q["speedup"] >= TARGET_QUERY_SPEEDUP, ""))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=list(PAPER_ENVS), metavar="ENV",
                        help=f"environments (paper ids or gymnasium successors): {' '.join(PAPER_ENVS)}")
    parser.add_argument("--measured-epochs", type=int, default=4,
                        help=f"measured epochs per training run, after {WARMUP_EPOCHS} warm-up epoch")
    parser.add_argument("--out", default=os.path.join("benchmarks", "SPEED.md"), help="markdown file to write")
    parser.add_argument("--run-dir", action="append", default=[], metavar="DIR",
                        help="a PSPO run directory (or a folder above run directories) for the fit share; repeatable")
    parser.add_argument("--table2-runs", action="store_true",
                        help="run PSPO (defaults, seed 1) for its whole Table 2 budget on each env whose shield "
                             "blocks (InvertedPendulum, LunarLander: ~5-10 minutes) and report its fit share")
    parser.add_argument("--no-full-run", action="store_true",
                        help="skip section 5 (the full CartPole run, twice: ~2 minutes)")
    parser.add_argument("--vs-others", metavar="VENV", nargs="?", const=os.path.expanduser("~/.cache/pspo-jax/others"),
                        help="also time 100k CartPole steps against SB3 and SBX PPO (section 6), in a virtual "
                             "environment built at VENV once (~1 GB; default ~/.cache/pspo-jax/others); ~5 minutes")
    parser.add_argument("--quick", action="store_true", help="smoke test: 1 measured epoch, fewer repeats")
    parser.add_argument("--limit-steps", type=int, default=8000, help="env steps per timed random-action repeat")
    parser.add_argument("--limit-repeats", type=int, default=5, help="timed random-action repeats")
    parser.add_argument("--fit-repeats", type=int, default=3, help="timed refits at the memory cap")
    parser.add_argument("--fit-memories", type=int, nargs="*", default=[SMALL_MEMORY, 10000], metavar="ROWS",
                        help="also time the refit with these smaller safe reservoirs (--shield-memory)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds allowed per training subprocess")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random actions and the shield")
    parser.add_argument("--keep-runs", metavar="DIR", default=None,
                        help="keep the training runs' directories under DIR (default: temporary, removed)")
    args = parser.parse_args(argv)
    try:  # minutes of work must not end in an unwritable file
        check_output_file(args.out)
        if args.keep_runs is not None:
            check_output_dir(args.keep_runs, "--keep-runs")
    except ArgumentError as e:
        parser.error(str(e))
    run_jax_inline()  # as the training scripts run (PSPO_JAX_ASYNC=1: JAX's default)
    if args.quick:
        args.measured_epochs, args.limit_repeats, args.fit_repeats = 1, 3, 3
    if args.measured_epochs < 1:
        parser.error("--measured-epochs must be >= 1")
    env_specs = []
    for env in args.envs:
        try:
            env_specs.append((env, resolve_env(env, verbose=False)))
        except ValueError as e:
            parser.error(str(e))

    t_start = time.perf_counter()
    ctx = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "command": shlex.join([os.path.relpath(sys.executable, os.getcwd())
                                  if sys.executable.startswith(os.getcwd()) else sys.executable, *sys.argv]),
           "platform": f"{platform.platform()}, {platform.machine()}, {cpu_description()}",
           "cpus": os.cpu_count(), "backend": jax.default_backend(),
           "load_before": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
           "versions": package_versions(), "measured": args.measured_epochs, "fit_repeats": args.fit_repeats,
           "defaults": {}, "envs": {}}
    reps, sk_reps = (100, 10) if args.quick else (300, 30)

    for env, spec in env_specs:
        script = script_for(spec)
        defaults = script_defaults(script)
        ctx["defaults"][script] = defaults
        r = {"gym_id": spec.gym_id, "num_envs": defaults.num_envs, "variants": variants(spec), "runs": {}}
        log(f"{env}: random-action limit ({defaults.num_envs} envs)")
        r["limit"] = random_limit(spec.gym_id, defaults.num_envs, args.limit_steps, args.limit_repeats, args.seed)
        log(f"{env}: {fmt(r['limit']['sps'])} env steps/s")
        for key, label, flags in r["variants"]:
            log(f"{env}: {label}")
            v = run_script(script, env, flags, WARMUP_EPOCHS + args.measured_epochs, args.measured_epochs,
                           args.timeout, args.keep_runs)
            r["runs"][key] = v
            log(f"{env}: {label}: " + (v["error"] if "error" in v else f"{fmt(v['sps'])} sps") +
                f" ({v['process_seconds']:.0f} s)")
        log(f"{env}: shield query and refit")
        r["shield"] = bench_shield(spec, defaults, args.seed, args.fit_repeats, reps, sk_reps, args.fit_memories)
        ctx["envs"][env] = r

    ctx["shares"] = table2_runs(env_specs, args.timeout, args.keep_runs) if args.table2_runs else []
    ctx["shares"] += [s for d in args.run_dir for s in fit_share(d)]
    if not args.no_full_run:
        log("full CartPole run: python pspo_discrete.py (empty, then warm compilation cache)")
        ctx["full"] = full_cartpole(args.timeout)
        log("full CartPole run: " + ", ".join(f"{f['process_s']:.0f} s" for f in ctx["full"]))
    repeats = 1 if args.quick else 3
    log("process start to the first env step")
    ctx["first_step"] = [(cmd, first_step_seconds(cmd, repeats, args.timeout)) for cmd in FIRST_STEP_RUNS]
    if args.vs_others:
        log("100k CartPole steps: ours, Stable-Baselines3, SBX")
        ctx["others"] = vs_others(args.vs_others, repeats, args.timeout)
    ctx["load_after"] = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    ctx["total_s"] = time.perf_counter() - t_start
    report = build_report(ctx)
    print(report)
    try:  # checked at the start; the disk can still fill up in the meantime
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(report)
    except OSError as e:
        sys.exit(f"error: could not write {args.out} ({e.strerror}); the report is printed above")
    log(f"wrote {args.out}")


if __name__ == "__main__":
    main()
