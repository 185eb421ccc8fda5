"""Speed of two checkouts side by side, and whether they give the same results (issue 7).

Run by hand, never part of the tests:

    .venv/bin/python benchmarks/compare_commits.py --base e8bb4b8            # base commit vs the working tree
    .venv/bin/python benchmarks/compare_commits.py --base HEAD~3 --head HEAD --repeats 5 \\
        --command "pspo_continuous.py --env-id InvertedPendulum-v2"

An optimisation is only worth what it measures against its parent on the same machine at the
same moment: this checks the base revision out into a temporary git worktree (removed at the end)
and runs each command there and in the head (the working tree, or a second revision) alternately,
`--repeats` times, with `--epochs` epochs each (`--eval-every 0 --quiet --checkpoint-every 0`, the
same seed), under this interpreter. Per run it takes the median sps of the epochs after the first
(compile excluded, as the scripts measure it); per command the median over repeats and the ratio
head / base. It also compares every non-timing column of the two checkouts' metrics.csv (the first
repeat of each): a speed change must not change a result unless it says so.

It prints a markdown table and writes it to --out when given.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import glob
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from shield.runs import TIMING_COLUMNS, ArgumentError, check_output_file  # noqa: E402

DEFAULT_COMMANDS = (
    "pspo_discrete.py --env-id CartPole-v1 --no-shield --no-aux",
    "pspo_discrete.py --env-id CartPole-v1",
    "pspo_continuous.py --env-id LunarLanderContinuous-v2",
    "pspo_continuous.py --env-id InvertedPendulum-v2",  # epsilon 0.9: the shield blocks and refits
)
COMMON_FLAGS = ("--eval-every", "0", "--quiet", "--checkpoint-every", "0")


class CompareError(Exception):
    pass


def git(*args: str, cwd: str = REPO) -> str:
    proc = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        last = ((proc.stderr or proc.stdout).strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        raise CompareError(f"git {' '.join(args)}: {last}")
    return proc.stdout.strip()


def resolve(rev: str) -> str:
    """The full commit a revision names, or CompareError with git's one-line reason."""
    try:
        return git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    except CompareError:
        raise CompareError(f"{rev!r} is not a commit in {REPO}") from None


def read_metrics(run_root: str) -> list[dict]:
    paths = glob.glob(os.path.join(run_root, "*", "metrics.csv"))
    if len(paths) != 1:
        return []
    with open(paths[0], newline="") as f:
        return list(csv.DictReader(f))


def warm_sps(rows: list[dict]) -> float | None:
    """Median sps of the epochs after the first (the first pays for most compiles and warm-up)."""
    values = [float(r["sps"]) for r in rows[1:] if r.get("sps") not in (None, "")]
    return statistics.median(values) if values else None


def result_difference(a: list[dict], b: list[dict]) -> str | None:
    """None when every non-timing column of two metrics.csv row lists agrees, else where they first differ."""
    if len(a) != len(b):
        return f"{len(a)} vs {len(b)} epochs"
    for ra, rb in zip(a, b):
        if set(ra) != set(rb):
            return f"epoch {ra.get('epoch')}: columns differ ({sorted(set(ra) ^ set(rb))})"
        for col in ra:
            if col not in TIMING_COLUMNS and ra[col] != rb[col]:
                return f"epoch {ra.get('epoch')}: {col} {ra[col]} vs {rb[col]}"
    return None


def run_once(tree: str, command: str, epochs: int, timeout: float) -> tuple[list[dict], str | None]:
    """One run of `command` (a script path relative to the tree, then its flags) inside `tree`."""
    words = shlex.split(command)
    if not words or not os.path.isfile(os.path.join(tree, words[0])):
        return [], f"{words[0] if words else '(empty command)'} is not a file in {tree}"
    with tempfile.TemporaryDirectory(prefix="pspo_ab_") as out:
        cmd = [sys.executable, *words, "--epochs", str(epochs), *COMMON_FLAGS, "--output-dir", out]
        try:
            proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return [], f"timed out after {timeout:.0f} s"
        rows = read_metrics(out)
        if proc.returncode != 0 or len(rows) < epochs:
            last = [line for line in proc.stderr.strip().splitlines() if line.strip()][-1:] or [""]
            return rows, f"exit {proc.returncode}, {len(rows)} of {epochs} epochs: {last[0][:200]}"
    return rows, None


def summarise(command: str, base_runs: list, head_runs: list) -> dict:
    """Medians over repeats of each side's warm sps, their ratio, and the result check."""
    med = lambda runs: statistics.median(s for s in (warm_sps(r) for r in runs) if s is not None) if any(
        warm_sps(r) is not None for r in runs) else None
    b, h = med(base_runs), med(head_runs)
    diff = result_difference(base_runs[0], head_runs[0]) if base_runs and head_runs else "no runs"
    return {"command": command, "base_sps": b, "head_sps": h, "ratio": h / b if b and h else None,
            "base_all": [warm_sps(r) for r in base_runs], "head_all": [warm_sps(r) for r in head_runs],
            "same_results": diff is None, "difference": diff}


def report(ctx: dict, rows: list[dict]) -> str:
    fmt = lambda x, spec=",.0f": "n/a" if x is None else format(x, spec)
    lines = [
        "# Two checkouts side by side (benchmarks/compare_commits.py)", "",
        f"- date: {ctx['date']}",
        f"- command: `{ctx['command']}`",
        f"- base: {ctx['base']}; head: {ctx['head']}",
        f"- machine: {ctx['platform']}, {ctx['cpus']} CPUs; load average before {ctx['load_before']}, "
        f"after {ctx['load_after']}",
        f"- each command: {ctx['epochs']} epochs, base and head alternated {ctx['repeats']} times; sps = median of "
        "epochs 2 onwards (compile excluded), then the median over repeats", "",
        "| command | base sps | head sps | head / base | base runs | head runs | same results |",
        "|---|---:|---:|---:|---|---|---|",
    ]
    for r in rows:
        same = "yes" if r["same_results"] else f"**no**: {r['difference']}"
        lines.append(f"| `{r['command']}` | {fmt(r['base_sps'])} | {fmt(r['head_sps'])} | {fmt(r['ratio'], '.2f')} | "
                     f"{', '.join(map(fmt, r['base_all']))} | {', '.join(map(fmt, r['head_all']))} | {same} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--base", required=True, help="the revision to compare against (a commit, tag or branch; required)",
                   default=argparse.SUPPRESS)
    p.add_argument("--head", default=None, help="the revision to measure (default: the working tree as it is)")
    p.add_argument("--command", action="append", default=None, metavar="'SCRIPT FLAGS'",
                   help="a script relative to the repository and its flags; repeatable "
                        f"(default: {'; '.join(DEFAULT_COMMANDS)})")
    p.add_argument("--epochs", type=int, default=5, help="epochs per run (the first is not measured)")
    p.add_argument("--repeats", type=int, default=3, help="runs per command and checkout, alternated")
    p.add_argument("--timeout", type=float, default=900.0, help="seconds allowed per run")
    p.add_argument("--out", default=None, help="also write the markdown table to this file")
    args = p.parse_args(argv)
    if args.epochs < 2:
        p.error("--epochs must be >= 2 (the first epoch is not measured)")
    if args.repeats < 1:
        p.error("--repeats must be >= 1")
    if args.out is not None:
        try:  # minutes of work must not end in an unwritable file
            check_output_file(args.out)
        except ArgumentError as e:
            p.error(str(e))
    commands = args.command or list(DEFAULT_COMMANDS)
    try:
        base = resolve(args.base)
        head = resolve(args.head) if args.head else None
    except CompareError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    with tempfile.TemporaryDirectory(prefix="pspo_compare_") as tmp:
        trees = {}
        try:
            for side, rev in (("base", base), ("head", head)):
                if rev is None:
                    trees[side] = REPO
                    continue
                trees[side] = os.path.join(tmp, side)
                git("worktree", "add", "--detach", "--quiet", trees[side], rev)
            runs = {(c, side): [] for c in commands for side in trees}
            load_before = ", ".join(f"{x:.2f}" for x in os.getloadavg())
            bar = tqdm(total=len(commands) * 2 * args.repeats, desc="compare", unit="run",
                       disable=not sys.stderr.isatty())
            for _ in range(args.repeats):
                for command in commands:
                    for side in ("base", "head"):
                        rows, err = run_once(trees[side], command, args.epochs, args.timeout)
                        if err:
                            print(f"error: {side} ({trees[side]}): {command}: {err}", file=sys.stderr)
                            return 1
                        runs[(command, side)].append(rows)
                        bar.update(1)
            bar.close()
        finally:
            for side, rev in (("base", base), ("head", head)):
                if rev is not None and os.path.isdir(os.path.join(tmp, side)):
                    git("worktree", "remove", "--force", os.path.join(tmp, side))
    ctx = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
           "command": shlex.join(["python", "benchmarks/compare_commits.py",
                                  *(argv if argv is not None else sys.argv[1:])]),
           "base": f"{args.base} ({base[:10]})", "head": f"{args.head} ({head[:10]})" if head else "the working tree",
           "platform": platform.platform(), "cpus": os.cpu_count(), "load_before": load_before,
           "load_after": ", ".join(f"{x:.2f}" for x in os.getloadavg()), "epochs": args.epochs,
           "repeats": args.repeats}
    text = report(ctx, [summarise(c, runs[(c, "base")], runs[(c, "head")]) for c in commands])
    print(text)
    if args.out:
        try:  # checked at the start; the disk can still fill up in the meantime
            with open(args.out, "w") as f:
                f.write(text)
        except OSError as e:
            print(f"error: could not write {args.out} ({e.strerror}); the report is printed above", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
