"""Speed of PSPO against its PPO ablation and its targets (issues 7, 17 and 23), on the four paper environments.

Run by hand, never part of the tests:

    .venv/bin/python benchmarks/speed.py                        # all four envs, 4 measured epochs
    .venv/bin/python benchmarks/speed.py --envs CartPole-v1 --quick  # a smoke test (1 measured epoch)
    .venv/bin/python benchmarks/speed.py --whole-runs 2         # + whole Table 2 runs, PSPO and PPO side by side
    .venv/bin/python benchmarks/speed.py --envs CartPole-v1 --quick --whole-runs 2 --epochs 1 --steps-per-epoch 256

It prints the markdown report, written to --out as well (default benchmarks/SPEED.md, sections 1-3 and the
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

from shield import resolve_env  # noqa: E402
from shield.runs import ArgumentError, check_output_dir, check_output_file, package_versions  # noqa: E402

PAPER_ENVS = ("CartPole-v1", "LunarLander-v2", "InvertedPendulum-v2", "LunarLanderContinuous-v2")
WARMUP_EPOCHS = 1
EXTRA_EPSILON = 0.85  # the shielded variants' epsilon where the Table 1 one (1.0) never blocks
SMALL_MEMORY = 5000  # PSPO with this --shield-memory (safe reservoir) measured beside the defaults
FAST_FLAGS = ("--shield-memory", str(SMALL_MEMORY), "--shield-fit", "background")  # ... and fitted beside collection
COMMON_FLAGS = ("--eval-every", "0", "--quiet", "--checkpoint-every", "0")
SCRIPT = {True: "pspo_discrete.py", False: "pspo_continuous.py"}  # by EnvSpec.discrete
PPO_FLAGS = ("--no-shield", "--no-aux")  # the PPO ablation, the paper's BASE1
USER_FLAGS = ("--epsilon", "0.85")  # the README's user command on LunarLanderContinuous (Table 1's epsilon 1 never blocks)

# Targets of issues 7, 17 and 23: PSPO's sps against the PPO ablation's in short runs (17), the fit share of
# whole runs (17), the paper's whole CartPole run (7), process start to the first env step (17); whole runs
# side by side (23): the user's command against its PPO ablation, PSPO+ against PPO on each env.
TARGET_PSPO_OVER_PPO = 0.70
TARGET_FIT_SHARE = 0.10
TARGET_FULL_CARTPOLE_S = 60.0
TARGET_FIRST_STEP_S = 2.0
TARGET_USER_OVER_PPO = 1.2
TARGET_PLUS_OVER_PPO = 1.3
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


def train(args: list[str], timeout: float, keep_dir: str | None, prefix: str) -> tuple:
    """Run `python ARGS --output-dir DIR`, DIR fresh under keep_dir (or temporary): (rc, stderr, seconds, the
    rows of the metrics.csv the script wrote there)."""
    if keep_dir is None:
        with tempfile.TemporaryDirectory(prefix=f"pspo_{prefix}_") as tmp:
            return train(args, timeout, tmp, prefix)
    os.makedirs(keep_dir, exist_ok=True)
    out_dir = tempfile.mkdtemp(prefix=f"{prefix}_", dir=keep_dir)
    rc, _, err, seconds = run([sys.executable, *args, "--output-dir", out_dir], timeout)
    paths = sorted(glob.glob(os.path.join(glob.escape(out_dir), "*", "metrics.csv")))
    if not paths:
        return rc, err, seconds, []
    with open(paths[0], newline="") as f:
        return rc, err, seconds, list(csv.DictReader(f))


def last_line(text: str | None) -> str:
    """The last non-blank line of a process's stderr (its error message), at most 200 characters."""
    lines = [line for line in (text or "").strip().splitlines() if line.strip()]
    return lines[-1][:200] if lines else ""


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
            ("ppo", "PPO ablation / BASE1 (--no-shield --no-aux)", PPO_FLAGS)]


def run_script(script: str, env_arg: str, flags: tuple[str, ...], opts) -> dict:
    """Run a training script for the warm-up and measured epochs; summarise the measured rows of its metrics.csv."""
    measured, epochs = opts.measured_epochs, WARMUP_EPOCHS + opts.measured_epochs
    args = [script, "--env-id", env_arg, "--epochs", str(epochs), *COMMON_FLAGS, *flags]
    rc, err, seconds, rows = train(args, opts.timeout, opts.keep_runs, "run")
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


# -- 2. whole runs side by side --------------------------------------------------------------------
def comparisons(env_specs) -> list[tuple[str, list[str], list[str], float | None, float | None]]:
    """(name, PSPO command, PPO command, target ratio, target PSPO seconds) of section 2 on the envs asked for:
    on CartPole the paper's experiment, `python pspo_discrete.py` (issue 7: under 60 s), on LunarLanderContinuous
    the user's command (issue 23: <= 1.2x its PPO ablation), and PSPO+ on each env (issue 23: <= 1.3x PPO)."""
    out = []
    for env, spec in env_specs:
        cmd = [SCRIPT[spec.discrete], "--env-id", env]
        if spec.gym_id == "CartPole-v1":
            out.append((f"{env}: PSPO (the paper's experiment)", cmd, cmd + [*PPO_FLAGS], None, TARGET_FULL_CARTPOLE_S))
        if spec.gym_id == "LunarLanderContinuous-v3":
            out.append((f"{env}: the user's command", cmd + [*USER_FLAGS], cmd + [*USER_FLAGS, *PPO_FLAGS],
                        TARGET_USER_OVER_PPO, None))
        out.append((f"{env}: PSPO+", cmd + ["--variant", "plus"], cmd + [*PPO_FLAGS], TARGET_PLUS_OVER_PPO, None))
    return out


def budget_flags(opts) -> list[str]:
    """The budget of section 2's runs where --epochs / --steps-per-epoch override Table 2's (else none)."""
    return [x for flag in ("epochs", "steps_per_epoch") if getattr(opts, flag) is not None
            for x in (f"--{flag.replace('_', '-')}", str(getattr(opts, flag)))]


def whole_run(cmd: list[str], opts) -> dict:
    """`python CMD` to its end as a user runs it (Table 2 epochs, evaluation, checkpoints; --epochs and
    --steps-per-epoch override the budget): process seconds and the totals of its metrics.csv."""
    args = [*cmd, *budget_flags(opts), "--quiet"]
    rc, err, seconds, rows = train(args, opts.timeout, opts.keep_runs, "whole")
    out = {"command": shlex.join(["python", *args]), "seconds": seconds}
    if rc != 0 or not rows:
        return {**out, "error": f"rc={rc}, {len(rows)} epochs; {last_line(err)}"}
    last, fit_s, wall_s = rows[-1], column_sum(rows, "shield_fit_seconds"), float(rows[-1]["wall_time"])
    return {**out, "epochs": len(rows), "wall_s": wall_s, "compile_s": column_sum(rows, "compile_seconds"),
            "fits": int(float(last.get("shield_fits") or 0)), "fit_s": fit_s,
            "fit_share": fit_s / wall_s if wall_s > 0 else None,
            "failed": int(float(last["cumulative_failures"])), "episodes": int(float(last["cumulative_episodes"]))}


def whole_runs(comps, pairs: int, opts) -> list[dict]:
    """Each comparison's PSPO and PPO commands run to the end, `pairs` times each, alternating: PSPO first in
    pairs 1, 3, ..., PPO first in 2, 4, ..., so that a drift of the machine's speed cancels. Medians per side
    over the pairs where both finished; the comparison's ratio: the PSPO median seconds / the PPO one."""
    out = []
    for name, pspo, ppo, max_ratio, max_seconds in comps:
        runs = []
        for pair in range(1, pairs + 1):
            for side, cmd in ((("PSPO", pspo), ("PPO", ppo)) if pair % 2 else (("PPO", ppo), ("PSPO", pspo))):
                log(f"{name}: pair {pair} of {pairs}, {side}: python {shlex.join(cmd)}")
                r = {"pair": pair, "side": side, **whole_run(cmd, opts)}
                log(f"{name}: pair {pair}, {side}: " + r.get("error", f"{r['seconds']:.0f} s"))
                runs.append(r)
        done = {(r["pair"], r["side"]): r for r in runs if "error" not in r}
        both = [p for p in range(1, pairs + 1) if (p, "PSPO") in done and (p, "PPO") in done]
        keys = ("seconds", "compile_s", "fit_s", "fits", "fit_share")
        med = {side: {k: median(done[p, side][k] for p in both) for k in keys} for side in ("PSPO", "PPO")}
        pspo_s, ppo_s = med["PSPO"]["seconds"], med["PPO"]["seconds"]
        out.append({"name": name, "pspo": shlex.join(["python", *pspo]), "ppo": shlex.join(["python", *ppo]),
                    "max_ratio": max_ratio, "max_seconds": max_seconds, "runs": runs, "pairs": both, "median": med,
                    "ratio": pspo_s / ppo_s if pspo_s and ppo_s else None,
                    "pair_ratios": [done[p, "PSPO"]["seconds"] / done[p, "PPO"]["seconds"] for p in both]})
    return out


# -- 3. start-up -----------------------------------------------------------------------------------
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


def whole_run_row(c: dict, r: dict) -> list:
    head = [c["name"], r["pair"], r["side"], f"{r['seconds']:.1f}"]
    if "error" in r:
        return head + [f"failed: {r['error']}"]
    return head + [r["epochs"], f"{r['wall_s']:.1f}", f"{r['compile_s']:.1f}",
                   f"{r['fits']}, {r['fit_s']:.1f} ({fmt(r['fit_share'], '.1%')})", f"{r['failed']} / {r['episodes']}"]


def build_report(ctx: dict) -> str:
    envs = ctx["envs"]
    L = ["# PSPO-JAX speed (issues 7, 17 and 23)", "",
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
         "Section 2 times whole runs.", ""]
    runs = [(env, r, key, label) for env, r in envs.items() for key, label, _ in r["variants"]]
    L += table(["env", "variant", "sps", "vs PPO", "sps without fits", "collect s/epoch", "update s/epoch",
                "collect steps/s", "(without fits)", "compile s total (measured)",
                "fits, blocked (measured)", "process s"], "ll" + "r" * 10, (training_row(*run) for run in runs))
    L += ["", "Commands (each with `--output-dir` a temporary directory, or one under --keep-runs):", ""]
    L += [f"- {env}, {label}: `{r['runs'][key]['command']}`" for env, r, key, label in runs]

    L += ["", "## 2. Whole runs side by side", ""]
    if ctx.get("whole"):
        L += ["Each comparison's PSPO and PPO commands run to the end as a user runs them (evaluation and "
              "checkpoints included, `--quiet`, `--output-dir` a temporary directory), one at a time, in pairs: "
              "PSPO first in odd pairs, PPO first in even ones. Seconds: process start to exit (imports, compiles, "
              "evaluation included); ratio = median PSPO seconds / median PPO seconds over the pairs where both "
              "finished; per pair: that pair's PSPO seconds / PPO seconds. Budget: "
              + (f"`{ctx['budget_override']}` (a quick check: the targets are not judged)." if ctx.get("budget_override")
                 else "each env's Table 2 epochs x 4000 steps."), ""]
        L += table(["comparison", "PSPO command", "PPO command", "pairs", "PSPO s (median)", "PPO s (median)",
                    "ratio", "per pair"], "lllrrrrl",
                   ([c["name"], f"`{c['pspo']}`", f"`{c['ppo']}`", len(c["pairs"]),
                     *(fmt(c["median"][side]["seconds"], ".1f") for side in ("PSPO", "PPO")),
                     fmt(c["ratio"], ".2f"), joined(c["pair_ratios"], ".2f")] for c in ctx["whole"]))
        L += ["", "Every run, in the order run (`wall_time`: the script's own clock from its first epoch to its last; "
              "fit share: sum(shield_fit_seconds) / the last wall_time):", ""]
        L += table(["comparison", "pair", "run", "process s", "epochs", "wall_time s", "compile s",
                    "fits, fit s (share)", "failed / episodes"], "lrlrrrrrl",
                   (whole_run_row(c, r) for c in ctx["whole"] for r in c["runs"]))
    else:
        L.append("Not measured in this run: `python benchmarks/speed.py --whole-runs 2` measures it (whole Table 2 "
                 "runs, tens of minutes a pair).")
    L.append("")
    if ctx.get("first_step"):
        L += ["## 3. Start-up", ""]
        L += [f"- Process start to the first env step of `python {shlex.join(cmd)}`, warm compilation cache: "
              f"median {fmt(median(ts), '.2f')} s ({joined(ts, '.2f')})" for cmd, ts in ctx["first_step"]]
        L.append("")

    L += ["## Targets (issues 7, 17 and 23)", "",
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


def whole_run_gap(c: dict) -> str:
    """Where a comparison's PSPO whole run spends its seconds beyond PPO's (medians over its pairs)."""
    pspo, ppo = c["median"]["PSPO"], c["median"]["PPO"]
    if pspo["seconds"] is None:
        return ""
    rest = [m["seconds"] - m["compile_s"] - m["fit_s"] for m in (pspo, ppo)]
    return (f"fitting {pspo['fit_s']:.1f} s of PSPO's {pspo['seconds']:.1f} s ({pspo['fits']:.0f} fits); compiles "
            f"{pspo['compile_s']:.1f} s against PPO's {ppo['compile_s']:.1f} s; the rest {rest[0]:.1f} s against "
            f"PPO's {rest[1]:.1f} s (collection and update: section 1)")


def whole_run_targets(ctx: dict) -> list[tuple[str, str, object, str]]:
    """Section 2's targets, judged at the Table 2 budget only (n/a with --epochs or --steps-per-epoch)."""
    out, judged = [], not ctx.get("budget_override")
    if not ctx.get("whole"):
        return [(f"whole runs (section 2): the user's command <= {TARGET_USER_OVER_PPO}x its PPO ablation, PSPO+ <= "
                 f"{TARGET_PLUS_OVER_PPO}x PPO on each env, `python pspo_discrete.py` under {TARGET_FULL_CARTPOLE_S:.0f} "
                 f"s, shield fitting <= {TARGET_FIT_SHARE:.0%} of a PSPO run's wall time", "n/a (not measured: "
                 "--whole-runs PAIRS)", None, "")]
    for c in ctx["whole"]:
        pspo_s, share = c["median"]["PSPO"]["seconds"], c["median"]["PSPO"]["fit_share"]
        if c["max_ratio"]:
            out.append((f"{c['name']}, `{c['pspo']}`: whole run <= {c['max_ratio']}x its PPO ablation's",
                        f"{fmt(pspo_s, '.1f')} / {fmt(c['median']['PPO']['seconds'], '.1f')} s = {fmt(c['ratio'], '.2f')}x",
                        meets(c["ratio"], c["max_ratio"], at_most=True) if judged else None, whole_run_gap(c)))
        if c["max_seconds"]:
            out.append((f"`{c['pspo']}` (the Table 2 budget) under {c['max_seconds']:.0f} s", f"{fmt(pspo_s, '.1f')} s",
                        meets(pspo_s, c["max_seconds"], at_most=True) if judged else None, whole_run_gap(c)))
        if c["median"]["PSPO"]["fits"]:
            out.append((f"{c['name']}: shield fitting <= {TARGET_FIT_SHARE:.0%} of the PSPO run's wall time",
                        fmt(share, ".1%"), meets(share, TARGET_FIT_SHARE, at_most=True) if judged else None,
                        "sklearn's fit of the whole memory, every N_ss_update episodes while failures arrive; "
                        f"{' '.join(FAST_FLAGS)} make it cheaper, and change the forest or when it takes effect"))
    return out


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
    out += whole_run_targets(ctx)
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
    add("--whole-runs", type=int, default=0, metavar="PAIRS", help="section 2: PAIRS pairs of whole runs of each "
        "comparison (the paper's CartPole run, the user's LunarLanderContinuous command and PSPO+, each against PPO; "
        "tens of minutes a pair at the Table 2 budget); 0 skips it")
    add("--epochs", type=int, help="section 2's runs: this many epochs instead of each env's Table 2 budget (a quick check)")
    add("--steps-per-epoch", type=int, help="section 2's runs: these steps per epoch instead of 4000 (a quick check)")
    add("--quick", action="store_true", help="smoke test: 1 measured epoch, one start-up timing")
    add("--timeout", type=float, default=1800.0, help="seconds allowed per training subprocess")
    add("--keep-runs", metavar="DIR", help="keep the training runs' directories under DIR (default: temporary, removed)")
    args = parser.parse_args(argv)
    try:  # minutes of work must not end in an unwritable file or an unknown env
        check_output_file(args.out)
        if args.keep_runs is not None:
            check_output_dir(args.keep_runs, "--keep-runs")
        env_specs = [(env, resolve_env(env, verbose=False)) for env in args.envs]
    except (ArgumentError, ValueError) as e:
        parser.error(str(e))
    if args.quick:
        args.measured_epochs = 1
    if args.measured_epochs < 1 or args.whole_runs < 0:
        parser.error("--measured-epochs must be >= 1, --whole-runs >= 0")

    t_start = time.perf_counter()
    python = os.path.relpath(sys.executable) if sys.executable.startswith(os.getcwd()) else sys.executable
    ctx = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "command": shlex.join([python, *sys.argv]),
           "platform": f"{platform.platform()}, {platform.machine()}, {cpu_description()}",
           "cpus": os.cpu_count(), "backend": jax.default_backend(),
           "load_before": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
           "versions": package_versions(), "measured": args.measured_epochs,
           "budget_override": shlex.join(budget_flags(args)), "defaults": {}, "envs": {}}
    for env, spec in env_specs:
        script = SCRIPT[spec.discrete]
        ctx["defaults"][script] = script_defaults(script)
        r = ctx["envs"][env] = {"gym_id": spec.gym_id, "variants": variants(spec), "runs": {}}
        for key, label, flags in r["variants"]:
            log(f"{env}: {label}")
            v = r["runs"][key] = run_script(script, env, flags, args)
            log(f"{env}: {label}: " + (v["error"] if "error" in v else f"{fmt(v['sps'])} sps")
                + f" ({v['process_seconds']:.0f} s)")

    ctx["whole"] = whole_runs(comparisons(env_specs), args.whole_runs, args) if args.whole_runs else []
    log("process start to the first env step")
    ctx["first_step"] = [(cmd, first_step_seconds(cmd, 1 if args.quick else 3, args.timeout)) for cmd in FIRST_STEP_RUNS]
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
