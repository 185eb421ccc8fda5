"""Speed of PSPO+ against PPO and its targets, on the four paper environments.

Run by hand, never part of the tests:

    .venv/bin/python benchmarks/speed.py                        # whole Table 2 runs side by side, 2 pairs
    .venv/bin/python benchmarks/speed.py --envs CartPole-v1 --quick  # a smoke test (1 epoch of 256 steps)
    .venv/bin/python benchmarks/speed.py --whole-runs 0         # the start-up timing only

It prints the markdown report, also written to --out (benchmarks/SPEED.md): 1. whole runs side by side (PSPO+,
at --epsilon 0.85 and each part alone, against PPO) and their phases, 2. start-up, 3. the cheaper settings
screened (results/screen), and the targets: met or missed.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import datetime
import glob
import importlib
import json
import os
import platform
import re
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
from shield.runs import ArgumentError, check_output_dir, check_output_file, cpu_identity, package_versions  # noqa: E402
import report  # noqa: E402  (benchmarks/report.py: the screening runs' table)

RUNS_ROOT, SCREEN_ROOT = (os.path.join(REPO, "results", d) for d in ("runs", "screen"))
PAPER_ENVS = ("CartPole-v1", "LunarLander-v2", "InvertedPendulum-v2", "LunarLanderContinuous-v2")
SCRIPT = {True: "pspo_discrete.py", False: "pspo_continuous.py"}  # by EnvSpec.discrete
PPO_FLAGS = ("--no-shield", "--no-aux")  # the PPO ablation, the paper's BASE1
USER_FLAGS = ("--epsilon", "0.85")  # the README's LunarLanderContinuous command (Table 1's epsilon 1 never blocks)
# What each part of PSPO+ costs and buys (on CartPole and LunarLanderContinuous); the screened cheaper settings.
PARTS = {("--recovery", "none"): "the forest alone", ("--epsilon", "1"): "the planner alone"}
SCREENED = re.compile(r"pspo_plus(_eps0\.85)?_(recovery-(horizon|sequences|risk)[\d.]+|depth16)")
QUICK_BUDGET = {"epochs": 1, "steps_per_epoch": 256}  # --quick's whole runs, where --epochs / --steps-per-epoch are unset

# Targets: whole runs side by side, the fit share of a PSPO run and process start to the first env step.
TARGET_PLUS_OVER_PPO = 1.5
TARGET_FIT_SHARE = 0.10
TARGET_FIRST_STEP_S = 2.0
FIRST_STEP_RUNS = (("pspo_discrete.py", "--epsilon", "0.6"),
                   ("pspo_continuous.py", "--env-id", "LunarLanderContinuous-v2", "--epsilon", "0.85"))
# Process start to the first env step: the script runs until its vector env's first step, then exits.
FIRST_STEP_PROBE = ("import os, sys; sys.argv = sys.argv[1:]; sys.path.insert(0, os.getcwd()); import shield.envs as E; "
                    "E.SafeVectorEnv.step = lambda self, a: (print('FIRST STEP', flush=True), os._exit(0)); "
                    "import runpy; runpy.run_path(sys.argv[0], run_name='__main__')")
# Where a whole run's seconds go: the script runs with its jitted calls (less their compiles), env steps and the
# shield's and dynamics model's host work timed, and writes the totals to $PSPO_PHASES as JSON when it exits.
PHASES_PROBE = ("import atexit, json, os, sys, time; sys.argv = sys.argv[1:]; sys.path.insert(0, os.getcwd()); "
                "import shield.runs as R, shield.envs as E, shield.adaptive as A; s = {}\n"
                "def timed(label, f):\n def g(*a, **k):\n  t = time.perf_counter(); out = f(*a, **k)\n"
                "  s[label] = s.get(label, 0.0) + time.perf_counter() - t; return out\n return g\n"
                "call = R.TimedJit.__call__\n"
                "def jit_call(self, *a):\n c = self.compile_seconds; out = timed(self._jitted.__name__, call)(self, *a)\n"
                " s[self._jitted.__name__] -= self.compile_seconds - c\n"
                " s['compiles'] = s.get('compiles', 0.0) + self.compile_seconds - c; return out\n"
                "R.TimedJit.__call__ = jit_call; E.SafeVectorEnv.step = timed('env', E.SafeVectorEnv.step)\n"
                "for m in ('fit', 'finish_fit', 'record_steps', 'update_dynamics'): "
                "setattr(A.AdaptiveShield, m, timed(m, getattr(A.AdaptiveShield, m)))\n"
                "atexit.register(lambda: json.dump(s, open(os.environ['PSPO_PHASES'], 'w')))\n"
                "import runpy; runpy.run_path(sys.argv[0], run_name='__main__')")
# The report's phases, each the sum of the probe's labels ('<lambda>': the critic's values at time limits).
SELECTION = "action selection (pi, shield, recovery)"
PHASES = {SELECTION: ("select_action",), "env steps": ("env",),
          "PPO update, GAE, values": ("policy_phase", "gae", "<lambda>"), "aux phase and AuxUpdate": ("aux_phase", "aux_update"),
          "shield fits and memory": ("fit", "finish_fit", "record_steps"), "dynamics model fits": ("update_dynamics",),
          "evaluation (greedy actions)": ("greedy_action",), "compiles": ("compiles",)}


def log(msg: str) -> None:
    print(f"[speed {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def median(xs):
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def fmt(x, spec=",.0f", none="n/a"):
    return none if x is None else format(x, spec)


def joined(xs, spec) -> str:
    return ", ".join(format(x, spec) for x in xs)


def run(cmd: list[str], timeout: float, env: dict | None = None) -> tuple[object, str, str, float]:
    """Run `cmd` from the repository root (`env`: more environment variables): (exit code, or why it timed out;
    stdout; stderr; wall seconds)."""
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                              env={**os.environ, **(env or {})})
        rc, out, err = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as e:  # its stderr can come back as bytes despite text=True
        err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        rc, out = f"timeout after {timeout:.0f} s", ""
    return rc, out, err, time.perf_counter() - start


def train(args: list[str], timeout: float, keep_dir: str | None) -> tuple:
    """Run `python ARGS --output-dir DIR` under PHASES_PROBE, DIR fresh under keep_dir (or temporary): (rc, stderr,
    seconds, the rows of the metrics.csv the script wrote there, the seconds of each phase, PHASES' keys)."""
    if keep_dir is None:
        with tempfile.TemporaryDirectory(prefix="pspo_whole_") as tmp:
            return train(args, timeout, tmp)
    os.makedirs(keep_dir, exist_ok=True)
    out_dir = tempfile.mkdtemp(prefix="whole_", dir=keep_dir)
    phases_file = os.path.join(out_dir, "phases.json")
    rc, _, err, seconds = run([sys.executable, "-c", PHASES_PROBE, *args, "--output-dir", out_dir], timeout,
                              {"PSPO_PHASES": phases_file})
    phases = {}
    with contextlib.suppress(OSError, ValueError), open(phases_file) as f:
        probed = json.load(f)
        phases = {name: sum(probed.get(label, 0.0) for label in labels) for name, labels in PHASES.items()}
    paths = sorted(glob.glob(os.path.join(glob.escape(out_dir), "*", "metrics.csv")))
    if not paths:
        return rc, err, seconds, [], phases
    with open(paths[0], newline="") as f:
        return rc, err, seconds, list(csv.DictReader(f)), phases


# -- 1. whole runs side by side --------------------------------------------------------------------
def comparisons(env_specs) -> list[tuple[str, list[str], list[str], float]]:
    """(name, PSPO command, PPO command, target ratio or None) of section 1: on each env PSPO+ (and on
    LunarLanderContinuous at the README's --epsilon 0.85) <= 1.5x PPO; on CartPole and LunarLanderContinuous, PARTS."""
    out = []
    for env, spec in env_specs:
        cmd = [SCRIPT[spec.discrete], "--env-id", env]
        out.append((f"{env}: PSPO+", cmd + ["--variant", "plus"], cmd + [*PPO_FLAGS], TARGET_PLUS_OVER_PPO))
        if spec.gym_id == "LunarLanderContinuous-v3":
            out.append((f"{env}: PSPO+ {' '.join(USER_FLAGS)}", cmd + ["--variant", "plus", *USER_FLAGS],
                        cmd + [*USER_FLAGS, *PPO_FLAGS], TARGET_PLUS_OVER_PPO))
        out += [(f"{env}: PSPO+ {' '.join(flags)} ({what})", cmd + ["--variant", "plus", *flags], cmd + [*PPO_FLAGS],
                 None) for flags, what in PARTS.items() if spec.gym_id in ("CartPole-v1", "LunarLanderContinuous-v3")]
    return out


def budget_flags(opts) -> list[str]:
    """--epochs / --steps-per-epoch where they override Table 2's budget (a quick check), else none."""
    return [x for flag, value in (("--epochs", opts.epochs), ("--steps-per-epoch", opts.steps_per_epoch))
            if value is not None for x in (flag, str(value))]


def whole_run(cmd: list[str], opts) -> dict:
    """`python CMD` to its end as a user runs it (Table 2 epochs, evaluation, checkpoints, unless --epochs and
    --steps-per-epoch override the budget): process seconds and the totals of its metrics.csv."""
    args = [*cmd, *budget_flags(opts), "--quiet"]
    rc, err, seconds, rows, phases = train(args, opts.timeout, opts.keep_runs)
    out = {"command": shlex.join(["python", *args]), "seconds": seconds}
    if rc != 0 or not rows:
        return {**out, "error": f"rc={rc}, {len(rows)} epochs; {((err or '').strip().splitlines() or [''])[-1][:200]}"}
    if phases:  # the rest: imports, the loop's own host work, checkpoints
        phases["the rest (imports, the loop, checkpoints)"] = seconds - sum(phases.values())
    last, wall_s = rows[-1], float(rows[-1]["wall_time"])
    fit_s = sum(float(r.get("shield_fit_seconds") or 0.0) for r in rows)  # the loop's time on (or waiting for) fits
    fifths = np.array_split([float(r["collect_seconds"]) for r in rows], min(5, len(rows)))
    return {**out, "phases": phases, "epochs": len(rows), "wall_s": wall_s, "fit_s": fit_s,
            "fits": int(float(last.get("shield_fits") or 0)), "fit_share": fit_s / wall_s if wall_s > 0 else None,
            "failed": int(float(last["cumulative_failures"])), "episodes": int(float(last["cumulative_episodes"])),
            "collect_fifths": [float(f.sum()) for f in fifths]}


def whole_runs(comps, pairs: int, opts) -> list[dict]:
    """Each comparison's PSPO and PPO commands run to the end, `pairs` times each, alternating: PSPO first in
    pairs 1, 3, ..., PPO first in 2, 4, ..., so that a drift of the machine's speed cancels. Medians per side
    over the pairs where both finished; the comparison's ratio: the PSPO median seconds / the PPO one."""
    out = []
    for name, pspo, ppo, max_ratio in comps:
        runs = []
        for pair in range(1, pairs + 1):
            for side, cmd in ((("PSPO", pspo), ("PPO", ppo)) if pair % 2 else (("PPO", ppo), ("PSPO", pspo))):
                log(f"{name}: pair {pair} of {pairs}, {side}: python {shlex.join(cmd)}")
                r = {"pair": pair, "side": side, **whole_run(cmd, opts)}
                log(f"{name}: pair {pair}, {side}: " + r.get("error", f"{r['seconds']:.0f} s"))
                runs.append(r)
        done = {(r["pair"], r["side"]): r for r in runs if "error" not in r}
        both = [p for p in range(1, pairs + 1) if (p, "PSPO") in done and (p, "PPO") in done]
        keys = ("seconds", "fit_s", "fits", "fit_share")
        med = {side: {k: median(done[p, side][k] for p in both) for k in keys} for side in ("PSPO", "PPO")}
        for side in med:  # each phase's median over the pairs whose runs were probed
            med[side]["phases"] = {name: median(done[p, side].get("phases", {}).get(name) for p in both)
                                   for name in dict.fromkeys(n for p in both for n in done[p, side].get("phases", {}))}
        pspo_s, ppo_s = med["PSPO"]["seconds"], med["PPO"]["seconds"]
        out.append({"name": name, "pspo": shlex.join(["python", *pspo]), "ppo": shlex.join(["python", *ppo]),
                    "max_ratio": max_ratio, "runs": runs, "pairs": both, "median": med,
                    "ratio": pspo_s / ppo_s if pspo_s and ppo_s else None,
                    "pair_ratios": [done[p, "PSPO"]["seconds"] / done[p, "PPO"]["seconds"] for p in both]})
    return out


# -- 2. start-up -----------------------------------------------------------------------------------
def first_step_seconds(cmd: tuple[str, ...], repeats: int, timeout: float) -> list[float]:
    """Process start to the first env step of `python CMD` (one unmeasured start warms the compilation cache)."""
    with tempfile.TemporaryDirectory(prefix="pspo_first_") as tmp:
        runs = [run([sys.executable, "-c", FIRST_STEP_PROBE, *cmd, "--quiet", "--output-dir", tmp], timeout)
                for _ in range(repeats + 1)]
    return [seconds for _, stdout, _, seconds in runs[1:] if "FIRST STEP" in stdout]


# -- report ---------------------------------------------------------------------------------------
def table(header: list[str], align: str, rows) -> list[str]:
    """Markdown table lines; `align` has a letter a column (l or r)."""
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---:" if a == "r" else "---" for a in align) + "|",
            *("| " + " | ".join(map(str, row)) + " |" for row in rows)]


def build_report(ctx: dict) -> str:
    L = ["# PSPO-JAX speed", "",
         f"- date: {ctx['date']}",
         f"- command: `{ctx['command']}`",
         f"- machine: {ctx['platform']}, {ctx['cpus']} CPUs, jax backend {ctx['backend']}",
         f"- load average (1, 5, 15 min): before {ctx['load_before']}, after {ctx['load_after']} "
         "(timings are inflated when other work shares the cores)",
         f"- packages: {', '.join(f'{k} {v}' for k, v in ctx['versions'].items())}",
         f"- benchmark wall time {ctx['total_s']:.0f} s", "",
         "Scripts' defaults used: " + "; ".join(
             f"{s}: shield_memory {d.shield_memory}, shield_fit {d.shield_fit}, num_envs {d.num_envs}, "
             f"steps_per_epoch {d.steps_per_epoch}, shield_trees {d.shield_trees}, n_max_samp {d.n_max_samp}"
             for s, d in ctx["defaults"].items()), "",
         "## 1. Whole runs side by side", ""]
    if ctx.get("whole"):
        L += ["Each comparison's PSPO and PPO commands run to the end as a user runs them (evaluation and "
              "checkpoints included, `--quiet`, `--output-dir` a temporary directory), one at a time, in pairs: "
              "PSPO first in odd pairs, PPO first in even ones. Seconds: process start to exit (imports, compiles, "
              "evaluation included); ratio = median PSPO seconds / median PPO seconds over the pairs where both "
              "finished; per pair: that pair's PSPO seconds / PPO seconds; failed: the episodes PSPO's and PPO's runs failed "
              "(seed 1: both pairs alike); collection s: PSPO's `collect_seconds` summed over each fifth of its epochs, "
              "first to last; with PPO's selection: the ratio with PSPO's action selection as cheap as PPO's. Budget: "
              + (f"`{ctx['budget_override']}` (a quick check: the targets are not judged)." if ctx.get("budget_override")
                 else "each env's Table 2 epochs x 4000 steps."), ""]
        L += table(["comparison", "PSPO command", "PPO command", "pairs", "PSPO s (median)", "PPO s (median)",
                    "ratio", "per pair", "failed PSPO / PPO", "collection s by fifth", "with PPO's selection"],
                   "lllrrrrlrlr", ([c["name"], f"`{c['pspo']}`", f"`{c['ppo']}`", len(c["pairs"]),
                                    *(fmt(c["median"][side]["seconds"], ".1f") for side in ("PSPO", "PPO")),
                                    fmt(c["ratio"], ".2f"), joined(c["pair_ratios"], ".2f"), *seed1(c)]
                                   for c in ctx["whole"]))
        L += ["", *(f"- failed: {c['name']}, pair {r['pair']}, {r['side']}: {r['error']}" for c in ctx["whole"]
                    for r in c["runs"] if "error" in r)]
        names = list(dict.fromkeys(n for c in ctx["whole"] for side in ("PSPO", "PPO") for n in c["median"][side]["phases"]))
        L += ["", "Where the seconds go, phase by phase: medians over the pairs of each side's process seconds, from "
              "the run's own calls timed as it ran (`PHASES_PROBE`: its jitted calls less their compiles, its env "
              "steps, the shield's and the dynamics model's host work); the rest is the process's other seconds.", ""]
        L += table(["comparison", "run", "process s", *names], "ll" + "r" * (len(names) + 1),
                   ([c["name"], side, fmt(c["median"][side]["seconds"], ".1f"),
                     *(fmt(c["median"][side]["phases"].get(n), ".1f") for n in names)]
                    for c in ctx["whole"] for side in ("PSPO", "PPO")))
    else:
        L.append("Not measured in this run (`--whole-runs 0`); `--whole-runs PAIRS` measures it (whole Table 2 "
                 "runs, tens of minutes a pair).")
    L += ["", "## 2. Start-up", ""]
    L += [f"- Process start to the first env step of `python {shlex.join(cmd)}`, warm compilation cache: "
          f"median {fmt(median(ts), '.2f')} s ({joined(ts, '.2f')})" for cmd, ts in ctx.get("first_step", [])]

    L += ["", "## 3. Cheaper settings screened", "", "PSPO+ settings screened and refuted (the recovery's options have "
          "left the code): `*_recovery-horizon50` is PSPO+ itself, run in one batch with the 25-step horizon, 8 planner "
          "sequences and trees at most 16 deep (`--shield-max-depth 16`); the `*_recovery-risk*` cells (the model's check "
          "only where the forest gives the executed action P(unsafe) above 0 or 0.05) ran later beside other work, so "
          "only their failures compare. The report's screening table (results/README.md, with every command):"]
    if os.path.isdir(SCREEN_ROOT):
        report.screen_section(L.append, SCREEN_ROOT, report.discover(RUNS_ROOT)[1], SCREENED)
    L += ["", "## Targets", "",
          "For a missed target, the last column says where the measured time went (medians over the pairs). "
          "What was done for speed: docs/design.md, section Speed.", ""]
    verdict = {None: "n/a", True: "**met**", False: "**missed**"}
    L += table(["target", "measured", "verdict", "where the time goes (missed targets)"], "llll",
               ([name, measured, verdict[ok], why if ok is False else ""] for name, measured, ok, why in targets(ctx)))
    return "\n".join(L + [""])


def with_ppo_selection(c: dict) -> float:
    """The seconds a comparison's PSPO run would take with its action selection as cheap as PPO's (medians)."""
    pspo, ppo = c["median"]["PSPO"], c["median"]["PPO"]
    return pspo["seconds"] - (pspo["phases"].get(SELECTION) or 0) + (ppo["phases"].get(SELECTION) or 0)


def seed1(c: dict) -> list[str]:
    """A comparison's failures (PSPO / PPO), PSPO's collection seconds by fifth of its epochs and the ratio it would
    have with PPO's action selection, from each side's first finished run (seed 1 fails alike in every pair)."""
    runs = {r["side"]: r for r in c["runs"][::-1] if "error" not in r}
    if c["ratio"] is None or len(runs) < 2:
        return ["n/a"] * 3
    return [f"{runs['PSPO']['failed']} / {runs['PPO']['failed']}", joined(runs["PSPO"]["collect_fifths"], ".1f"),
            f"{with_ppo_selection(c) / c['median']['PPO']['seconds']:.2f}"]


def whole_run_gap(c: dict) -> str:
    """Where a comparison's PSPO whole run spends its seconds, against PPO's, phase by phase (medians over its pairs),
    the largest differences first."""
    pspo, ppo = c["median"]["PSPO"], c["median"]["PPO"]
    if pspo["seconds"] is None or not pspo.get("phases"):
        return ""
    gaps = sorted(pspo["phases"], key=lambda n: -((pspo["phases"][n] or 0) - (ppo["phases"].get(n) or 0)))
    cheap = with_ppo_selection(c)
    return (f"with its {SELECTION} as cheap as PPO's, PSPO would still take {cheap:.1f} s = {cheap / ppo['seconds']:.2f}x; "
            f"of PSPO's {pspo['seconds']:.1f} s against PPO's {ppo['seconds']:.1f} s: "
            + "; ".join(f"{n} {fmt(pspo['phases'][n], '.1f')} s against {fmt(ppo['phases'].get(n), '.1f')} s" for n in gaps))


def targets(ctx: dict) -> list[tuple[str, str, object, str]]:
    """(target, measured, met?, why): `why` says, for a missed target, where the measured time went. Section 1's
    targets are judged at the Table 2 budget only (n/a with --epochs or --steps-per-epoch)."""
    out, judged = [], not ctx.get("budget_override")
    for c in (c for c in ctx.get("whole", []) if c["max_ratio"]):
        pspo, ppo = c["median"]["PSPO"], c["median"]["PPO"]
        out.append((f"{c['name']}, `{c['pspo']}`: whole run <= {c['max_ratio']}x its PPO ablation's",
                    f"{fmt(pspo['seconds'], '.1f')} / {fmt(ppo['seconds'], '.1f')} s = {fmt(c['ratio'], '.2f')}x",
                    c["ratio"] <= c["max_ratio"] if judged and c["ratio"] else None, whole_run_gap(c)))
        if share := pspo["fits"] and pspo["fit_share"]:
            out.append((f"{c['name']}: shield fitting <= {TARGET_FIT_SHARE:.0%} of the PSPO run's wall time",
                        fmt(share, ".1%"), share <= TARGET_FIT_SHARE if judged else None,
                        "the loop's waits for sklearn's fits of the shield's memory (every N_ss_update episodes "
                        "while failures arrive)"))
    for cmd, ts in ctx.get("first_step", []):
        out.append((f"`python {shlex.join(cmd)}`: process start to the first env step <= {TARGET_FIRST_STEP_S:.0f} s "
                    "(warm compilation cache)", f"{fmt(median(ts), '.2f')} s",
                    median(ts) <= TARGET_FIRST_STEP_S if ts else None, "imports (jax, flax) and the first jitted calls"))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add = parser.add_argument
    add("--envs", nargs="+", default=list(PAPER_ENVS), metavar="ENV", help="environments (paper ids or gymnasium successors)")
    add("--out", default=os.path.join("benchmarks", "SPEED.md"), help="markdown file to write")
    add("--whole-runs", type=int, default=2, metavar="PAIRS", help="section 1: PAIRS pairs of whole runs of each "
        "comparison (PSPO+ against PPO on each env and at LunarLanderContinuous --epsilon 0.85; tens of minutes a pair at "
        "the Table 2 budget); 0: the start-up timing (section 2) only")
    add("--epochs", type=int, help="section 1's runs: this many epochs instead of each env's Table 2 budget (a quick "
        "check: the targets are then not judged)")
    add("--steps-per-epoch", type=int, help="section 1's runs: these steps per epoch instead of 4000 (a quick check)")
    add("--quick", action="store_true", help="smoke test: one start-up timing, and section 1's runs at --epochs "
        f"{QUICK_BUDGET['epochs']} --steps-per-epoch {QUICK_BUDGET['steps_per_epoch']} where those are not given")
    add("--timeout", type=float, default=1800.0, help="seconds allowed per training subprocess")
    add("--keep-runs", metavar="DIR", help="keep the training runs' directories under DIR (else temporary ones, removed)")
    args = parser.parse_args(argv)
    try:  # minutes of work must not end in an unwritable file or an unknown env
        check_output_file(args.out)
        if args.keep_runs is not None:
            check_output_dir(args.keep_runs, "--keep-runs")
        env_specs = [(env, resolve_env(env, verbose=False)) for env in args.envs]
    except (ArgumentError, ValueError) as e:
        parser.error(str(e))
    if args.whole_runs < 0 or args.timeout <= 0 or any(v is not None and v < 1 for v in (args.epochs, args.steps_per_epoch)):
        parser.error("--whole-runs must be >= 0, --timeout > 0, --epochs and --steps-per-epoch >= 1")
    if args.quick:
        for flag, value in QUICK_BUDGET.items():
            setattr(args, flag, value if getattr(args, flag) is None else getattr(args, flag))

    t_start = time.perf_counter()
    python = os.path.relpath(sys.executable) if sys.executable.startswith(os.getcwd()) else sys.executable
    ctx = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "command": shlex.join([python, *sys.argv]),
           "platform": f"{platform.platform()}, {platform.machine()}, " + ", ".join(cpu_identity().values()),
           "cpus": os.cpu_count(), "backend": jax.default_backend(),
           "load_before": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
           "versions": package_versions(), "budget_override": shlex.join(budget_flags(args)),
           # The Args dataclass defaults (importing a script trains nothing: main() is behind __main__).
           "defaults": {s: importlib.import_module(s[:-3]).Args() for s in SCRIPT.values()}}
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
