"""Speed of PSPO against its limits and its targets (issues 7 and 17), on the four paper environments.

Run by hand, never part of the tests:

    .venv/bin/python benchmarks/speed.py                        # all four envs, 4 measured epochs
    .venv/bin/python benchmarks/speed.py --envs CartPole-v1 --quick  # a smoke test (1 measured epoch)
    .venv/bin/python benchmarks/speed.py --table2-runs          # + the fit share of whole runs made here
    .venv/bin/python benchmarks/speed.py --table2-runs --vs-others  # + 100k CartPole steps against SB3 and SBX
    .venv/bin/python benchmarks/speed.py --run-dir runs/<a Table 2 run> --run-dir ...  # + fit share of those

It prints the markdown report, written to --out as well (default benchmarks/SPEED.md, sections 1-6 and the
issues' targets: met or missed, and for a missed one where the measured time went).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import functools
import glob
import importlib
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time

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
EXTRA_EPSILON = 0.85  # the shielded variants' epsilon where the Table 1 one (1.0) never blocks
SMALL_MEMORY = 5000  # PSPO with this --shield-memory (safe reservoir) measured beside the defaults
FAST_FLAGS = ("--shield-memory", str(SMALL_MEMORY), "--shield-fit", "background")  # ... and fitted beside collection
COMMON_FLAGS = ("--eval-every", "0", "--quiet", "--checkpoint-every", "0")
SCRIPT = {True: "pspo_discrete.py", False: "pspo_continuous.py"}  # by EnvSpec.discrete

# Targets of issue 7 ...
TARGET_PSPO_OVER_PPO = 0.70
TARGET_CARTPOLE_PPO_SPS = 15_000
TARGET_COLLECT_OVER_LIMIT = 0.25
COLLECT_TARGET_ENVS = ("LunarLander-v3", "LunarLanderContinuous-v3", "InvertedPendulum-v5")
TARGET_FIT_SHARE = 0.10
TARGET_QUERY_SPEEDUP = 20.0
TARGET_FULL_CARTPOLE_S = 60.0
# ... and issue 17's (besides the fit share and the PSPO / PPO ratios above).
TARGET_FIRST_STEP_S, TARGET_VS_OTHERS = 2.0, 4.0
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


def joined(xs, spec) -> str:
    return ", ".join(format(x, spec) for x in xs)


def meets(value, target, at_most=False):
    """None where nothing was measured, else whether `value` reaches `target` (>=, or <= with at_most)."""
    return None if value is None else (value <= target if at_most else value >= target)


def run(cmd: list[str], timeout: float, **kwargs) -> tuple[object, str, str, float]:
    """Run `cmd` from the repository root: (exit code, or why it timed out; stdout; stderr; wall seconds)."""
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, **kwargs)
        rc, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as e:  # its stderr can come back as bytes despite text=True
        err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        rc, out = f"timeout after {timeout:.0f} s", ""
    return rc, out, err, time.perf_counter() - start


def train(args: list[str], timeout: float, keep_dir: str | None, prefix: str, read) -> tuple:
    """Run `python ARGS --output-dir DIR`, DIR fresh under keep_dir (or temporary): (rc, stderr, seconds, read(DIR))."""
    if keep_dir is None:
        with tempfile.TemporaryDirectory(prefix=f"pspo_{prefix}_") as tmp:
            return train(args, timeout, tmp, prefix, read)
    os.makedirs(keep_dir, exist_ok=True)
    out_dir = tempfile.mkdtemp(prefix=f"{prefix}_", dir=keep_dir)
    rc, _, err, seconds = run([sys.executable, *args, "--output-dir", out_dir], timeout)
    return rc, err, seconds, read(out_dir)


def last_line(text: str | None) -> str:
    """The last non-blank line of a process's stderr (its error message), at most 200 characters."""
    lines = [line for line in (text or "").strip().splitlines() if line.strip()]
    return lines[-1][:200] if lines else ""


def run_rows(out_dir: str, pattern: str = "*/metrics.csv") -> list[dict]:
    """The rows of the metrics.csv of the run a script wrote under `out_dir` (none if it wrote none)."""
    paths = sorted(glob.glob(os.path.join(glob.escape(out_dir), pattern)))
    if not paths:
        return []
    with open(paths[0], newline="") as f:
        return list(csv.DictReader(f))


def column_sum(rows, key) -> float:
    return sum(float(r.get(key) or 0.0) for r in rows)


@functools.cache
def script_defaults(script: str):
    """The script's Args dataclass defaults (importing it trains nothing: main() is behind __main__)."""
    return importlib.import_module(script[:-3]).Args()


# -- 1. the random-action limit ---------------------------------------------------------------------
def random_actions(space, rng, n):
    if hasattr(space, "n"):
        return rng.integers(0, int(space.n), size=n)
    return rng.uniform(space.low, space.high, size=(n, *space.shape)).astype(space.dtype)


def random_limit(gym_id: str, num_envs: int, env_steps: int, repeats: int, seed: int) -> dict:
    """Env steps/s with random actions through make_vector_env, median of `repeats` timed runs after a warm-up."""
    envs = make_vector_env(gym_id, num_envs, verbose=False)
    vec_steps = max(1, env_steps // num_envs)
    rates = []
    for r in range(repeats + 1):  # r == 0: warm-up
        rng = np.random.default_rng(seed + r)
        envs.reset(seed=seed + r)
        actions = [random_actions(envs.single_action_space, rng, num_envs) for _ in range(vec_steps if r else 20)]
        start = time.perf_counter()
        for a in actions:
            envs.step(a)
        if r:
            rates.append(len(actions) * num_envs / (time.perf_counter() - start))
    envs.close()
    return {"sps": median(rates), "all": rates, "env_steps": vec_steps * num_envs, "repeats": repeats}


# -- 2. the scripts' training speed --------------------------------------------------------------
def variants(spec) -> list[tuple[str, str, tuple[str, ...]]]:
    """(key, label, extra flags) of an env's training runs, run back to back in this order."""
    eps = ("--epsilon", str(EXTRA_EPSILON)) if spec.epsilon >= 1.0 else ()

    def shielded(key, *flags):  # PSPO beside its defaults, at an epsilon whose shield blocks
        return key, " ".join(("PSPO", *eps, *flags)), eps + flags

    return [("pspo", f"PSPO (defaults, Table 1 epsilon {spec.epsilon:g})", ()),
            *([shielded("pspo_eps")] if eps else []),
            # The same active shield with a smaller safe reservoir (a semantic change: another forest).
            shielded("pspo_mem", "--shield-memory", str(SMALL_MEMORY)),
            # ... and fitted in the background, in force at the next refit or the epoch's end (another change)
            shielded("pspo_mem_bg", *FAST_FLAGS),
            ("shield_only", "shield only (--no-aux)", ("--no-aux",)),
            ("ppo", "PPO ablation / BASE1 (--no-shield --no-aux)", ("--no-shield", "--no-aux"))]


def run_script(script: str, env_arg: str, flags: tuple[str, ...], opts) -> dict:
    """Run a training script for the warm-up and measured epochs; summarise the measured rows of its metrics.csv."""
    measured, epochs = opts.measured_epochs, WARMUP_EPOCHS + opts.measured_epochs
    args = [script, "--env-id", env_arg, "--epochs", str(epochs), *COMMON_FLAGS, *flags]
    rc, err, seconds, rows = train(args, opts.timeout, opts.keep_runs, "run", run_rows)
    result = {"command": shlex.join(["python", *args]), "process_seconds": seconds}
    if rc != 0 or len(rows) < epochs:
        result["error"] = f"rc={rc}, {len(rows)} of {epochs} epochs; {last_line(err)}"
        return result
    meas = rows[-measured:]
    col = lambda key: [float(r[key]) if r.get(key) not in (None, "") else None for r in meas]
    steps_per_epoch = float(rows[0]["global_step"])
    sps, collect = col("sps"), col("collect_seconds")
    fit = [f or 0.0 for f in col("shield_fit_seconds")]
    # Epoch seconds with the refits taken out too: the per-step cost alone (sps already excludes compile).
    epoch_no_fit = [steps_per_epoch / s - f for s, f in zip(sps, fit) if s]
    result.update({
        "measured": len(meas), "steps_per_epoch": steps_per_epoch, "sps": median(sps),
        "sps_no_fit": median(steps_per_epoch / t for t in epoch_no_fit if t > 0),
        "collect_s": median(collect), "update_s": median(col("update_seconds")),
        "collect_sps": median(steps_per_epoch / c for c in collect if c),
        "collect_sps_no_fit": median(steps_per_epoch / (c - f) for c, f in zip(collect, fit) if c and c > f),
        "compile_total_s": column_sum(rows, "compile_seconds"), "compile_measured_s": column_sum(meas, "compile_seconds"),
        "fit_measured_s": sum(fit), "fits": int(float(rows[-1].get("shield_fits") or 0)),
        "blocked_measured": int(column_sum(meas, "blocked_candidates"))})
    return result


# -- 3 and 4. shield query and refit -------------------------------------------------------------
def median_us(fn, reps: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e6


def bench_shield(spec, defaults, opts) -> dict:
    """Sections 3 and 4 on a shield with the script's defaults, fed random-action transitions through
    the scripts' vector env until its safe reservoir is full (and it holds an unsafe sample)."""
    E, seed, fit_repeats = defaults.num_envs, opts.seed, opts.fit_repeats
    envs = make_vector_env(spec.gym_id, E, verbose=False)
    space = envs.single_action_space
    kind = {"n_actions": int(space.n)} if spec.discrete else {"action_dim": int(space.shape[0])}
    shield = AdaptiveShield(envs.single_observation_space.shape[0], **kind, epsilon=spec.epsilon,
                            n_estimators=defaults.shield_trees, memory_cap=defaults.shield_memory, seed=seed,
                            max_depth=defaults.shield_max_depth, feature_names=list(spec.obs_names))
    rng = np.random.default_rng(seed)
    obs, _ = envs.reset(seed=seed)
    steps = 0
    while (shield.n_safe < shield.memory_cap or shield.n_unsafe == 0) and steps < 50 * defaults.shield_memory:
        actions = random_actions(space, rng, E)
        next_obs, _, _, _, info = envs.step(actions)
        shield.record(obs, actions, step_outcome(info, E)[0])
        obs, steps = next_obs, steps + E
    envs.close()
    out = {"random_steps": steps, "safe": shield.n_safe, "unsafe": shield.n_unsafe, "trees": shield.n_estimators,
           "queries": [], "fit_s": []}
    if shield.n_unsafe == 0:
        out["error"] = f"no unsafe transition in {steps} random steps"
        return out
    fits = [shield.fit() for _ in range(fit_repeats)]  # 4. refit at the memory cap
    out["fit_s"], out["fit_median_s"] = [f["seconds"] for f in fits], median(f["seconds"] for f in fits)
    out["node_capacity"], out["depth_capacity"] = fits[-1]["node_capacity"], fits[-1]["depth_capacity"]

    # 3. the compiled query at the scripts' batch sizes, against predict_proba mapped to the shield's
    # label columns (0 where a label was never seen)
    predict = jax.jit(functools.partial(forest_predict, n_trees=shield.n_estimators))
    classes = [int(c) for c in shield.forest.classes_]
    rng = np.random.default_rng(seed + 1)
    x_mem, _ = shield.memory()
    obs_rows = x_mem[rng.choice(len(x_mem), E, replace=False), : shield.obs_dim]
    if spec.discrete:
        batches = [(f"num_envs = {E} observations (every step)", obs_rows)]
    else:
        K = defaults.n_max_samp
        candidates = lambda n: rng.uniform(space.low, space.high, size=(n, shield.action_dim))
        first = shield.features(obs_rows, candidates(E))
        every = shield.features(np.repeat(obs_rows, K, axis=0), candidates(E * K))
        batches = [(f"num_envs = {E}, first candidate (every step)", first),
                   (f"num_envs x n_max_samp = {E * K}, all candidates", every)]
    for label, x in batches:
        x = np.ascontiguousarray(x, np.float32)
        xj = jnp.asarray(x)
        compiled = np.asarray(predict(shield.arrays, xj).block_until_ready())
        proba = dict(zip(classes, shield.forest.predict_proba(x).T))
        sklearn = np.stack([proba.get(c, np.zeros(len(x))) for c in shield.label_columns], axis=1)
        jax_us = median_us(lambda: predict(shield.arrays, xj).block_until_ready(), 100 if opts.quick else 300, 20)
        sk_us = median_us(lambda: shield.forest.predict_proba(x), 10 if opts.quick else 30, 3)
        out["queries"].append({"batch": label, "rows": len(x), "jax_us": jax_us, "sk_us": sk_us,
                               "speedup": sk_us / jax_us, "err": float(np.abs(compiled - sklearn).max())})
    return out


def fit_share(run_dir: str) -> list[dict]:
    """sum(shield_fit_seconds) / last wall_time of each metrics.csv in (or under) run_dir."""
    here = os.path.join(run_dir, "metrics.csv")
    paths = [here] if os.path.isfile(here) else sorted(glob.glob(os.path.join(run_dir, "**", "metrics.csv"), recursive=True))
    return [run_fit_share(os.path.dirname(p)) for p in paths] or [{"path": run_dir, "error": "no metrics.csv in or under it"}]


def run_fit_share(d: str) -> dict:
    """fit_share's row for the run directory `d` (an error row where it cannot tell)."""
    try:
        rows = run_rows(d, "metrics.csv")
        config = {}
        if os.path.isfile(os.path.join(d, "config.json")):
            with open(os.path.join(d, "config.json")) as f:
                config = json.load(f)
        if not rows or "shield_fit_seconds" not in rows[0]:
            return {"path": d, "error": "no shield_fit_seconds column (not a PSPO run)"}
        env = config.get("gym_id") or config.get("env_id", "?")
        flags = [name for key, name in (("shield", "no shield"), ("aux", "no aux")) if config.get(key) is False]
        try:
            spec = resolve_env(env, verbose=False)
        except ValueError:
            spec = None
        if spec:  # shield settings other than the script's defaults change what a fit costs
            defaults = script_defaults(SCRIPT[spec.discrete])
            flags += [f"--{name.replace('_', '-')} {config[name]}" for name in ("shield_memory", "shield_trees", "shield_fit")
                      if name in config and config[name] != getattr(defaults, name)]
        budget = spec.epochs if spec else None
        fit, wall = column_sum(rows, "shield_fit_seconds"), float(rows[-1]["wall_time"])
        # A Table 2 run: the env's whole Table 2 budget at 4000 steps per epoch, every epoch logged.
        table2 = budget == len(rows) and config.get("steps_per_epoch", 4000) == 4000
        return {"path": d, "env": env, "table2": table2, "table2_budget": budget, "epochs": len(rows),
                "budget": config.get("epochs"), "epsilon": config.get("epsilon"), "flags": ", ".join(flags),
                "fit_s": fit, "wall_s": wall, "share": fit / wall if wall > 0 else None,
                "fits": int(float(rows[-1]["shield_fits"])) if rows[-1].get("shield_fits") else None}  # older: none
    except (OSError, ValueError, KeyError) as e:
        return {"path": d, "error": f"{type(e).__name__}: {e}"}


def table2_runs(env_specs, timeout: float, keep_dir: str | None = None) -> list[dict]:
    """The fit share of whole runs, one at a time: PSPO's defaults (Table 2 budget, seed 1) on each env whose
    Table 1 epsilon lets the shield block, and the README's user command (USER_EPSILON); each also with FAST_FLAGS."""
    out = []
    for (env, spec), fast in ((e, f) for e in env_specs for f in ((), FAST_FLAGS)):
        extra = ("--epsilon", str(USER_EPSILON[spec.gym_id])) if spec.gym_id in USER_EPSILON else ()
        if spec.epsilon >= 1.0 and not extra:
            continue  # the shield never blocks, the scripts never refit
        args = [SCRIPT[spec.discrete], "--env-id", env, *extra, *fast, "--seed", "1", "--quiet"]
        shown = shlex.join(["python", *args])
        log(f"{env}: whole Table 2 run for the fit share: {shown}")
        rc, err, _, shares = train(args, timeout, keep_dir, "table2", fit_share)
        if rc != 0:
            out.append({"path": f"`{shown}`", "error": f"rc={rc}; {last_line(err)}"})
        else:
            out += [{**share, "path": f"`{shown}` (this benchmark)", "made_here": True} for share in shares]
    return out


# -- 5 and 6. whole processes -----------------------------------------------------------------------
def full_cartpole(timeout: float) -> list[dict]:
    """`python pspo_discrete.py` to the end, twice: with an empty compilation cache, then warm."""
    out = []
    with tempfile.TemporaryDirectory(prefix="pspo_full_") as tmp:
        env = {**os.environ, "PSPO_JAX_CACHE": os.path.join(tmp, "jax_cache")}
        for label in ("empty compilation cache", "warm compilation cache"):
            run_dir = os.path.join(tmp, label.split()[0])
            rc, _, _, seconds = run([sys.executable, "pspo_discrete.py", "--output-dir", run_dir, "--quiet"],
                                    timeout, env=env)
            rows = run_rows(run_dir)
            last = rows[-1] if rows else {}
            out.append({"label": label, "rc": rc, "process_s": seconds, "epochs": len(rows),
                        "train_s": float(last["wall_time"]) if rows else None,
                        "compile_s": column_sum(rows, "compile_seconds"),
                        "failed": last.get("cumulative_failures"), "episodes": last.get("cumulative_episodes")})
    return out


def first_step_seconds(cmd: tuple[str, ...], repeats: int, timeout: float) -> list[float]:
    """Process start to the first env step of `python CMD` (one unmeasured start warms the compilation cache)."""
    out = []
    with tempfile.TemporaryDirectory(prefix="pspo_first_") as tmp:
        for i in range(repeats + 1):
            _, stdout, _, seconds = run([sys.executable, "-c", FIRST_STEP_PROBE, *cmd, "--quiet", "--output-dir", tmp],
                                        timeout)
            if i and "FIRST STEP" in stdout:
                out.append(seconds)
    return out


def vs_others(venv: str, repeats: int, timeout: float) -> dict:
    """Process wall seconds of 100k CartPole steps, ours (OURS_100K) and SB3 / SBX default PPO alternated
    `repeats` times, OMP_NUM_THREADS=1 for torch; their virtual environment (OTHERS_PINS) built at first use."""
    python, stamp = os.path.join(venv, "bin", "python"), os.path.join(venv, "pins.txt")
    try:
        if not (os.path.isfile(stamp) and open(stamp).read() == " ".join(OTHERS_PINS)):
            log(f"building {venv} with {' '.join(OTHERS_PINS)} (once)")
            subprocess.run([sys.executable, "-m", "venv", "--clear", venv], check=True)
            subprocess.run([python, "-m", "pip", "install", "-q", *OTHERS_PINS], check=True)
            open(stamp, "w").write(" ".join(OTHERS_PINS))
    except (OSError, subprocess.CalledProcessError) as e:
        return {"error": f"could not build {venv}: {e}"}
    times = {"ours": [], "ours_fast": [], **{name: [] for name, _ in OTHERS}}
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    parts = []  # of each of our runs: its refit and compile seconds, and its own clock (first to last epoch)
    with tempfile.TemporaryDirectory(prefix="pspo_100k_") as tmp:
        for i in range(repeats):
            out_dir = os.path.join(tmp, str(i))
            runs = [("ours", [sys.executable, *OURS_100K, "--output-dir", out_dir]),
                    ("ours_fast", [sys.executable, *OURS_100K, *FAST_FLAGS, "--output-dir", out_dir + "_fast"])]
            runs += [(name, [python, "-c", OTHERS_LEARN, module]) for name, module in OTHERS]
            for name, cmd in runs:
                rc, _, err, seconds = run(cmd, timeout, env=env)
                if rc != 0:
                    return {"error": f"{name}: exit {rc}; {last_line(err)}"}
                times[name].append(seconds)
            rows = run_rows(out_dir)
            parts.append([column_sum(rows, "shield_fit_seconds"), column_sum(rows, "compile_seconds"),
                          float(rows[-1]["wall_time"])])
    return {"times": times, "pins": OTHERS_PINS, "parts": [median(p) for p in zip(*parts)]}


# -- report ---------------------------------------------------------------------------------------
def cpu_description() -> str:
    """The first CPU of /proc/cpuinfo: hosts of one machine class differ, and the per-step Python cost with them."""
    fields = {}
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f.read().split("\n\n")[0].splitlines():
            key, _, value = line.partition(":")
            fields[key.strip()] = value.strip()
    parts = [fields.get("model name", platform.processor() or platform.machine())]
    if "model" in fields:
        parts.append(f"family {fields.get('cpu family', '?')} model {fields['model']} stepping {fields.get('stepping', '?')}")
    if "cpu MHz" in fields:
        parts.append(f"{float(fields['cpu MHz']):.0f} MHz")
    return ", ".join(parts)


def table(header: list[str], align: str, rows) -> list[str]:
    """Markdown table lines; `align` has a letter a column (l or r); short rows end in empty cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|"]
    for row in rows:
        lines.append("| " + " | ".join([str(c) for c in row] + [""] * (len(header) - len(row))) + " |")
    return lines


def training_row(env: str, r: dict, key: str, label: str) -> list:
    v, ppo, limit = r["runs"][key], r["runs"].get("ppo", {}).get("sps"), r["limit"]["sps"]
    if "error" in v:
        return [env, label, f"failed: {v['error']}", *[""] * 9, f"{v['process_seconds']:.0f}"]
    ratio = v["sps"] / ppo if ppo and v["sps"] else None
    share = v["collect_sps"] / limit if limit and v["collect_sps"] else None
    return [env, label, fmt(v["sps"]), fmt(ratio, ".2f"), fmt(v["sps_no_fit"]), fmt(v["collect_s"], ".2f"),
            fmt(v["update_s"], ".2f"), fmt(v["collect_sps"]), fmt(v["collect_sps_no_fit"]), fmt(share, ".0%"),
            f"{v['compile_total_s']:.1f} ({v['compile_measured_s']:.1f})", f"{v['fits']}, {v['blocked_measured']}",
            f"{v['process_seconds']:.0f}"]


def refit_row(env: str, s: dict) -> list:
    if "error" in s:
        return [env, s["random_steps"], f"failed: {s['error']}"]
    return [env, s["random_steps"], f"{s['safe']} + {s['unsafe']}", s["trees"], f"{s['fit_median_s']:.2f}",
            joined(s["fit_s"], ".2f"), f"{s['node_capacity']} / {s['depth_capacity']}"]


def share_row(s: dict) -> list:
    if "error" in s:
        return [s["path"], f"failed: {s['error']}"]
    note = "" if s["table2"] else f", not a Table 2 run ({s['table2_budget']} epochs x 4000 steps)"
    return [s["path"], s["env"], f"{s['epochs']} ({s['budget']}){note}", s["epsilon"], s["flags"],
            "-" if s["fits"] is None else s["fits"], f"{s['fit_s']:.1f}", f"{s['wall_s']:.1f}", fmt(s["share"], ".1%")]


def build_report(ctx: dict) -> str:
    envs = ctx["envs"]
    L = ["# PSPO-JAX speed (issues 7 and 17)", "",
         f"- date: {ctx['date']}",
         f"- command: `{ctx['command']}`",
         f"- machine: {ctx['platform']}, {ctx['cpus']} CPUs, jax backend {ctx['backend']}",
         f"- load average (1, 5, 15 min): before {ctx['load_before']}, after {ctx['load_after']} "
         "(timings are inflated when other work shares the cores)",
         f"- packages: {', '.join(f'{k} {v}' for k, v in ctx['versions'].items())}",
         f"- {WARMUP_EPOCHS} warm-up + {ctx['measured']} measured epoch(s) per training run; "
         f"benchmark wall time {ctx['total_s']:.0f} s", "",
         "Scripts' defaults used: " + "; ".join(
             f"{s}: num_envs {d.num_envs}, steps_per_epoch {d.steps_per_epoch}, shield_trees {d.shield_trees}, "
             f"shield_memory {d.shield_memory}, n_max_samp {d.n_max_samp}" for s, d in ctx["defaults"].items()), "",
         "## 1. Limit: random actions through make_vector_env (safety wrapper included)", ""]
    L += table(["env", "num_envs", "env steps/s (median)", "repeats x env steps", "all repeats"], "lrrrl",
               ([env, r["num_envs"], fmt(r["limit"]["sps"]), f"{r['limit']['repeats']} x {r['limit']['env_steps']}",
                 joined(r["limit"]["all"], ",.0f")] for env, r in envs.items()))

    L += ["", "## 2. Training speed (scripts as subprocesses, variants of an env back to back)", "",
          "Medians over the measured epochs. sps excludes compile time; collect and update seconds do not "
          "(see the compile columns). collect steps/s = steps per epoch / collect seconds (the shield refits "
          "happen inside collection; the column after it leaves them out). vs PPO: sps / the PPO ablation's sps. "
          "fits: shield fits in the whole run; blocked: candidates the shield refused in the measured epochs.", "",
          f"The measured epochs are epochs {WARMUP_EPOCHS + 1}-{WARMUP_EPOCHS + ctx['measured']} of a run: early "
          "training, where episodes are short, the shield refits often (every N_ss_update episodes) and its "
          "capacity still grows (recompiles), so PSPO's figures here are below its steady state late in a run. "
          "Section 4 gives the fit share of whole runs.", ""]
    runs = [(env, r, key, label) for env, r in envs.items() for key, label, _ in r["variants"]]
    L += table(["env", "variant", "sps", "vs PPO", "sps without fits", "collect s/epoch", "update s/epoch",
                "collect steps/s", "(without fits)", "collect / limit", "compile s total (measured)",
                "fits, blocked (measured)", "process s"], "ll" + "r" * 11, (training_row(*run) for run in runs))
    L += ["", "Commands (each with `--output-dir` a temporary directory, or one under --keep-runs):", ""]
    L += [f"- {env}, {label}: `{r['runs'][key]['command']}`" for env, r, key, label in runs]

    L += ["", "## 3. Shield query: compiled predictor vs sklearn predict_proba, same fitted forest", "",
          "One standalone jitted call (its dispatch included; in the scripts the query is fused into the "
          "step's jitted call) against `forest.predict_proba` (n_jobs as AdaptiveShield's default), "
          "median microseconds per call.", ""]
    query_rows = []
    for env, r in envs.items():
        if "error" in r["shield"]:
            query_rows.append([env, f"failed: {r['shield']['error']}"])
        query_rows += [[env, q["batch"], q["rows"], f"{q['jax_us']:.0f}", f"{q['sk_us']:.0f}", f"{q['speedup']:.1f}x",
                        f"{q['err']:.1e}"] for q in r["shield"]["queries"]]
    L += table(["env", "batch", "rows", "compiled (us)", "predict_proba (us)", "speed-up", "max abs diff"],
               "llrrrrr", query_rows)

    L += ["", "## 4. Shield refit", ""]
    L += table(["env", "random steps to fill", "memory rows (safe + unsafe)", "trees",
                f"fit s (median of {ctx['fit_repeats']})", "all fits", "node / depth capacity"], "lrrrrlr",
               (refit_row(env, r["shield"]) for env, r in envs.items()))
    L += ["", "Share of a run's wall time spent fitting, sum(shield_fit_seconds) / last wall_time of metrics.csv:", ""]
    if ctx["shares"]:
        L += table(["run", "env", "epochs (budget)", "epsilon", "flags", "fits", "fit s", "wall s", "share"],
                   "llrrlrrrr", map(share_row, ctx["shares"]))
    else:
        L.append("n/a (pass --run-dir or --table2-runs)")
    L.append("")

    if ctx.get("full"):
        L += ["## 5. The paper's full CartPole experiment: `python pspo_discrete.py`", "",
              "100 epochs x 4000 steps with the defaults (evaluation every 10 epochs, checkpoints), process "
              "wall time from start to exit (imports, env set-up and compiles included). `wall_time` is the "
              "script's own clock from its first epoch to its last.", ""]
        L += table(["run", "exit", "epochs", "process wall s", "wall_time s", "compile s", "failed / episodes"],
                   "lrrrrrl", ([f["label"], f["rc"], f["epochs"], f"{f['process_s']:.1f}", fmt(f["train_s"], ".1f"),
                                f"{f['compile_s']:.1f}", f"{f['failed']} / {f['episodes']}"] for f in ctx["full"]))
        L.append("")
    o = ctx.get("others")
    if ctx.get("first_step") or o:
        L += ["## 6. Start-up, and what users pick instead", ""]
        L += [f"- Process start to the first env step of `python {shlex.join(cmd)}`, warm compilation cache: "
              f"median {fmt(median(ts), '.2f')} s ({joined(ts, '.2f')})" for cmd, ts in ctx.get("first_step", [])]
        if o and "error" in o:
            L.append(f"- SB3 / SBX: {o['error']}")
        elif o:
            t = o["times"]
            L.append(f"- 100k CartPole-v1 steps, process wall seconds, alternated {len(t['ours'])} times: "
                     f"`python {shlex.join(OURS_100K)}` (the shield active) median {median(t['ours']):.1f} s "
                     f"({joined(t['ours'], '.1f')}), with `{' '.join(FAST_FLAGS)}` median {median(t['ours_fast']):.1f} s "
                     f"({joined(t['ours_fast'], '.1f')})" + "".join(
                         f"; {name} with its default hyperparameters on `make_vec_env('CartPole-v1', n_envs=4)` "
                         f"median {median(t[name]):.1f} s ({joined(t[name], '.1f')})" for name, _ in OTHERS))
            L.append(f"  (their own virtual environment: {' '.join(o['pins'])}; OMP_NUM_THREADS=1)")
        L.append("")

    L += ["## Targets (issues 7 and 17)", "",
          'For a missed target, the last column says where the measured time went ("refits taken out" is the '
          "same run's sps with the fit seconds removed). What was done, and what is left for a decision because "
          "it would change results: README.md, section Performance.", ""]
    verdict = {None: "n/a", True: "**met**", False: "**missed**"}
    L += table(["target", "measured", "verdict", "where the time goes (missed targets)"], "llll",
               ([name, measured, verdict[ok], why if ok is False else ""] for name, measured, ok, why in targets(ctx)))
    return "\n".join(L + [""])


def free_policy_bound(limit_sps, update_s, steps_per_epoch):
    """Steps/s a run would reach if choosing actions cost nothing: an epoch's env steps at the
    random-action limit, then its update. What no change to the per-step code can beat."""
    if not (limit_sps and update_s is not None and steps_per_epoch):
        return None
    return steps_per_epoch / (steps_per_epoch / limit_sps + update_s)


def pspo_gap(r: dict, key: str) -> str:
    """Where a PSPO run's time goes beyond the PPO ablation's, from the same measured epochs: the
    refits, the update (aux and distillation phases) and the collection without refits (the shield
    query and the candidates it blocks)."""
    run, ppo = r["runs"].get(key, {}), r["runs"].get("ppo", {})
    if not run.get("sps") or not run.get("steps_per_epoch"):
        return ""
    measured = max(run.get("measured", 1), 1)
    fit_s, compile_s = run.get("fit_measured_s", 0.0) / measured, run.get("compile_measured_s", 0.0) / measured
    parts = [f"refits {fit_s:.2f} s of its {run['steps_per_epoch'] / run['sps']:.2f} s epoch"]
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
    ratio_rows, sps_rows, collect_rows = [], [], []  # each kind for every env, then the next kind
    for env, r in ctx["envs"].items():
        ppo_run, lim = r["runs"].get("ppo", {}), r["limit"]["sps"]
        ppo = ppo_run.get("sps")
        if r["gym_id"].startswith("CartPole"):
            bound = free_policy_bound(lim, ppo_run.get("update_s"), ppo_run.get("steps_per_epoch"))
            why = (f"with free action selection at most {fmt(bound)}: the epoch's env steps at the random-action "
                   f"limit, then the {fmt(ppo_run.get('update_s'), '.2f')} s update" if bound else "")
            sps_rows.append((f"{env}: PPO ablation >= {TARGET_CARTPOLE_PPO_SPS:,} sps", fmt(ppo),
                             meets(ppo, TARGET_CARTPOLE_PPO_SPS), why))
        labels = {key: label for key, label, _ in r["variants"]}
        flags = {key: f for key, _, f in r["variants"]}
        # The PSPO runs judged: the defaults, and --epsilon where they never block (then the active shield).
        for key in [key for key in ("pspo", "pspo_eps") if key in r["runs"]]:
            run, label, gap = r["runs"][key], labels[key], pspo_gap(r, key)
            ratio = run["sps"] / ppo if run.get("sps") and ppo else None
            note = ""
            if ratio is not None and ratio < TARGET_PSPO_OVER_PPO:
                if run.get("sps_no_fit"):
                    note += f" (refits taken out: {fmt(run['sps_no_fit'] / ppo, '.0%')})"
                active = "pspo_eps" if "pspo_eps" in r["runs"] else "pspo"  # the run the faster options vary
                for fast in ("pspo_mem", "pspo_mem_bg") if key == active else ():
                    fast_sps = r["runs"].get(fast, {}).get("sps")
                    if fast_sps:
                        extra = flags[fast][len(flags.get("pspo_eps", ())):]  # without the shared --epsilon
                        note += f" (with {' '.join(extra)}: {fmt(fast_sps / ppo, '.0%')})"
            ratio_rows.append((f"{env}: {label} sps >= {TARGET_PSPO_OVER_PPO:.0%} of the PPO ablation's",
                               f"{fmt(run.get('sps'))} / {fmt(ppo)} = {fmt(ratio, '.0%')}{note}",
                               meets(ratio, TARGET_PSPO_OVER_PPO), gap))
            if r["gym_id"] in COLLECT_TARGET_ENVS:
                c, c_no_fit = run.get("collect_sps"), run.get("collect_sps_no_fit")
                share = c / lim if c and lim else None
                why = (f"the refits happen inside collection: without them {fmt(c_no_fit)} steps/s "
                       f"({fmt(c_no_fit / lim, '.0%')} of the limit)" if c_no_fit and lim else "")
                collect_rows.append((f"{env}: {label} collection >= {TARGET_COLLECT_OVER_LIMIT:.0%} of the "
                                     f"random-action limit", f"{fmt(c)} / {fmt(lim)} = {fmt(share, '.0%')}",
                                     meets(share, TARGET_COLLECT_OVER_LIMIT), why))
    out = ratio_rows + sps_rows + collect_rows

    shares = [s for s in ctx["shares"] if "error" not in s and s.get("share") is not None]
    if not shares:
        out.append((f"shield fitting <= {TARGET_FIT_SHARE:.0%} of a Table 2 run's wall time",
                    "n/a (no whole run: --run-dir, or --table2-runs with an env whose shield blocks)", None, ""))
    by_kind = {}  # runs of one env and one kind: Table 2 or not, shield flags, made here or not
    for sh in shares:
        by_kind.setdefault((sh["env"], sh["table2"], sh["flags"], bool(sh.get("made_here"))), []).append(sh)
    for (env, table2, flags, made_here), runs in by_kind.items():
        vals = [sh["share"] for sh in runs]
        note = ("" if table2 else "; NOT Table 2 runs") + ("; this benchmark's run" if made_here else "")
        with_fits = [sh for sh in runs if sh.get("fits")]
        why = ""
        if with_fits:
            per_fit = sum(sh["fit_s"] for sh in with_fits) / sum(sh["fits"] for sh in with_fits)
            why = (f"{median(sh['fits'] for sh in with_fits):.0f} fits a run (median), {per_fit:.2f} s each: "
                   "sklearn's fit of the whole memory, every N_ss_update episodes while failures arrive; a smaller "
                   "memory, fewer trees, fewer refits or a fit beside collection make it cheaper, and each changes "
                   f"the forest or when it takes effect (the runs with {' '.join(FAST_FLAGS)})")
        what = f"{env} ({flags})" if flags else env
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
                    "(warm compilation cache)", f"{fmt(median(ts), '.2f')} s",
                    meets(median(ts), TARGET_FIRST_STEP_S, at_most=True), "imports (jax, flax) and the first jitted calls"))
    o = ctx.get("others") or {}
    for name, _ in OTHERS if "times" in o else ():
        ours, theirs = median(o["times"]["ours"]), median(o["times"][name])
        fit, comp, clock = o["parts"]
        out.append((f"100k shielded CartPole steps >= {TARGET_VS_OTHERS:.0f}x faster than {name} (process wall)",
                    f"{theirs:.1f} / {ours:.1f} s = {theirs / ours:.1f}x" + (
                        f" (with {' '.join(FAST_FLAGS)}: {theirs / median(o['times']['ours_fast']):.1f}x)"
                        if o["times"].get("ours_fast") else ""), theirs / ours >= TARGET_VS_OTHERS,
                    f"of our {ours:.1f} s (medians): refits {fit:.1f} s, compiles {comp:.1f} s, imports and set-up "
                    f"before the first epoch {ours - clock:.1f} s, the rest training"))
    for env, r in ctx["envs"].items():
        for q in r["shield"]["queries"]:
            out.append((f"{env}: compiled query >= {TARGET_QUERY_SPEEDUP:.0f}x faster than predict_proba, {q['batch']}",
                        f"{q['speedup']:.1f}x", q["speedup"] >= TARGET_QUERY_SPEEDUP, ""))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add = parser.add_argument
    add("--envs", nargs="+", default=list(PAPER_ENVS), metavar="ENV", help="environments (paper ids or gymnasium successors)")
    add("--measured-epochs", type=int, default=4, help=f"measured epochs per training run, after {WARMUP_EPOCHS} warm-up epoch")
    add("--out", default=os.path.join("benchmarks", "SPEED.md"), help="markdown file to write")
    add("--run-dir", action="append", default=[], metavar="DIR",
        help="a PSPO run directory (or a folder above run directories) for the fit share; repeatable")
    add("--table2-runs", action="store_true", help="run PSPO (defaults, seed 1) for its whole Table 2 budget on each env "
        "whose shield blocks (InvertedPendulum, LunarLander: ~5-10 minutes) and report its fit share")
    add("--no-full-run", action="store_true", help="skip section 5 (the full CartPole run, twice: ~2 minutes)")
    add("--vs-others", metavar="VENV", nargs="?", const=os.path.expanduser("~/.cache/pspo-jax/others"),
        help="also time 100k CartPole steps against SB3 and SBX PPO (section 6), in a virtual environment built at "
             "VENV once (~1 GB; default ~/.cache/pspo-jax/others); ~5 minutes")
    add("--quick", action="store_true", help="smoke test: 1 measured epoch, fewer repeats")
    add("--limit-steps", type=int, default=8000, help="env steps per timed random-action repeat")
    add("--limit-repeats", type=int, default=5, help="timed random-action repeats")
    add("--fit-repeats", type=int, default=3, help="timed refits at the memory cap")
    add("--timeout", type=float, default=1800.0, help="seconds allowed per training subprocess")
    add("--seed", type=int, default=0, help="seed of the random actions and the shield")
    add("--keep-runs", metavar="DIR", help="keep the training runs' directories under DIR (default: temporary, removed)")
    args = parser.parse_args(argv)
    try:  # minutes of work must not end in an unwritable file or an unknown env
        check_output_file(args.out)
        if args.keep_runs is not None:
            check_output_dir(args.keep_runs, "--keep-runs")
        env_specs = [(env, resolve_env(env, verbose=False)) for env in args.envs]
    except (ArgumentError, ValueError) as e:
        parser.error(str(e))
    run_jax_inline()  # as the training scripts run (PSPO_JAX_ASYNC=1: JAX's default)
    if args.quick:
        args.measured_epochs, args.limit_repeats, args.fit_repeats = 1, 3, 3
    if args.measured_epochs < 1:
        parser.error("--measured-epochs must be >= 1")

    t_start = time.perf_counter()
    python = os.path.relpath(sys.executable) if sys.executable.startswith(os.getcwd()) else sys.executable
    ctx = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "command": shlex.join([python, *sys.argv]),
           "platform": f"{platform.platform()}, {platform.machine()}, {cpu_description()}",
           "cpus": os.cpu_count(), "backend": jax.default_backend(),
           "load_before": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
           "versions": package_versions(), "measured": args.measured_epochs, "fit_repeats": args.fit_repeats,
           "defaults": {}, "envs": {}}
    for env, spec in env_specs:
        script = SCRIPT[spec.discrete]
        defaults = ctx["defaults"][script] = script_defaults(script)
        r = ctx["envs"][env] = {"gym_id": spec.gym_id, "num_envs": defaults.num_envs, "variants": variants(spec),
                                "runs": {}}
        log(f"{env}: random-action limit ({defaults.num_envs} envs)")
        r["limit"] = random_limit(spec.gym_id, defaults.num_envs, args.limit_steps, args.limit_repeats, args.seed)
        log(f"{env}: {fmt(r['limit']['sps'])} env steps/s")
        for key, label, flags in r["variants"]:
            log(f"{env}: {label}")
            v = r["runs"][key] = run_script(script, env, flags, args)
            log(f"{env}: {label}: " + (v["error"] if "error" in v else f"{fmt(v['sps'])} sps")
                + f" ({v['process_seconds']:.0f} s)")
        log(f"{env}: shield query and refit")
        r["shield"] = bench_shield(spec, defaults, args)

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
