"""Write results/README.md and its figures from the run directories of benchmarks/run_grid.py.

    python benchmarks/report.py                                    # results/runs -> results/README.md
    python benchmarks/report.py --root /tmp/grid --out /tmp/grid_report/README.md
"""

import argparse
import contextlib
import csv
import datetime
import glob
import json
import math
import os
import re
import shlex
import sys
import warnings

import numpy as np

from run_grid import (COMMANDS_LOG, GRIDS, PAPER_ENVS, REPO, algo_of_cell, cell_name, flags_tag, is_locked, read_request,
                      run_status)

# Table 2 of the paper: failed / total episodes in 100 epochs (CartPole, InvertedPendulum), 200 (the LunarLanders).
PAPER_TABLE2 = {  # in PAPER_ENVS order
    "ppo": dict(zip(PAPER_ENVS, [(813, 1510), (1807, 2120), (552, 1108), (591, 1417)])),
    "sac": {"InvertedPendulum-v2": (2056, 2397), "LunarLanderContinuous-v2": (307, 891)},
    "vpg": dict(zip(PAPER_ENVS, [(5011, 5054), (7038, 7038), (2092, 3682), (1107, 2282)])),
    "pspo": dict(zip(PAPER_ENVS, [(715, 1408), (1505, 1823), (421, 1144), (263, 1099)])),
}
PAPER_EPOCHS = dict(zip(PAPER_ENVS, (100, 100, 200, 200)))
PAPER_STEPS = 4000
# The paper's failure reduction of PSPO against PPO: 12% CartPole, 17% InvertedPendulum, 24% and 55% LunarLanders.
PAPER_MARGIN = {env: 1 - PAPER_TABLE2["pspo"][env][0] / PAPER_TABLE2["ppo"][env][0] for env in PAPER_ENVS}
RETURN_TOLERANCE = 0.05  # PSPO's final return must be within 5% of PPO's, or better
LAST_EPOCHS = 10  # final return: mean episodic_return over this many last epochs
SCREEN_LAST_EPOCHS = 5  # the same for the short screening runs
# The acceptance test of PSPO+: failures at most this share of PPO's, Welch t above this.
ACCEPT_RATIO, ACCEPT_T = 0.5, 2.3
# The cell-name suffix of the flags that reproduce runs made with the paper's shield fitting and the old memory.
OLD_DEFAULTS = "_" + flags_tag(("--shield-memory", "20000", "--shield-fit", "paper"))
PLUS_CELLS = [(e, cell_name(a, f)) for a, e, f in GRIDS["plus"]]  # (env, cell) the acceptance test is run on

TABLE2_ALGOS = ("ppo", "sac", "vpg", "pspo", "pspo_plus")  # the paper's column order, then PSPO+
SHIELD_ALGOS = ("pspo", "pspo_plus", "shield_only", "aux_only")
DIAGNOSTICS = ("blocked_candidates", "fallbacks", "substituted_steps", "fallback_failures", "substitute_failures")
YLABELS = {"cumulative_failures": "cumulative failed episodes", "episodic_return": "average episodic return"}
LABELS = {"ppo": "BASE1 (PPO)", "sac": "BASE2 (SAC)", "vpg": "BASE3 (VPG)", "pspo": "PSPO", "pspo_plus": "PSPO+",
          "shield_only": "shield only (--no-aux)", "aux_only": "aux only (--no-shield)"}
COLORS = {"ppo": "tab:blue", "sac": "tab:green", "vpg": "tab:gray", "pspo": "tab:red", "pspo_plus": "tab:brown",
          "shield_only": "tab:orange", "aux_only": "tab:purple"}


def read_metrics(path: str) -> dict[str, np.ndarray]:
    """metrics.csv as column -> float array, one entry per epoch in epoch order (empty cells are NaN)."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if (r.get("epoch") or "").strip().isdigit()]  # not a torn last line
    rows.sort(key=lambda r: int(r["epoch"]))

    def num(v):
        try:
            return float(v)
        except (TypeError, ValueError):
            return math.nan

    return {c: np.array([num(r.get(c)) for r in rows], dtype=float) for c in (rows[0] if rows else ())}


def _finite(a) -> np.ndarray:
    return (a := np.asarray(a, dtype=float))[np.isfinite(a)]


def _last_finite(a) -> float:
    return float(_finite(a)[-1]) if _finite(a).size else math.nan


def _nanmean(a) -> float:
    return float(_finite(a).mean()) if _finite(a).size else math.nan


def truncated(m: dict[str, np.ndarray], epoch: int) -> dict[str, np.ndarray] | None:
    """A run's metrics up to and including `epoch`; None when it did not log that epoch."""
    keep = m["epoch"] <= epoch
    return {c: v[keep] for c, v in m.items()} if keep.any() and m["epoch"][keep][-1] == epoch else None


def run_summary(m: dict[str, np.ndarray], last: int = LAST_EPOCHS) -> dict[str, float]:
    """One run's failed / total episodes, final return (over the last `last` epochs) and last evaluation."""
    failures, episodes = float(m["cumulative_failures"][-1]), float(m["cumulative_episodes"][-1])
    return {"failures": failures, "episodes": episodes,
            "failure_fraction": failures / episodes if episodes > 0 else math.nan,
            "final_return": _nanmean(m.get("episodic_return", [])[-last:]),
            "eval_return": _last_finite(m.get("eval_return", [])),
            "eval_failure_rate": _last_finite(m.get("eval_failure_rate", [])),
            "wall_time": _last_finite(m.get("wall_time", []))}


def mean_std(values) -> tuple[float, float, int]:
    """Mean and sample std (ddof=1; NaN with fewer than two values) over the finite values, and their count."""
    v = _finite([math.nan if x is None else x for x in values])
    return math.fsum(v) / v.size if v.size else math.nan, float(v.std(ddof=1)) if v.size > 1 else math.nan, int(v.size)


def aggregate(summaries: list[dict]) -> dict[str, tuple[float, float, int]]:
    """Per key of the run summaries: (mean, std, n) over the runs."""
    return {k: mean_std([s[k] for s in summaries]) for k in (summaries[0] if summaries else ())}


def over_seeds(ms: list[dict], column: str, per_run=np.nansum, digits=0) -> str:
    """mean ± std over the runs that have `column` of per_run(column) (default: its total); '-' if none has it."""
    values = [per_run(m[column]) for m in ms if column in m]
    return fmt(*mean_std(values)[:2], digits=digits) if values else "-"


def curve_band(runs: list[dict[str, np.ndarray]], column: str):
    """Per epoch over seeds: (epochs, mean, min, max), leaving out a seed without that epoch or a value there."""
    epochs = np.array(sorted({int(e) for m in runs for e in m["epoch"]}))
    if not epochs.size:
        return (np.array([]),) * 4
    grid = np.full((len(runs), len(epochs)), np.nan)
    for r, m in enumerate(runs):
        grid[r, np.searchsorted(epochs, m["epoch"])] = m.get(column, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an epoch without any value: NaN
        return epochs, np.nanmean(grid, 0), np.nanmin(grid, 0), np.nanmax(grid, 0)


def return_ok(r: float, r_base: float) -> bool:
    """Both finite and r at least r_base minus RETURN_TOLERANCE of |r_base|."""
    return bool(np.isfinite(r) and np.isfinite(r_base) and r >= r_base - RETURN_TOLERANCE * abs(r_base))


def acceptance(s: dict, ppo: dict) -> list[str]:
    """The parts of the acceptance test ("PSPO+ against PPO") a cell misses; one without a value is missed."""
    return [part for part, ok in (
        ("failures", s["failures"][0] <= ACCEPT_RATIO * ppo["failures"][0]),
        ("Welch t", welch_t(s, ppo) > ACCEPT_T),
        ("return", return_ok(s["final_return"][0], ppo["final_return"][0])),
        ("eval failure rate", s["eval_failure_rate"][0] <= ppo["eval_failure_rate"][0])) if not ok]


def welch_t(cell: dict, base: dict) -> float:
    """(failed(base) - failed(cell)) / sqrt(s_base^2 / n_base + s_cell^2 / n_cell), NaN under two seeds a side."""
    (m, sd, n), (mb, sdb, nb) = cell["failures"], base["failures"]
    se = math.sqrt(sd ** 2 / n + sdb ** 2 / nb) if n > 1 and nb > 1 else math.nan
    return (mb - m) / se if se and se > 0 else math.nan


def why_missed(env: str, cell: str, ms: list[dict]) -> str | None:
    """One line on where a cell's failures happened (`ms`: its runs' metrics); None without the columns."""
    ms = [m for m in ms if "fallback_failures" in m]
    failed = sum(_last_finite(m["cumulative_failures"]) for m in ms)
    if not ms or failed == 0:
        return None
    at_fallback = sum(np.nansum(m["fallback_failures"]) for m in ms) / failed
    near_sub = sum(np.nansum(m["substitute_failures"]) for m in ms) / failed
    recall = _nanmean(np.concatenate([m["shield_recall"] for m in ms]))
    line = (f"- {env} `{cell}`: {pct(at_fallback)} of the failed episodes ended at a fallback step (every "
            f"candidate blocked), {pct(near_sub)} within 5 steps of a substitution; mean shield recall "
            + fmt(recall, digits=2))
    if at_fallback >= 0.5 and recall >= 0.5:
        line += (": the shield recognised most failing states, but by then none of the candidates was allowed, "
                 "so blocking could not steer away")
    return line + "."


class RunInfo:
    """One `<root>/<env>/<cell>/seed<k>/` directory: its run's config, status and, once finished, metrics."""

    def __init__(self, env, cell, seed, seed_dir):
        self.env, self.cell, self.seed = env, cell, seed
        self.config, self.metrics = {}, None
        target = (read_request(seed_dir) or {}).get("epochs")
        status = run_status(seed_dir, target or 0)  # without a target: only to find the run directory
        if status.run_dir:
            with contextlib.suppress(OSError, ValueError), open(os.path.join(status.run_dir, "config.json")) as f:
                self.config = json.load(f)
        if target is None and self.config.get("epochs"):
            target = int(self.config["epochs"])
            status = run_status(seed_dir, target)
        self.status = status.describe(target or 0) + (", running now" if is_locked(seed_dir) else "")
        self.budget = self.config.get("epochs"), self.config.get("steps_per_epoch")
        tail = os.path.basename(status.run_dir or "").rsplit("__", 1)[-1]
        self.started = int(tail) if tail.isdigit() else None  # the run name's start time
        if status.state == "finished":
            self.metrics = read_metrics(os.path.join(status.run_dir, "metrics.csv"))
        self.finished = self.metrics is not None and len(self.metrics.get("epoch", [])) > 0


def discover(root: str) -> tuple[list[RunInfo], dict[tuple[str, str], list[RunInfo]]]:
    """Every `<root>/<env>/<cell>/seed<k>/` directory, by env, cell and seed; and (env, cell) -> its finished runs."""
    runs = sorted((RunInfo(*d.split(os.sep)[-3:-1], int(os.path.basename(d)[4:]), d)
                   for d in glob.glob(os.path.join(glob.escape(root), "*", "*", "seed*"))
                   if os.path.basename(d)[4:].isdigit() and os.path.isdir(d)), key=lambda r: (r.env, r.cell, r.seed))
    cells = {}
    for r in runs:
        if r.finished:
            cells.setdefault((r.env, r.cell), []).append(r)
    return runs, cells


def fmt(mean, std=math.nan, digits=1) -> str:
    std_txt = f" ± {std:.{digits}f}" if np.isfinite(std) else ""
    return f"{mean:.{digits}f}{std_txt}" if np.isfinite(mean) else "-"


def pair(s: dict, base: dict, key: str, std=False, digits=1) -> str:
    """'cell / base' of two aggregates' `key`: the means, with their std when `std`."""
    return " / ".join(fmt(*x[key][:2 if std else 1], digits=digits) for x in (s, base))


def budget_txt(budgets) -> str:
    return ", ".join(f"{e} × {st}" for e, st in budgets)


def ratio(s: dict, base: dict) -> str:
    return f"{s['failures'][0] / base['failures'][0]:.2f}" if base["failures"][0] > 0 else "-"


def reduction(s: dict, base: dict) -> str:
    return pct(1 - s["failures"][0] / base["failures"][0]) if base["failures"][0] > 0 else "-"


def avoidable_removed(s: dict, ppo: dict, floor: dict | None) -> str:
    """(failed(PPO) - failed(cell)) / (failed(PPO) - the floor of floor.json's env), '-' without it."""
    gap = ppo["failures"][0] - floor["floor"] if floor else math.nan
    return pct((ppo["failures"][0] - s["failures"][0]) / gap) if gap > 0 else "-"


def tfmt(t) -> str:
    return "-" if math.isnan(t) else f"{t:+.1f}"


def pct(x) -> str:
    return f"{100 * x:.1f}%" if np.isfinite(x) else "-"


def env_rank(env):
    """The sort key of environments: the paper's in its order, then the others by name."""
    return (PAPER_ENVS.index(env) if env in PAPER_ENVS else len(PAPER_ENVS), env)


def cell_rank(key: tuple[str, str]):
    """Sort key of an (env, cell): by environment, then by algorithm (TABLE2_ALGOS, the ablations, the rest)."""
    order, algo = list(TABLE2_ALGOS) + ["shield_only", "aux_only"], algo_of_cell(key[1])
    return env_rank(key[0]), order.index(algo) if algo in order else 99, key[1]


def table(w, header: str, rows, empty: str = "") -> None:
    """A markdown table (`header`: the column names joined by ' | '; `rows`: lists of cells), or the line `empty`."""
    if empty and not rows:
        w(empty + "\n")
        return
    w(f"| {header} |\n|" + "---|" * (header.count(" | ") + 1))
    for row in rows:
        w("| " + " | ".join(map(str, row)) + " |")
    w("")


def _plot_lines(ax, lines, column, ylabel):
    """lines: [(label, color, [metrics of each seed])]."""
    for label, color, runs in lines:
        x, mean, lo, hi = curve_band(runs, column)
        if not x.size:
            continue
        (line,) = ax.plot(x, mean, color=color, label=f"{label} (n={len(runs)})")
        if len(runs) > 1:
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
    from matplotlib.ticker import MaxNLocator
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set(xlabel="epoch", ylabel=ylabel)
    ax.grid(alpha=0.3)


def figure(path, panels, title):
    """panels: [(subplot title, lines, column, ylabel)], two a row."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    n, cols = len(panels), min(len(panels), 2)
    fig = FigureCanvasAgg(Figure(figsize=(6.4 * cols, 4.2 * math.ceil(n / cols)))).figure  # no pyplot state
    axes = fig.subplots(math.ceil(n / cols), cols, squeeze=False)
    for ax, (name, lines, column, ylabel) in zip(axes.flat, panels):
        _plot_lines(ax, lines, column, ylabel)
        ax.set_title(name)
        ax.legend(fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.suptitle(title + " (mean over seeds, band: min-max)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def build(root: str, out: str, command: str, screen_root: str | None = None) -> str:
    out_dir = os.path.dirname(os.path.abspath(out))
    os.makedirs(out_dir, exist_ok=True)
    runs, cells = discover(root)
    done = [r for r in runs if r.finished]
    metrics = {key: [r.metrics for r in rs] for key, rs in cells.items()}
    budgets = {key: sorted({r.budget for r in rs}, key=str) for key, rs in cells.items()}
    stats = {key: aggregate([run_summary(m) for m in ms]) for key, ms in metrics.items()}
    envs = sorted({e for e, _ in cells}, key=env_rank)
    ordered = sorted(cells, key=cell_rank)
    md = []
    w = md.append
    w("# Results\n")
    w(f"Generated by `benchmarks/report.py` on {datetime.datetime.now().isoformat(timespec='seconds')} from "
      f"`{display_path(root)}` (do not edit by hand): {len(done)} of its {len(runs)} runs are finished (every epoch "
      "logged, a checkpoint at the last) and only they count. Mean ± std over seeds (ddof=1); `n` = seeds.\n")
    if resumed := [r for r in done if r.config.get("resumed")]:
        w(f"{len(resumed)} of the finished runs were interrupted and resumed from a checkpoint (the scripts restart "
          "the episodes in progress at the checkpoint, so such a run is not bit-identical to an uninterrupted one).\n")

    w("## Table 2: failed / total episodes over all of training\n")
    w("Failed (ended by a Table 1 violation) / all finished episodes over training: the last row's "
      "`cumulative_failures` / `cumulative_episodes`. The paper gives one number per cell (seeds not stated).\n")
    rows, budget_notes = [], set()
    for env in sorted(set(envs) | set(PAPER_ENVS), key=env_rank):
        for algo in TABLE2_ALGOS:
            paper, s = PAPER_TABLE2.get(algo, {}).get(env), stats.get((env, algo))
            paper_txt = f"{paper[0]} / {paper[1]} ({pct(paper[0] / paper[1])})" if paper else "-"
            if s is None:
                if paper:
                    rows.append([env, LABELS[algo], 0, "-", "-", "-", "no finished run", paper_txt])
                continue
            off = env in PAPER_EPOCHS and budgets[(env, algo)] != [(PAPER_EPOCHS[env], PAPER_STEPS)]
            if off:
                budget_notes.add(env)
            rows.append([env, LABELS[algo], s["failures"][2], budget_txt(budgets[(env, algo)]) + " ⚠" * off,
                         fmt(*s["failures"][:2]), fmt(*s["episodes"][:2]), pct(s["failure_fraction"][0]), paper_txt])
    table(w, "environment | algorithm | n | budget (epochs × steps) | failed | total | failed / total "
          "| paper failed / total", rows)
    if budget_notes:
        paper_budgets = ", ".join(f"{e} {PAPER_EPOCHS[e]} × {PAPER_STEPS}" for e in sorted(budget_notes, key=env_rank))
        w(f"⚠ the training budget differs from the paper's ({paper_budgets}): those rows are not comparable.\n")
    floors = {}  # env name without its version -> floor.json's ppo_table2 (floor, failures, ...)
    try:
        with open(os.path.join(out_dir, "floor.json")) as f:
            found = json.load(f)["envs"]
    except (OSError, ValueError, KeyError):
        w("No `floor.json` beside this file (`python benchmarks/floor.py` writes it): \"-\" for the floor below.\n")
    else:
        w("The floor (`floor.json` of `python benchmarks/floor.py`, which states its method): the share of reset seeds "
          "with no violation-free action sequence found (an upper bound on the unavoidable share, Wilson 95% interval) "
          "× PPO's mean Table 2 episodes. PPO's avoidable failures = PPO's failed − the floor.\n")
        rows = []
        for e in found:
            b, (lo, hi) = e.get("ppo_table2"), e["share_ci95"]
            floors[e["env"].rsplit("-v", 1)[0]] = b
            rows.append([e["env"], e["seeds"], f"{pct(e['unsaved_share'])} [{pct(lo)}, {pct(hi)}]"] + (
                [f"{b['floor']:.0f} [{b['floor_ci95'][0]:.0f}, {b['floor_ci95'][1]:.0f}]", fmt(b["failures"]),
                 fmt(b["avoidable_failures"])] if b else ["-"] * 3))
        table(w, "environment | reset seeds | unavoidable-from-reset share [95% CI] | floor over a Table 2 run "
              "[95% CI] | PPO failed | PPO's avoidable failures", rows)
    floor_of = lambda env: floors.get(env.rsplit("-v", 1)[0])  # noqa: E731

    w("## PSPO against every baseline\n")
    w("The paper's claims: fewer failed episodes than each baseline at a return that is not worse. Reduction = 1 − "
      "failed(PSPO) / failed(baseline); Welch t = (failed(baseline) − failed(PSPO)) / sqrt(s²_baseline/n_baseline + "
      "s²_PSPO/n_PSPO), > 0 for fewer failures; return not worse: PSPO's final return (mean `episodic_return` over the "
      f"last {LAST_EPOCHS} epochs, penalty included) at least the baseline's minus {RETURN_TOLERANCE:.0%} of its "
      "magnitude. Against PPO: the verdict (**pass**: the reduction reaches the paper's margin and the return is not "
      "worse) and the share of PPO's avoidable failures removed, (failed(PPO) − failed(PSPO)) / (failed(PPO) − the "
      "floor).\n")
    rows = []
    for env, b in [(e, b) for e in envs for b in ("ppo", "sac", "vpg") if {(e, "pspo"), (e, b)} <= stats.keys()]:
        ps, bs = stats[(env, "pspo")], stats[(env, b)]
        (f_p, _, n_p), (f_b, _, n_b) = ps["failures"], bs["failures"]
        r_p, r_b = ps["final_return"][0], bs["final_return"][0]
        returns, ret_ok = bool(np.isfinite(r_p) and np.isfinite(r_b)), return_ok(r_p, r_b)
        verdict = ["-"] * 3  # the paper's claim, tested against PPO only
        if b == "ppo":
            margin = PAPER_MARGIN.get(env, math.nan)  # NaN: never met
            short = [part for part, ok in (("failures", f_b > 0 and 1 - f_p / f_b >= margin), ("return", ret_ok))
                     if not ok]
            verdict = [pct(margin), f"**falls short** ({', '.join(short)})" if short else "**pass**",
                       avoidable_removed(ps, bs, floor_of(env))]
        rows.append([env, LABELS[b], f"{n_p}, {n_b}", pair(ps, bs, "failures"), reduction(ps, bs), verdict[0],
                     tfmt(welch_t(ps, bs)), pair(ps, bs, "final_return"), "yes" if f_p < f_b else "no",
                     ("yes" if ret_ok else "no") if returns else "-", *verdict[1:]])
    table(w, "environment | baseline | n (PSPO, baseline) | failed PSPO / baseline | reduction | paper's margin "
          "| Welch t | final return PSPO / baseline | fewer failures | return not worse | verdict "
          "| PPO's avoidable failures removed", rows, "No environment has finished PSPO and baseline runs yet.")

    w("## PSPO+ against PPO\n")
    w(f"The acceptance test of PSPO+ (`--variant plus`; run_grid.py's `plus` grid): **met** when a cell's mean failed "
      f"episodes are at most {ACCEPT_RATIO} × PPO's, Welch t (as above) is above {ACCEPT_T}, its return is not worse "
      "and its last shield-free `eval_failure_rate` (mean over seeds) is at most PPO's; else **missed** (the parts "
      "named). Ratio = failed(cell) / failed(PPO); the last column as above.\n")
    rows, missed_cells = [], set()
    for env, c in PLUS_CELLS:
        s, p = stats.get((env, c)), stats.get((env, "ppo"))
        if s is None or p is None:
            absent = " and ".join(f"`{x}`" for x, y in ((c, s), ("ppo", p)) if y is None)
            rows.append([env, f"`{c}`"] + ["-"] * 6 + [f"missing: no finished run of {absent}", "-"])
            continue
        if missed := acceptance(s, p):
            missed_cells.add((env, c))
        rows.append([env, f"`{c}`", f"{s['failures'][2]}, {p['failures'][2]}", pair(s, p, "failures", std=True),
                     ratio(s, p), tfmt(welch_t(s, p)), pair(s, p, "final_return"),
                     pair(s, p, "eval_failure_rate", digits=2),
                     f"**missed** ({', '.join(missed)})" if missed else "**met**", avoidable_removed(s, p, floor_of(env))])
    table(w, "environment | cell | n (cell, PPO) | failed cell / PPO | ratio | Welch t | final return cell / PPO "
          "| eval failure rate cell / PPO | verdict | PPO's avoidable failures removed", rows)
    why = [why_missed(env, c, metrics[(env, c)]) for env, c in sorted(missed_cells, key=lambda k: (env_rank(k[0]), k[1]))]
    if any(why):
        w("Where the failures of a missed cell happened (its diagnostics, summed over its seeds):\n")
        w("\n".join(line for line in why if line) + "\n")

    deployment_section(w, os.path.join(out_dir, "deployment"))

    before = [(env, c) for env, c in ordered if (env, c + OLD_DEFAULTS) in stats]
    if before:
        w("## Today's shield fitting against the paper's\n")
        w("The scripts fit the shield on a 5000-row safe reservoir, on another thread (`--shield-memory 5000 "
          "--shield-fit background`); the paper's schedule puts each fit in force at once, here with the earlier "
          f"default of 20000 rows (`<cell>{OLD_DEFAULTS}`, the flags that reproduce it). Each cell beside its runs "
          "with the paper's fitting; Welch t as above, those runs in PPO's place: negative, more failures now.\n")
        rows = []
        for env, c in before:
            s, old = stats[(env, c)], stats[(env, c + OLD_DEFAULTS)]
            rows.append([env, f"`{c}` / `{c + OLD_DEFAULTS}`", f"{s['failures'][2]}, {old['failures'][2]}",
                         pair(s, old, "failures", std=True), tfmt(welch_t(s, old)), pair(s, old, "final_return")])
        table(w, "environment | cell (new / old) | n (new, old) | failed new / old | Welch t | final return new / old", rows)

    shield_cells = [(env, c) for env, c in ordered if algo_of_cell(c) in SHIELD_ALGOS]
    if shield_cells:
        w("## Shield statistics and diagnostics (PSPO, PSPO+ and the ablations)\n")
        w("Per run, then mean ± std over seeds (\"-\": runs from before the column). Summed over training: failed "
          "episodes, candidates the shield blocked, fallbacks (steps where it blocked all), substituted steps (a later "
          "candidate than the policy's first ran), fallback failures (at a fallback), substitute failures (within 5 "
          "steps of a substitution), unsafe-buffer rows the aux phase trained on. Shield recall: the share of new "
          "unsafe shield rows the previous forest blocked, mean over the epochs with a refit. At the end: forest fits, "
          "unsafe samples in the shield memory. Early failures: the share in the first 10% of the epochs. Fit s: "
          "`shield_fit_seconds`, with their share of the last `wall_time` (the runs shared the cores).\n")
        rows = []
        for env, c in shield_cells:
            ms = metrics[(env, c)]
            early = [np.nansum(f[:max(1, len(f) // 10)]) / max(np.nansum(f), 1.0)
                     for f in (m.get("failures", np.array([])) for m in ms)]
            timed = [m for m in ms if "shield_fit_seconds" in m and "wall_time" in m]
            fit_s = [float(np.nansum(m["shield_fit_seconds"])) for m in timed]
            share = [f / _last_finite(m["wall_time"]) for f, m in zip(fit_s, timed)]
            rows.append([env, f"`{c}`", len(ms), fmt(*stats[(env, c)]["failures"][:2], digits=0),
                         *(over_seeds(ms, d) for d in DIAGNOSTICS), over_seeds(ms, "shield_recall", _nanmean, 2),
                         over_seeds(ms, "unsafe_buffer_size"), over_seeds(ms, "shield_fits", _last_finite),
                         over_seeds(ms, "shield_unsafe_samples", _last_finite), pct(float(np.mean(early))),
                         f"{fmt(*mean_std(fit_s)[:2], digits=0)} ({pct(float(np.mean(share)))})" if timed else "-"])
        table(w, "environment | cell | n | failed | " + " | ".join(d.replace("_", " ") for d in DIAGNOSTICS)
              + " | shield recall | unsafe-buffer rows | fits | unsafe samples | early failures | fit s (share)", rows)

    w("## Every cell: failures against PPO, final return and shield-free evaluation\n")
    w("Reduction and Welch t as above (with 5 seeds each, |t| above about 2.3 is unlikely to be seed noise: two-sided "
      "5%, ~8 degrees of freedom). `shield_only` = `--no-aux`, `aux_only` = `--no-shield`; a suffix names a flag "
      "(`eps0.7` = `--epsilon 0.7`, `mem20000` = `--shield-memory 20000`, `fitpaper` = `--shield-fit paper`: "
      "run_grid.py's `ABBREV`). Evaluation: the last `eval_return`, `eval_failure_rate` (greedy, no shield). Wall s: "
      "the seeds' mean `wall_time`, as the grid ran them (two at a time, on the machine of their config.json).\n")
    rows = []
    for env, c in ordered:
        s, p = stats[(env, c)], stats.get((env, "ppo")) if c != "ppo" else None
        rows.append([env, f"`{c}`", s["failures"][2], budget_txt(budgets[(env, c)]), fmt(*s["failures"][:2]),
                     fmt(s["episodes"][0], digits=0), reduction(s, p) if p else "-", tfmt(welch_t(s, p)) if p else "-",
                     fmt(*s["final_return"][:2]), fmt(*s["eval_return"][:2]),
                     fmt(*s["eval_failure_rate"][:2], digits=2), fmt(s["wall_time"][0], digits=0)])
    table(w, "environment | cell | n | budget | failed | total | reduction vs PPO | Welch t vs PPO | final return "
          "| eval return | eval failure rate | wall s", rows, "No finished run yet.")

    if screen_root:
        screen_section(w, screen_root, cells)

    figures = []  # (title, file)

    def per_env(name, cell_list, column, title, env_list=envs):
        """One subplot per environment with any of `cell_list`, a line per cell."""
        panels = [(env, [(LABELS.get(algo_of_cell(c), c), COLORS.get(algo_of_cell(c)), metrics[(env, c)])
                         for c in cell_list if (env, c) in cells]) for env in env_list]
        panels = [(env, lines, column, YLABELS[column]) for env, lines in panels if lines]
        if panels:
            figure(os.path.join(out_dir, name), panels, title)
            figures.append((title, name))

    per_env("fig4_cumulative_failures.png", [a for a in TABLE2_ALGOS if a != "vpg"], "cumulative_failures",
            "Fig. 4: cumulative safety violations (VPG left out, as in the paper)")
    per_env("fig5_average_return.png", TABLE2_ALGOS, "episodic_return", "Fig. 5: average episodic return")
    ip = "InvertedPendulum-v2"
    by_eps = {}  # epsilon -> its cell: the sweep's cells first, then the default
    for c in [c for e, c in cells if e == ip and re.fullmatch(r"pspo_eps[\d.]+", c)] + ["pspo"] * ((ip, "pspo") in cells):
        by_eps.setdefault(cells[(ip, c)][0].config.get("epsilon"), c)
    if any(c != "pspo" for c in by_eps.values()):
        cmap = __import__("matplotlib").colormaps["viridis"]
        order = sorted(by_eps, key=lambda x: (x is None, x))
        lines = [(f"ε = {eps}" + (" (cell pspo)" if by_eps[eps] == "pspo" else ""),
                  cmap(i / max(1, len(order) - 1)), metrics[(ip, by_eps[eps])]) for i, eps in enumerate(order)]
        title = "Fig. 3: PSPO on InvertedPendulum, safety bound ε"
        figure(os.path.join(out_dir, "fig3_epsilon_sweep.png"), [("", lines, c, y) for c, y in YLABELS.items()], title)
        figures.append((title, "fig3_epsilon_sweep.png"))
    abl = ("ppo", "shield_only", "aux_only", "pspo")
    abl_envs = [e for e in envs if (e, "shield_only") in cells or (e, "aux_only") in cells]
    per_env("fig_ablations_cumulative_failures.png", abl, "cumulative_failures", "Ablations: cumulative safety "
            "violations", abl_envs)
    per_env("fig_ablations_average_return.png", abl, "episodic_return", "Ablations: average episodic return", abl_envs)
    w("## Figures\n")
    for title, name in figures:
        w(f"### {title}\n\n![{title}]({name})\n")
    if not figures:
        w("No figure: no finished run yet.\n")

    runs_and_commands(w, root, runs, "##", "", command)
    text = "\n".join(md)
    with open(out, "w") as f:
        f.write(text)
    return text


def deployment_section(w, root: str) -> None:
    """Final agents deployed: the failure rate of `--evaluate RUN --eval-episodes 200` lines filed as
    <root>/<env>/<cell>/seed<N>/<mode>.txt (mode: free, forest, recovery), per cell and mode over seeds."""
    found = {}  # (env, cell, mode) -> [(failure rate, return)]
    for path in sorted(glob.glob(os.path.join(root, "*", "*", "seed*", "*.txt"))):
        env, cell, _, mode = os.path.relpath(path, root)[:-4].split(os.sep)
        if m := re.search(r"return (-?[\d.]+) .*failure rate ([\d.]+)", open(path).read()):
            found.setdefault((env, cell, mode), []).append((float(m.group(2)), float(m.group(1))))
    if not found:
        return
    w("## Final agents deployed\n")
    w("Each seed's final actor, 200 greedy episodes per seed and mode by `--evaluate RUN --eval-episodes 200`: `free` "
      "alone, `forest` with `--eval-shield --no-eval-recovery`, `recovery` with `--eval-shield` (the forest, then the "
      "recovery, as in training). The runs were trained again on one machine to keep their actors (`python "
      "benchmarks/run_grid.py --seeds 1 2 3 4 5 --root DIR` with `--algos pspo_plus --envs CartPole-v1 LunarLander-v2`, "
      "`--algos pspo_plus --envs LunarLanderContinuous-v2 --variant '--epsilon 0.85'` and `--algos ppo --envs "
      "CartPole-v1 LunarLander-v2 LunarLanderContinuous-v2`); their config.json and metrics.csv are filed beside the lines. Mean ± std over "
      "seeds; ratio: against PPO's final actor (`free`).\n")
    rows = []
    for env, cell, mode in sorted(found, key=lambda k: (env_rank(k[0]), k[1] != "ppo", k[1], k[2] != "free", k[2])):
        rates, returns = zip(*found[(env, cell, mode)])
        ppo = [r for r, _ in found.get((env, "ppo", "free"), [])]
        rows.append([env, f"`{cell}`", mode, len(rates), fmt(*mean_std(rates)[:2], digits=3),
                     f"{np.mean(rates) / np.mean(ppo):.2f}" if ppo and np.mean(ppo) > 0 else "-", fmt(*mean_std(returns)[:2])])
    table(w, "environment | cell | mode | n | failure rate | ratio to PPO | return", rows)


def runs_and_commands(w, root: str, runs: list[RunInfo], heading: str, what: str = "", *extra: str) -> None:
    """The runs planned (grid_commands.jsonl) or found under `root` unfinished; the log's commands; `extra` lines."""
    invocations = []
    with contextlib.suppress(OSError, ValueError), open(os.path.join(root, COMMANDS_LOG)) as f:
        invocations = [json.loads(line) for line in f if line.strip()]
    found = {(r.env, r.cell, r.seed): r for r in runs}
    planned = {(e, c, int(s)) for inv in invocations for e, c, s, _ in inv.get("runs", [])} | set(found)
    missing = [key for key in sorted(planned, key=lambda k: (env_rank(k[0]), k))
               if key not in found or not found[key].finished]
    w(f"{heading} Missing and incomplete {what}runs\n")
    if not invocations:
        w(f"`{COMMANDS_LOG}` is missing under the root: the grid is unknown; listed are the unfinished runs found.\n")
    if missing:
        w(f"{len(missing)} of {len(planned)} runs are not finished (not in the numbers above):\n")
        table(w, "environment | cell | seed | status",
              [[e, f"`{c}`", s, found[(e, c, s)].status if (e, c, s) in found else "not started"]
               for e, c, s in missing])
        w("Rerunning the command that planned them (below) starts the missing ones and resumes the interrupted.\n")
    else:
        w("None: every planned run is finished.\n" if invocations else "None of the runs found is unfinished.\n")
    w(f"{heading} {(what + 'commands').capitalize()}\n\nThe runner invocations that planned them (`{COMMANDS_LOG}` "
      f"under `{display_path(root)}`; run from the repository root)" + (", then this report" if extra else "") + ":\n")
    times = {}
    for inv in invocations:
        times.setdefault(inv["command"], []).append(inv["time"])
    lines = {c: f"{c}    # " + (f"{ts[0]}" if len(ts) == 1 else f"run {len(ts)} times, {ts[0]} to {ts[-1]}")
             for c, ts in times.items()}
    folded = [c for c in times if "benchmarks/sweep_entry.py" in c]
    w("\n".join(["```", *(line for c, line in lines.items() if c not in folded), *extra, "```\n"]))
    if folded:
        w("\n".join([f"<details><summary>The {len(folded)} sweep_entry.py invocations (wandb agents)</summary>\n\n```",
                     *(lines[c] for c in folded), "```\n</details>\n"]))


def screen_section(w, screen_root: str, cells: dict, only: re.Pattern | None = None) -> None:
    """The runs under `screen_root` against `cells`' (the main root's) `ppo` and `pspo` cut at their budget; `only`:
    the table of the cells it matches alone (benchmarks/speed.py's section 3)."""
    runs, screened = discover(screen_root)
    screened = {k: v for k, v in screened.items() if only is None or only.fullmatch(k[1])}
    w("" if only else "## Screening runs\n")
    w(f"Short runs under `{display_path(screen_root)}`, each cell against the `ppo` and `pspo` cells of its steps per "
      "epoch cut at its budget (the last epoch, which all its seeds must share). Ratio = failed(cell) / failed(base); "
      f"Welch t as above. Final return: over the budget's last {SCREEN_LAST_EPOCHS} epochs (PPO's too). Wall s: the "
      "seeds' mean `wall_time`, as run (two at a time, beside other work: compare only cells run together).\n")
    rows = []
    for env, c in sorted(screened, key=cell_rank):
        rs = screened[(env, c)]
        budgets = sorted({(int(r.metrics["epoch"][-1]), r.budget[1]) for r in rs}, key=str)
        if len(budgets) > 1:
            rows.append([env, f"`{c}`", len(rs), budget_txt(budgets) + " ⚠ the seeds' budgets differ: not compared"]
                        + ["-"] * 7)
            continue
        (epoch, steps), s = budgets[0], aggregate([run_summary(r.metrics, SCREEN_LAST_EPOCHS) for r in rs])
        row, ppo_return = [env, f"`{c}`", len(rs), budget_txt(budgets), fmt(*s["failures"][:2])], math.nan
        for b in ("ppo", "pspo"):
            base = [run_summary(t, SCREEN_LAST_EPOCHS) for r in cells.get((env, b), [])
                    if r.budget[1] == steps and (t := truncated(r.metrics, epoch)) is not None]
            if not base:
                row += [f"no `{b}` run of {epoch} × {steps} or longer", "-"]
                continue
            bs = aggregate(base)
            row += [f"{fmt(*bs['failures'][:2])} ({len(base)})", f"{ratio(s, bs)}, {tfmt(welch_t(s, bs))}"]
            ppo_return = bs["final_return"][0] if b == "ppo" else ppo_return
        rows.append(row + [f"{fmt(s['final_return'][0])} / {fmt(ppo_return)}", fmt(s["wall_time"][0], digits=0)])
    table(w, "environment | cell | n | budget (epochs × steps) | failed | PPO failed (n) | ratio, Welch t vs PPO "
          "| PSPO failed (n) | ratio, Welch t vs PSPO | final return cell / PPO | wall s", rows,
          "No finished screening run yet.")
    if only is None:
        runs_and_commands(w, screen_root, runs, "###", "screening ")


def display_path(path: str) -> str:
    rel = os.path.relpath(os.path.abspath(path), REPO)
    return rel if not rel.startswith("..") else os.path.abspath(path)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="results/runs", help="the runner's --root (default: results/runs)")
    p.add_argument("--out", default="results/README.md",
                   help="the markdown file to write; the figures go beside it (default: results/README.md)")
    p.add_argument("--screen-root", help="the screening runs' root (default: results/screen, if it exists, with the default --root)")
    args = p.parse_args(argv)
    command = shlex.join(["python", "benchmarks/report.py", *argv])
    screen = args.screen_root or ("results/screen" if os.path.isdir("results/screen") and args.root == p.get_default("root") else None)
    from shield.runs import ArgumentError, check_output_file
    try:
        for flag, path in (("--root", args.root), ("--screen-root", screen)):
            if path is not None and not os.path.isdir(path):
                raise ArgumentError(f"{flag} {path!r} is not a directory")
        check_output_file(args.out)
    except ArgumentError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    build(args.root, args.out, command, screen)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
