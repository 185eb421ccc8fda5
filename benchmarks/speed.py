"""Speed of PSPO against its PPO ablation and its targets (issues 7 and 17), on the four paper environments.

Run by hand, never part of the tests:

    .venv/bin/python benchmarks/speed.py                        # all four envs, 4 measured epochs
    .venv/bin/python benchmarks/speed.py --envs CartPole-v1 --quick  # a smoke test (1 measured epoch)
    .venv/bin/python benchmarks/speed.py --table2-runs          # + the fit share of whole runs made here

It prints the markdown report, written to --out as well (default benchmarks/SPEED.md, sections 1-4 and the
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
import numpy as np  # noqa: E402

from shield import AdaptiveShield, make_vector_env, resolve_env, step_outcome  # noqa: E402
from shield.runs import (ArgumentError, check_output_dir, check_output_file, package_versions,  # noqa: E402
                         run_jax_inline)

PAPER_ENVS = ("CartPole-v1", "LunarLander-v2", "InvertedPendulum-v2", "LunarLanderContinuous-v2")
WARMUP_EPOCHS = 1
EXTRA_EPSILON = 0.85  # the shielded variants' epsilon where the Table 1 one (1.0) never blocks
SMALL_MEMORY = 5000  # PSPO with this --shield-memory (safe reservoir) measured beside the defaults
FAST_FLAGS = ("--shield-memory", str(SMALL_MEMORY), "--shield-fit", "background")  # ... and fitted beside collection
COMMON_FLAGS = ("--eval-every", "0", "--quiet", "--checkpoint-every", "0")
SCRIPT = {True: "pspo_discrete.py", False: "pspo_continuous.py"}  # by EnvSpec.discrete

# Targets of issues 7 and 17: PSPO's sps against the PPO ablation's, the fit share of whole runs,
# the user's full CartPole run (issue 7), process start to the first env step (issue 17).
TARGET_PSPO_OVER_PPO = 0.70
TARGET_FIT_SHARE = 0.10
TARGET_FULL_CARTPOLE_S = 60.0
TARGET_FIRST_STEP_S = 2.0
USER_EPSILON = {"LunarLanderContinuous-v3": 0.85}  # the README's user command: its whole run's fit share too
FIRST_STEP_RUNS = (("pspo_discrete.py", "--epsilon", "0.6"),
                   ("pspo_continuous.py", "--env-id", "LunarLanderContinuous-v2", "--epsilon", "0.85"))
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


def run_rows(out_dir: str) -> list[dict]:
    """The rows of the metrics.csv of the run a script wrote under `out_dir` (none if it wrote none)."""
    paths = sorted(glob.glob(os.path.join(glob.escape(out_dir), "*", "metrics.csv")))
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


# -- 1. the scripts' training speed --------------------------------------------------------------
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


# -- 2. shield refit -----------------------------------------------------------------------------
def bench_refit(spec, defaults, opts) -> dict:
    """Refits of a shield with the script's defaults, fed random-action transitions through the
    scripts' vector env until its safe reservoir is full (and it holds an unsafe sample)."""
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
        actions = (rng.integers(0, int(space.n), size=E) if spec.discrete
                   else rng.uniform(space.low, space.high, size=(E, *space.shape)).astype(space.dtype))
        next_obs, _, _, _, info = envs.step(actions)
        shield.record(obs, actions, step_outcome(info, E)[0])
        obs, steps = next_obs, steps + E
    envs.close()
    out = {"random_steps": steps, "safe": shield.n_safe, "unsafe": shield.n_unsafe, "trees": shield.n_estimators}
    if shield.n_unsafe == 0:
        out["error"] = f"no unsafe transition in {steps} random steps"
        return out
    fits = [shield.fit() for _ in range(fit_repeats)]  # at the memory cap
    out["fit_s"], out["fit_median_s"] = [f["seconds"] for f in fits], median(f["seconds"] for f in fits)
    out["node_capacity"], out["depth_capacity"] = fits[-1]["node_capacity"], fits[-1]["depth_capacity"]
    return out


def table2_runs(env_specs, timeout: float, keep_dir: str | None = None) -> list[dict]:
    """The fit share of whole runs, one at a time: PSPO's defaults (Table 2 budget, seed 1) on each env whose
    Table 1 epsilon lets the shield block, and the README's user command (USER_EPSILON); each also with FAST_FLAGS.
    A run's share: sum(shield_fit_seconds) / last wall_time of its metrics.csv."""
    out = []
    for (env, spec), fast in ((e, f) for e in env_specs for f in ((), FAST_FLAGS)):
        extra = ("--epsilon", str(USER_EPSILON[spec.gym_id])) if spec.gym_id in USER_EPSILON else ()
        if spec.epsilon >= 1.0 and not extra:
            continue  # the shield never blocks, the scripts never refit
        args = [SCRIPT[spec.discrete], "--env-id", env, *extra, *fast, "--seed", "1", "--quiet"]
        shown = shlex.join(["python", *args])
        log(f"{env}: whole Table 2 run for the fit share: {shown}")
        rc, err, _, rows = train(args, timeout, keep_dir, "table2", run_rows)
        if rc != 0 or not rows:
            out.append({"path": f"`{shown}`", "error": f"rc={rc}; {last_line(err)}"})
            continue
        fit, wall = column_sum(rows, "shield_fit_seconds"), float(rows[-1]["wall_time"])
        out.append({"path": f"`{shown}`", "env": spec.gym_id, "epochs": len(rows), "budget": spec.epochs,
                    "flags": " ".join(fast), "fit_s": fit, "wall_s": wall, "share": fit / wall if wall > 0 else None,
                    "fits": int(float(rows[-1]["shield_fits"]))})
    return out


# -- 3 and 4. whole processes -----------------------------------------------------------------------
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
    v, ppo = r["runs"][key], r["runs"].get("ppo", {}).get("sps")
    if "error" in v:
        return [env, label, f"failed: {v['error']}", *[""] * 8, f"{v['process_seconds']:.0f}"]
    ratio = v["sps"] / ppo if ppo and v["sps"] else None
    return [env, label, fmt(v["sps"]), fmt(ratio, ".2f"), fmt(v["sps_no_fit"]), fmt(v["collect_s"], ".2f"),
            fmt(v["update_s"], ".2f"), fmt(v["collect_sps"]), fmt(v["collect_sps_no_fit"]),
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
    return [s["path"], s["env"], f"{s['epochs']} ({s['budget']})", s["fits"], f"{s['fit_s']:.1f}", f"{s['wall_s']:.1f}",
            fmt(s["share"], ".1%")]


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
         "## 1. Training speed (scripts as subprocesses, variants of an env back to back)", "",
         "Medians over the measured epochs. sps excludes compile time; collect and update seconds do not "
         "(see the compile columns). collect steps/s = steps per epoch / collect seconds (the shield refits "
         "happen inside collection; the column after it leaves them out). vs PPO: sps / the PPO ablation's sps. "
         "fits: shield fits in the whole run; blocked: candidates the shield refused in the measured epochs.", "",
         f"The measured epochs are epochs {WARMUP_EPOCHS + 1}-{WARMUP_EPOCHS + ctx['measured']} of a run: early "
         "training, where episodes are short, the shield refits often (every N_ss_update episodes) and its "
         "capacity still grows (recompiles), so PSPO's figures here are below its steady state late in a run. "
         "Section 2 gives the fit share of whole runs.", ""]
    runs = [(env, r, key, label) for env, r in envs.items() for key, label, _ in r["variants"]]
    L += table(["env", "variant", "sps", "vs PPO", "sps without fits", "collect s/epoch", "update s/epoch",
                "collect steps/s", "(without fits)", "compile s total (measured)",
                "fits, blocked (measured)", "process s"], "ll" + "r" * 10, (training_row(*run) for run in runs))
    L += ["", "Commands (each with `--output-dir` a temporary directory, or one under --keep-runs):", ""]
    L += [f"- {env}, {label}: `{r['runs'][key]['command']}`" for env, r, key, label in runs]

    L += ["", "## 2. Shield refit", ""]
    L += table(["env", "random steps to fill", "memory rows (safe + unsafe)", "trees",
                f"fit s (median of {ctx['fit_repeats']})", "all fits", "node / depth capacity"], "lrrrrlr",
               (refit_row(env, r["refit"]) for env, r in envs.items()))
    L += ["", "Share of a run's wall time spent fitting, sum(shield_fit_seconds) / last wall_time of metrics.csv:", ""]
    if ctx["shares"]:
        L += table(["run", "env", "epochs (budget)", "fits", "fit s", "wall s", "share"], "llrrrrr",
                   map(share_row, ctx["shares"]))
    else:
        L.append("n/a (pass --table2-runs)")
    L.append("")

    if ctx.get("full"):
        L += ["## 3. The paper's full CartPole experiment: `python pspo_discrete.py`", "",
              "100 epochs x 4000 steps with the defaults (evaluation every 10 epochs, checkpoints), process "
              "wall time from start to exit (imports, env set-up and compiles included). `wall_time` is the "
              "script's own clock from its first epoch to its last.", ""]
        L += table(["run", "exit", "epochs", "process wall s", "wall_time s", "compile s", "failed / episodes"],
                   "lrrrrrl", ([f["label"], f["rc"], f["epochs"], f"{f['process_s']:.1f}", fmt(f["train_s"], ".1f"),
                                f"{f['compile_s']:.1f}", f"{f['failed']} / {f['episodes']}"] for f in ctx["full"]))
        L.append("")
    if ctx.get("first_step"):
        L += ["## 4. Start-up", ""]
        L += [f"- Process start to the first env step of `python {shlex.join(cmd)}`, warm compilation cache: "
              f"median {fmt(median(ts), '.2f')} s ({joined(ts, '.2f')})" for cmd, ts in ctx["first_step"]]
        L.append("")

    L += ["## Targets (issues 7 and 17)", "",
          'For a missed target, the last column says where the measured time went ("refits taken out" is the '
          "same run's sps with the fit seconds removed). What was done, and what is left for a decision because "
          "it would change results: README.md, section Performance.", ""]
    verdict = {None: "n/a", True: "**met**", False: "**missed**"}
    L += table(["target", "measured", "verdict", "where the time goes (missed targets)"], "llll",
               ([name, measured, verdict[ok], why if ok is False else ""] for name, measured, ok, why in targets(ctx)))
    return "\n".join(L + [""])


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
    out = []
    for env, r in ctx["envs"].items():
        ppo = r["runs"].get("ppo", {}).get("sps")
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
            out.append((f"{env}: {label} sps >= {TARGET_PSPO_OVER_PPO:.0%} of the PPO ablation's",
                        f"{fmt(run.get('sps'))} / {fmt(ppo)} = {fmt(ratio, '.0%')}{note}",
                        meets(ratio, TARGET_PSPO_OVER_PPO), gap))

    shares = [s for s in ctx["shares"] if "error" not in s and s.get("share") is not None]
    if not shares:
        out.append((f"shield fitting <= {TARGET_FIT_SHARE:.0%} of a Table 2 run's wall time",
                    "n/a (no whole run: --table2-runs with an env whose shield blocks)", None, ""))
    for sh in shares:
        why = (f"{sh['fits']} fits, {sh['fit_s'] / sh['fits']:.2f} s each: sklearn's fit of the whole memory, every "
               "N_ss_update episodes while failures arrive; a smaller memory, fewer trees, fewer refits or a fit beside "
               "collection make it cheaper, and each changes the forest or when it takes effect (the runs with "
               f"{' '.join(FAST_FLAGS)})" if sh["fits"] else "")
        what = f"{sh['env']} ({sh['flags']})" if sh["flags"] else sh["env"]
        out.append((f"{what}: shield fitting <= {TARGET_FIT_SHARE:.0%} of the run's wall time",
                    f"{sh['share']:.1%} ({sh['fit_s']:.1f} of {sh['wall_s']:.1f} s)", sh["share"] <= TARGET_FIT_SHARE, why))

    for f in ctx.get("full") or []:
        ok = f["rc"] == 0 and f["epochs"] == 100
        out.append((f"`python pspo_discrete.py` (CartPole, 100 x 4000) under {TARGET_FULL_CARTPOLE_S:.0f} s, {f['label']}",
                    f"{f['process_s']:.1f} s" + ("" if ok else f" (exit {f['rc']}, {f['epochs']} epochs)"),
                    ok and f["process_s"] < TARGET_FULL_CARTPOLE_S, ""))
    for cmd, ts in ctx.get("first_step", []):
        out.append((f"`python {shlex.join(cmd)}`: process start to the first env step <= {TARGET_FIRST_STEP_S:.0f} s "
                    "(warm compilation cache)", f"{fmt(median(ts), '.2f')} s",
                    meets(median(ts), TARGET_FIRST_STEP_S, at_most=True), "imports (jax, flax) and the first jitted calls"))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add = parser.add_argument
    add("--envs", nargs="+", default=list(PAPER_ENVS), metavar="ENV", help="environments (paper ids or gymnasium successors)")
    add("--measured-epochs", type=int, default=4, help=f"measured epochs per training run, after {WARMUP_EPOCHS} warm-up epoch")
    add("--out", default=os.path.join("benchmarks", "SPEED.md"), help="markdown file to write")
    add("--table2-runs", action="store_true", help="run PSPO (seed 1) for its whole Table 2 budget on each env whose "
        "shield blocks (InvertedPendulum, LunarLander; LunarLanderContinuous with --epsilon 0.85), with the defaults and "
        f"with {' '.join(FAST_FLAGS)} (~12 minutes), and report the fit share of each run")
    add("--no-full-run", action="store_true", help="skip section 3 (the full CartPole run, twice: ~2 minutes)")
    add("--quick", action="store_true", help="smoke test: 1 measured epoch, fewer repeats")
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
        args.measured_epochs, args.fit_repeats = 1, 3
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
        r = ctx["envs"][env] = {"gym_id": spec.gym_id, "variants": variants(spec), "runs": {}}
        for key, label, flags in r["variants"]:
            log(f"{env}: {label}")
            v = r["runs"][key] = run_script(script, env, flags, args)
            log(f"{env}: {label}: " + (v["error"] if "error" in v else f"{fmt(v['sps'])} sps")
                + f" ({v['process_seconds']:.0f} s)")
        log(f"{env}: shield refit")
        r["refit"] = bench_refit(spec, defaults, args)

    ctx["shares"] = table2_runs(env_specs, args.timeout, args.keep_runs) if args.table2_runs else []
    if not args.no_full_run:
        log("full CartPole run: python pspo_discrete.py (empty, then warm compilation cache)")
        ctx["full"] = full_cartpole(args.timeout)
        log("full CartPole run: " + ", ".join(f"{f['process_s']:.0f} s" for f in ctx["full"]))
    repeats = 1 if args.quick else 3
    log("process start to the first env step")
    ctx["first_step"] = [(cmd, first_step_seconds(cmd, repeats, args.timeout)) for cmd in FIRST_STEP_RUNS]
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
