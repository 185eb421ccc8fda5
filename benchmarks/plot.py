"""Plot your own runs: cumulative failures and episodic return vs epoch, one curve per run, one PNG.

    python benchmarks/plot.py runs/*                                    # -> runs.png
    python benchmarks/plot.py results/runs/CartPole-v1 --group --out cartpole.png

Run directories (metrics.csv and config.json) are searched for under the paths. One row of two panels per env; a
curve's label: its script, the arguments that differ between that env's runs, its seed. --group: runs that differ
only by seed make one curve (mean, min-max band). Runs in progress are drawn as far as they go. Bad input: one
`error:` line on stderr, exit status 2.
"""

import argparse
import csv
import json
import os
import sys

from report import YLABELS, _plot_lines, env_rank, read_metrics

COLUMNS = ("cumulative_failures", "episodic_return")
IGNORED = {"--seed", "--output-dir", "--quiet", "--resume", "--track", "--env-id", "--checkpoint-every",
           "--wandb-project-name", "--wandb-entity"}  # where and how a run was written: never in a label


class PlotError(Exception):
    """Bad input: one line on stderr, exit status 2."""


def find_runs(paths) -> list[str]:
    """Every run directory at or under `paths`, each once, in order."""
    found = []
    for p in paths:
        if not os.path.exists(p):
            raise PlotError(f"{p} does not exist")
        found += [os.path.realpath(d) for d, _, files in sorted(os.walk(p))
                  if {"metrics.csv", "config.json"} <= set(files)]
    if not found:
        raise PlotError(f"no run directory (metrics.csv and config.json) under {' '.join(paths)}")
    return list(dict.fromkeys(found))


def load(run_dir) -> dict:
    """A run's env (gym_id), script, seed, command-line options ('--flag value') but IGNORED, and metrics."""
    try:
        with open(os.path.join(run_dir, "config.json")) as f:
            config = json.load(f)
        metrics = read_metrics(os.path.join(run_dir, "metrics.csv"))
    except (OSError, ValueError, csv.Error) as e:
        raise PlotError(f"cannot read the run {run_dir}: {e}") from None
    command, opts = config.get("command") or [], []
    for tok in command[1:]:
        if tok.startswith("--"):
            opts.append(tok.split("=", 1))
        elif opts:
            opts[-1].append(tok)
    return {"env": str(config.get("gym_id") or config.get("env_id")), "seed": config.get("seed"), "metrics": metrics,
            "script": os.path.splitext(os.path.basename(command[0]))[0] if command else config.get("exp_name"),
            "opts": [" ".join(o) for o in opts if o[0] not in IGNORED]}


def curves(run_dirs, group=False) -> dict[str, list[tuple[str, list[dict]]]]:
    """env -> [(label, [metrics])], an entry per run or, with `group`, per set of runs that differ only by seed."""
    runs = [r for r in map(load, run_dirs) if len(r["metrics"].get("epoch", ()))]
    if not runs:
        raise PlotError(f"none of the {len(run_dirs)} runs found has logged an epoch yet")
    out = {}
    for env in sorted({r["env"] for r in runs}, key=env_rank):
        rs = [r for r in runs if r["env"] == env]
        common = set.intersection(*(set(r["opts"]) for r in rs))
        for r in rs:
            r["name"] = " ".join([str(r["script"])] + [o for o in r["opts"] if o not in common])
        cells = {}
        for i, r in enumerate(sorted(rs, key=lambda r: (r["name"], r["seed"] or 0))):
            cells.setdefault(r["name"] if group else (i, f"{r['name']} seed {r['seed']}"), []).append(r["metrics"])
        out[env] = [(k if group else k[1], ms) for k, ms in cells.items()]
    return out


def plot(run_dirs, out, group=False) -> dict:
    """Draw the runs into the PNG `out`; returns what was drawn: {(env, column): [(label, x, y)]}."""
    parent = os.path.dirname(os.path.abspath(out))
    if os.path.isdir(out) or not os.path.isdir(parent) or not os.access(parent, os.W_OK):
        raise PlotError(f"cannot write --out {out}")
    data = curves(run_dirs, group)
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    heights = [max(4.4, 0.8 + 0.15 * len(lines)) for lines in data.values()]  # room for the legend
    fig = FigureCanvasAgg(Figure(figsize=(17, sum(heights)), layout="constrained")).figure  # no pyplot state
    axes = fig.subplots(len(data), 2, squeeze=False, gridspec_kw={"height_ratios": heights})
    drawn = {}
    for row, (env, lines) in zip(axes, data.items()):
        cmap = colormaps["tab10" if len(lines) <= 10 else "tab20"]
        for ax, column in zip(row, COLUMNS):
            _plot_lines(ax, [(label, cmap(i % cmap.N), ms) for i, (label, ms) in enumerate(lines)], column,
                        YLABELS[column])
            for ln in ax.get_lines():  # report.py appends "(n=seeds)": only said when grouped
                ln.set_label(ln.get_label() if group else ln.get_label().removesuffix(" (n=1)"))
            ax.set_title(f"{env}: {YLABELS[column]}")
            drawn[env, column] = [(ln.get_label(), ln.get_xdata(), ln.get_ydata()) for ln in ax.get_lines()]
        row[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1), borderaxespad=0)
    fig.suptitle("mean over seeds, band: min-max" if group else f"{sum(map(len, data.values()))} runs")
    fig.savefig(out, dpi=110, format="png")  # an OSError here: main's error line
    return drawn


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", metavar="PATH", help="run directories, or directories to search for them")
    p.add_argument("--out", default="runs.png", help="the PNG to write (default: runs.png here)")
    p.add_argument("--group", action="store_true", help="one curve per set of runs that differ only by seed")
    p.error = lambda message: (print(f"error: {message}", file=sys.stderr), sys.exit(2))
    args = p.parse_args(argv)
    try:
        plot(find_runs(args.paths), args.out, args.group)
    except (PlotError, OSError) as e:
        p.error(str(e))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
