"""Bounded resources: does a training run's memory stay flat? Run by hand, never part of the tests.

Starts a training script as a subprocess, samples its resident set size (VmRSS from /proc) every
`--interval` seconds, and, from the run's metrics.csv, prints the RSS at the end of every epoch.
What should stay flat after the first epochs: the buffers are allocated once and reused, the
shield keeps a fixed-size safe reservoir (only unsafe samples grow, one row per failure), and the
padded forest grows only by doubling.

    python benchmarks/memory.py                                   # pspo_discrete.py on LunarLander-v2, 40 epochs
    python benchmarks/memory.py --script pspo_continuous.py --env-id InvertedPendulum-v2 --epochs 30
"""

from __future__ import annotations

import argparse
import csv
import glob
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except FileNotFoundError:
        return None
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--script", default="pspo_discrete.py")
    parser.add_argument("--env-id", default="LunarLander-v2")
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--interval", type=float, default=0.5, help="seconds between RSS samples")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    a = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, os.path.join(ROOT, a.script), "--env-id", a.env_id, "--epochs", str(a.epochs),
               "--quiet", "--eval-every", "0", "--checkpoint-every", "0", "--output-dir", tmp]
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        samples = []  # (time since start, RSS MB)
        start = time.perf_counter()
        while proc.poll() is None:
            value = rss_mb(proc.pid)
            if value is not None:
                samples.append((time.perf_counter() - start, value))
            time.sleep(a.interval)
        if proc.returncode != 0:
            sys.exit(f"error: {' '.join(cmd)} exited with {proc.returncode}")
        (metrics,) = glob.glob(os.path.join(tmp, "*", "metrics.csv"))
        with open(metrics) as f:
            rows = list(csv.DictReader(f))

    # metrics.csv's wall_time counts from the run directory's creation, a little after the process
    # started; align the epoch ends on the last sample instead (the process ends after the last row).
    offset = samples[-1][0] - float(rows[-1]["wall_time"])
    lines = [f"# Memory of `{a.script} --env-id {a.env_id} --epochs {a.epochs}`", "",
             f"`python benchmarks/memory.py --script {a.script} --env-id {a.env_id} --epochs {a.epochs}`", "",
             "| epoch | RSS (MB) at its end | shield memory rows | unsafe rows |", "|---:|---:|---:|---:|"]
    for r in rows:
        t = float(r["wall_time"]) + offset
        rss = min(samples, key=lambda s: abs(s[0] - t))[1]
        lines.append(f"| {r['epoch']} | {rss:.0f} | {r.get('shield_memory', '')} | {r.get('shield_unsafe_samples', '')} |")
    peak = max(s[1] for s in samples)
    third = [s[1] for s in samples if s[0] > samples[-1][0] / 3]
    lines += ["", f"peak RSS {peak:.0f} MB; over the last two thirds of the run RSS ranged "
                  f"{min(third):.0f}-{max(third):.0f} MB"]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
