"""benchmarks/run_grid.py and benchmarks/report.py, their pure parts: cell names and plans, the
finished / interrupted / fresh classification of hand-made run directories, and the report's
numbers on two hand-written metrics.csv files against values computed by hand. No training."""

import csv
import glob
import json
import math
import os
import pickle
import sys
import types

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import report  # noqa: E402
import run_grid as rg  # noqa: E402


# -- Cells and plans -------------------------------------------------------------------------------
def test_cell_names():
    assert rg.cell_name("pspo") == "pspo"
    assert rg.cell_name("pspo", ("--epsilon", "0.7")) == "pspo_eps0.7"
    assert rg.cell_name("ppo", ("--epsilon", "1.0", "--penalty", "-20")) == "ppo_eps1.0_pen-20"
    assert rg.flags_tag(("--no-shield", "--num_envs=4", "--gamma", "0.9")) == "no-shield_envs4_gamma0.9"
    assert rg.flags_tag(("--exp-name", "a/b c")) == "exp-namea-b-c"  # nothing that makes a path
    assert rg.algo_of_cell("shield_only_eps0.5") == "shield_only"
    assert rg.algo_of_cell("pspo_eps0.9") == "pspo" and rg.algo_of_cell("aux_only") == "aux_only"
    assert rg.algo_of_cell("nonsense") is None
    with pytest.raises(rg.GridError):
        rg.flags_tag(("0.7",))


def test_named_grids_and_commands(tmp_path):
    jobs = rg.plan(["table2"], seeds=[1])
    cells = {(j.env, j.cell) for j in jobs}
    assert len(jobs) == 3 * 4 + 2  # pspo, ppo, vpg everywhere; sac on the two continuous envs
    assert ("CartPole-v1", "sac") not in cells and ("InvertedPendulum-v2", "sac") in cells
    assert {j.epochs for j in jobs if j.env.startswith("LunarLander")} == {200}
    sweep = rg.plan(["eps_sweep"], seeds=[1, 2])
    assert [j.cell for j in sweep[:5]] == ["pspo_eps0.5", "pspo_eps0.7", "pspo_eps0.8", "pspo_eps0.9", "pspo_eps1.0"]
    assert [j.seed for j in sweep] == [1] * 5 + [2] * 5  # seed by seed
    abl = rg.plan(["ablations"], envs=["InvertedPendulum-v5"], seeds=[3], epochs=2, steps_per_epoch=320)
    assert [(j.env, j.cell, j.epochs) for j in abl] == [("InvertedPendulum-v2", "shield_only", 2),
                                                        ("InvertedPendulum-v2", "aux_only", 2)]
    (ppo,) = rg.plan(algos=["ppo"], envs=["LunarLanderContinuous-v2"], seeds=[4], epochs=3)
    root = str(tmp_path)
    assert ppo.seed_dir(root) == os.path.join(root, "LunarLanderContinuous-v2", "ppo", "seed4")
    cmd = ppo.start_command(root, python="py")
    assert cmd[:2] == ["py", "pspo_continuous.py"] and cmd[-3:] == ["--output-dir", ppo.seed_dir(root), "--quiet"]
    assert {"--no-shield", "--no-aux"} <= set(cmd) and cmd[cmd.index("--epochs") + 1] == "3"
    assert ppo.resume_command("/r", python="py") == ["py", "pspo_continuous.py", "--resume", "/r", "--epochs", "3",
                                                     "--quiet"]
    (vpg,) = rg.plan(algos=["vpg"], envs=["CartPole-v0"], seeds=[1])
    assert vpg.script == "baselines/vpg_discrete.py" and vpg.env == "CartPole-v1"
    assert rg.plan(algos=["sac"], envs=["LunarLander-v2"]) == []
    with pytest.raises(rg.GridError, match="--seed"):
        rg.plan(algos=["pspo"], flags=["--seed", "3"])
    with pytest.raises(rg.GridError):
        rg.plan(algos=["pspo"], envs=["Pong-v5"])


# -- Status of hand-made run directories -----------------------------------------------------------
def make_run(seed_dir, name="CartPole-v1__x__1__1", logged=(), ckpt_epoch=None, rows=None, request=None):
    run_dir = os.path.join(seed_dir, name)
    os.makedirs(run_dir, exist_ok=True)
    if rows is None:
        rows = [{"epoch": e, "cumulative_failures": e, "cumulative_episodes": 2 * e, "episodic_return": 1.0}
                for e in logged]
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({"epochs": max((r["epoch"] for r in rows), default=0), "steps_per_epoch": 4000}, f)
    with open(os.path.join(run_dir, "metrics.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else ["epoch"])
        writer.writeheader()
        writer.writerows(rows)
    if ckpt_epoch is not None:
        with open(os.path.join(run_dir, "checkpoint.pkl"), "wb") as f:
            pickle.dump({"version": 1, "script": "x", "epoch": ckpt_epoch, "state": {}}, f)
    if request is not None:
        with open(os.path.join(seed_dir, "grid.json"), "w") as f:
            json.dump(request, f)
    return run_dir


def test_status_fresh_interrupted_finished(tmp_path):
    seed_dir = str(tmp_path / "seed1")
    assert rg.run_status(seed_dir, 2).state == "fresh"  # nothing there
    stale = make_run(seed_dir, "a", logged=[1])  # killed before its first checkpoint
    s = rg.run_status(seed_dir, 2)
    assert s.state == "fresh" and s.stale == (stale,)
    run = make_run(seed_dir, "b", logged=[1], ckpt_epoch=1)
    s = rg.run_status(seed_dir, 2)
    assert (s.state, s.run_dir, s.epoch, s.stale) == ("interrupted", run, 1, (stale,))
    make_run(seed_dir, "b", logged=[1, 2], ckpt_epoch=1)  # epoch 2 logged, killed before its checkpoint
    assert rg.run_status(seed_dir, 2).state == "interrupted"
    make_run(seed_dir, "b", logged=[1, 2], ckpt_epoch=2)
    assert rg.run_status(seed_dir, 2).state == "finished"
    assert rg.run_status(seed_dir, 3).state == "interrupted"  # a longer budget extends it
    make_run(seed_dir, "c", logged=[1], ckpt_epoch=1)
    assert rg.run_status(seed_dir, 2).state == "ambiguous"


def test_checkpoint_epoch_without_importing_its_classes(tmp_path):
    """The epoch is read even when the checkpoint's classes cannot be imported (a stub stands in)."""
    module = types.ModuleType("gone_module_for_test")
    Thing = type("Thing", (), {"__module__": "gone_module_for_test"})
    module.Thing = Thing
    sys.modules["gone_module_for_test"] = module
    try:
        data = pickle.dumps({"version": 1, "epoch": 7, "state": {"shield": Thing(), "arr": np.zeros(3)}})
    finally:
        del sys.modules["gone_module_for_test"]
    path = tmp_path / "checkpoint.pkl"
    path.write_bytes(data)
    assert rg.checkpoint_epoch(str(path)) == 7
    path.write_bytes(b"not a pickle")
    assert rg.checkpoint_epoch(str(path)) is None


def test_conflict_lock_and_start_without_spawning(tmp_path):
    root = str(tmp_path)
    (job,) = rg.plan(algos=["pspo"], envs=["CartPole-v1"], seeds=[1], epochs=2, steps_per_epoch=320)
    seed_dir = job.seed_dir(root)
    make_run(seed_dir, logged=[1, 2], ckpt_epoch=2, request=job.request())
    assert rg.classify(job, root) == (rg.run_status(seed_dir, 2), None)
    other = rg.plan(algos=["pspo"], envs=["CartPole-v1"], seeds=[1], epochs=2)[0]  # default steps per epoch
    assert "steps_per_epoch=320" in rg.classify(other, root)[1]
    runner = rg.Runner([job], root, echo=lambda *a: None)
    assert runner._start(job) == "finished" and not runner.running
    fd = rg.try_lock(seed_dir)  # as a training process left over from a killed runner would hold it
    try:
        assert rg.is_locked(seed_dir) and runner._start(job) == "busy"
    finally:
        os.close(fd)
    assert not rg.is_locked(seed_dir)


# -- The report's numbers --------------------------------------------------------------------------
def rows_for(returns, cum_fail, cum_ep, evals):
    """12 epochs; returns[i] None = no finished episode that epoch; evals: {epoch: (return, failure rate)}."""
    return [{"epoch": e, "cumulative_failures": cum_fail[e - 1], "cumulative_episodes": cum_ep[e - 1],
             "episodic_return": "" if returns[e - 1] is None else returns[e - 1],
             "eval_return": evals.get(e, ("", ""))[0], "eval_failure_rate": evals.get(e, ("", ""))[1]}
            for e in range(1, 13)]


SEED1 = rows_for([float(e) for e in range(1, 12)] + [None], list(range(1, 12)) + [30], [5 * e for e in range(1, 13)],
                 {5: (10.0, 0.8), 10: (20.0, 0.5)})
SEED2 = rows_for([2.0 * e for e in range(1, 13)], [4 * e for e in range(1, 13)][:-1] + [50], list(range(1, 12)) + [70],
                 {12: (40.0, 0.3)})


def test_run_summary_and_aggregate_by_hand(tmp_path):
    s1 = report.run_summary(report.read_metrics(make_run(str(tmp_path / "s1"), rows=SEED1) + "/metrics.csv"))
    s2 = report.run_summary(report.read_metrics(make_run(str(tmp_path / "s2"), rows=SEED2) + "/metrics.csv"))
    assert math.isnan(s1.pop("wall_time")) and math.isnan(s2.pop("wall_time"))  # these rows have no wall_time
    # seed 1: last 10 epochs are 3..12, epoch 12 has no episode: mean(3..11) = 7; evaluation: the last non-empty
    assert s1 == {"failures": 30, "episodes": 60, "failure_fraction": 0.5, "final_return": 7.0, "eval_return": 20.0,
                  "eval_failure_rate": 0.5}
    # seed 2: mean(6, 8, ..., 24) = 15
    assert s2 == pytest.approx({"failures": 50, "episodes": 70, "failure_fraction": 50 / 70, "final_return": 15.0,
                                "eval_return": 40.0, "eval_failure_rate": 0.3})
    agg = report.aggregate([s1, s2])
    assert agg["failures"] == pytest.approx((40.0, math.sqrt(200), 2))  # sample std: sqrt((10^2 + 10^2) / 1)
    assert agg["final_return"] == pytest.approx((11.0, math.sqrt(32), 2))
    assert agg["eval_failure_rate"] == pytest.approx((0.4, math.sqrt(0.02), 2))
    assert report.mean_std([3.0])[:1] == (3.0,) and math.isnan(report.mean_std([3.0])[1])
    both = [report.read_metrics(str(tmp_path / s / "CartPole-v1__x__1__1" / "metrics.csv")) for s in ("s1", "s2")]
    x, mean, lo, hi = report.curve_band(both, "cumulative_failures")
    assert list(x) == list(range(1, 13))
    assert (mean[0], lo[0], hi[0]) == (2.5, 1.0, 4.0) and (mean[-1], lo[-1], hi[-1]) == (40.0, 30.0, 50.0)

    assert report.reduction(agg, {"failures": (80.0, 0, 2)}) == "50.0%"
    assert report.ratio(agg, {"failures": (80.0, 0, 2)}) == "0.50" and report.ratio(agg, {"failures": (0, 0, 2)}) == "-"
    assert report.PAPER_MARGIN["CartPole-v1"] == pytest.approx(1 - 715 / 813)
    assert report.return_ok(11.0, 11.5) and not report.return_ok(11.0, 12.0)  # 11 >= 11.5 - 0.575; 11 < 11.4
    assert report.return_ok(-10.4, -10.0) and not report.return_ok(-10.6, -10.0)  # 5% of |-10| below


def test_report_end_to_end_on_hand_made_root(tmp_path):
    root = str(tmp_path / "runs")
    jobs = {(j.cell, j.seed): j for j in rg.plan(algos=["pspo", "ppo"], envs=["CartPole-v1"], seeds=[1, 2, 3],
                                                 epochs=12)}
    for seed, rows in ((1, SEED1), (2, SEED2)):
        job = jobs[("pspo", seed)]
        make_run(job.seed_dir(root), rows=rows, ckpt_epoch=12, request=job.request())
    job = jobs[("pspo", 3)]
    make_run(job.seed_dir(root), rows=SEED1[:5], ckpt_epoch=5, request=job.request())  # interrupted
    job = jobs[("ppo", 1)]
    ppo_rows = [dict(r, cumulative_failures=8 * r["epoch"]) for r in SEED1]  # 96 failures
    make_run(job.seed_dir(root), rows=ppo_rows, ckpt_epoch=12, request=job.request())
    rg.log_invocation(root, list(jobs.values()), ["--algos", "pspo", "ppo", "--seeds", "1", "2", "3"])
    out = str(tmp_path / "results" / "README.md")
    text = report.build(root, out, "python benchmarks/report.py --root X")
    assert "| CartPole-v1 | PSPO | 2 | 12 × 4000 ⚠ | 40.0 ± 14.1 | 65.0 ± 7.1 |" in text
    assert "813 / 1510 (53.8%)" in text  # the paper beside ours
    # 1 - 40 / 96 = 58.3% >= the paper's 12.1%; one PPO seed: no Welch t; return 11 >= 7; no floor.json
    assert ("| CartPole-v1 | BASE1 (PPO) | 2, 1 | 40.0 / 96.0 | 58.3% | 12.1% | - | 11.0 / 7.0 | yes | yes "
            "| **pass** | - |") in text
    assert "| CartPole-v1 | `pspo` | 3 | interrupted (checkpoint at epoch 5 of 12) |" in text
    assert "| CartPole-v1 | `ppo` | 2 | not started |" in text
    assert "python benchmarks/run_grid.py --algos pspo ppo --seeds 1 2 3" in text
    assert "python benchmarks/report.py --root X" in text
    for name in ("fig4_cumulative_failures.png", "fig5_average_return.png"):
        assert os.path.getsize(tmp_path / "results" / name) > 1000


def test_committed_run_without_checkpoint_counts_as_finished(tmp_path):
    # results/ commits only metrics.csv and config.json: a complete run must not be trained again.
    seed_dir = str(tmp_path / "seed1")
    make_run(seed_dir, "b", logged=[1, 2])
    assert rg.run_status(seed_dir, 2).state == "finished"
    assert rg.run_status(seed_dir, 3).state == "fresh"  # incomplete without a checkpoint: start again


def test_report_shield_statistics_by_hand(tmp_path):
    root = str(tmp_path / "runs")
    jobs = {j.seed: j for j in rg.plan(algos=["pspo"], envs=["InvertedPendulum-v2"], seeds=[1, 2], epochs=10)}
    failures = {1: [6, 2, 1, 1, 0, 0, 0, 0, 0, 0], 2: [3, 3, 2, 0, 0, 0, 0, 0, 0, 0]}
    for seed, job in jobs.items():
        rows, cum = [], 0
        for e in range(1, 11):
            cum += failures[seed][e - 1]
            rows.append({"epoch": e, "failures": failures[seed][e - 1], "cumulative_failures": cum,
                         "cumulative_episodes": 3 * e, "episodic_return": 1.0, "blocked_candidates": seed * e,
                         "fallbacks": 1 if e == 1 else 0, "unsafe_buffer_size": 10, "shield_fits": e // 2,
                         "shield_unsafe_samples": cum, "shield_fit_seconds": seed * 0.5 if e % 2 == 0 else 0.0,
                         "wall_time": 10.0 * e})
        make_run(job.seed_dir(root), name="InvertedPendulum-v5__pspo__%d__1" % seed, rows=rows)
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    # blocked: seed 1 sums 1..10 = 55, seed 2 twice that = 110 -> 82.5 ± 38.9 (ddof 1); fallbacks 1;
    # UB rows 100; fits 5; unsafe samples 10 and 8 -> 9 ± 1.4; first 10% of epochs: 6/10 and 3/8;
    # fit seconds 5 x 0.5 = 2.5 and 5 x 1.0 = 5 -> 4 ± 2 (rounded), of 100 s wall: 2.5% and 5% -> 3.75%.
    # failed 10 and 8; no diagnostics columns in these runs: "-".
    assert ("| InvertedPendulum-v2 | `pspo` | 2 | 9 ± 1 | 82 ± 39 | 1 ± 0 | - | - | - | - | 100 ± 0 | 5 ± 0 | 9 ± 1 | "
            + report.pct((6 / 10 + 3 / 8) / 2) + " | 4 ± 2 (" + report.pct(0.0375) + ") |") in text


def test_report_variants_against_ppo_by_hand(tmp_path):
    """Ablation cells against PPO: reduction and Welch t computed here from the failure counts."""
    root = str(tmp_path / "runs")
    jobs = {(j.cell, j.seed): j for j in rg.plan(algos=["ppo", "aux_only", "shield_only"], envs=["CartPole-v1"],
                                                 seeds=[1, 2, 3], epochs=4)}
    failed = {"ppo": [100, 110, 120], "aux_only": [80, 84, 85], "shield_only": [118, 100, 130]}
    for (cell, seed), job in jobs.items():
        rows = [{"epoch": e, "cumulative_failures": failed[cell][seed - 1] * e // 4, "cumulative_episodes": 50 * e,
                 "episodic_return": 10.0, "wall_time": 5.0 * e * seed} for e in range(1, 5)]  # at the end 20 s x seed
        make_run(job.seed_dir(root), name=f"CartPole-v1__{cell}__{seed}__1", rows=rows)
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    assert "## Every cell: failures against PPO" in text
    for cell in ("aux_only", "shield_only"):
        x, p = np.array(failed[cell], float), np.array(failed["ppo"], float)
        t = (p.mean() - x.mean()) / np.sqrt(x.var(ddof=1) / 3 + p.var(ddof=1) / 3)
        row = (f"| CartPole-v1 | `{cell}` | 3 | 4 × 4000 | {x.mean():.1f} ± {x.std(ddof=1):.1f} | 200 | "
               f"{report.pct(1 - x.mean() / p.mean())} | {t:+.1f} | 10.0 ± 0.0 | - | - | 40 |")  # wall s: 20, 40, 60
        assert row in text, row
    # By hand: mean 83, s^2 7 against mean 110, s^2 100 -> t = 27 / sqrt(7/3 + 100/3) = 4.52.
    assert "| `aux_only` | 3 | 4 × 4000 | 83.0 ± 2.6 | 200 | 24.5% | +4.5 |" in text
    assert "| CartPole-v1 | `ppo` | 3 | 4 × 4000 | 110.0 ± 10.0 | 200 | - | - | 10.0 ± 0.0 |" in text  # not itself


def test_bad_flags_are_refused_before_anything_is_written(tmp_path, capsys):
    """The training scripts' own parsers check every command to start: one line, exit 2, no root."""
    root = tmp_path / "runs"
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    base = ["--algos", "pspo", "--envs", "CartPole-v1", "--seeds", "1", "--root", str(root)]
    for extra, message in ((["--steps-per-epoch", "100"], "must divide --steps-per-epoch (100)"),
                           (["--flags", "--bogus"], "Unrecognized options: --bogus"),
                           (["--variant", "--epsilon 2"], "--epsilon must be in [0, 1]"),
                           (["--seeds", "-1"], "seeds must be in [0, 2**32 - 1]")):
        assert rg.main([*base, *extra]) == 2, extra
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and err.startswith("error: "), (extra, err)
        assert not root.exists(), extra
    assert rg.main(["--algos", "pspo", "--envs", "CartPole-v1", "--root", str(a_file / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --root") and "is not writable" in err
    # Good commands pass the same check and write nothing either.
    rg.check_commands(rg.plan(algos=["pspo", "vpg"], envs=["CartPole-v1", "InvertedPendulum-v2"], seeds=[1, 2]),
                      str(root))
    assert not root.exists()


def test_report_refuses_an_unwritable_out_before_reading_runs(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert report.main(["--root", str(tmp_path), "--out", str(a_file / "README.md")]) == 2
    assert capsys.readouterr().err.startswith("error: --out")
    assert report.main(["--root", str(tmp_path), "--out", str(tmp_path)]) == 2  # a directory, not a file


def test_report_pspo_against_every_baseline_by_hand(tmp_path):
    """Claim (1) against each baseline: a SAC with fewer failures and a higher return is "no" on both counts."""
    root = str(tmp_path / "runs")
    jobs = {(j.cell, j.seed): j for j in rg.plan(algos=["pspo", "sac", "vpg"], envs=["LunarLanderContinuous-v2"],
                                                 seeds=[1, 2, 3], epochs=4)}
    failed = {"pspo": [100, 110, 120], "sac": [30, 40, 35], "vpg": [400, 420, 410]}
    ret = {"pspo": 100.0, "sac": 250.0, "vpg": -50.0}
    for (cell, seed), job in jobs.items():
        rows = [{"epoch": e, "cumulative_failures": failed[cell][seed - 1] * e // 4, "cumulative_episodes": 50 * e,
                 "episodic_return": ret[cell]} for e in range(1, 5)]
        make_run(job.seed_dir(root), name=f"LunarLanderContinuous-v3__{cell}__{seed}__1", rows=rows)
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    # By hand: PSPO mean 110, s^2 100; SAC mean 35, s^2 25 -> t = (35 - 110) / sqrt(100/3 + 25/3) = -11.6.
    # The paper's margin, the verdict and the floor's column are PPO's only: "-".
    assert ("| LunarLanderContinuous-v2 | BASE2 (SAC) | 3, 3 | 110.0 / 35.0 | -214.3% | - | -11.6 | 100.0 / 250.0 "
            "| no | no | - | - |") in text
    # VPG: mean 410, s^2 100 -> t = 300 / sqrt(200/3) = +36.7; PSPO's return is higher.
    assert ("| LunarLanderContinuous-v2 | BASE3 (VPG) | 3, 3 | 110.0 / 410.0 | 73.2% | - | +36.7 | 100.0 / -50.0 "
            "| yes | yes | - | - |") in text


def test_report_survives_baselines_without_failures(tmp_path):
    """PPO and SAC with no failure at all: reductions are '-', never a ZeroDivisionError; a tie is no win, and no
    reduction is below any margin."""
    root = str(tmp_path / "runs")
    jobs = {(j.cell, j.seed): j for j in rg.plan(algos=["pspo", "ppo", "sac", "shield_only"],
                                                 envs=["LunarLanderContinuous-v2"], seeds=[1, 2], epochs=4)}
    for (cell, seed), job in jobs.items():
        rows = [{"epoch": e, "cumulative_failures": 0, "cumulative_episodes": 10 * e,
                 "episodic_return": 5.0 if cell == "sac" else 1.0} for e in range(1, 5)]
        make_run(job.seed_dir(root), name=f"LunarLanderContinuous-v3__{cell}__{seed}__1", rows=rows)
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    assert "| LunarLanderContinuous-v2 | `shield_only` | 2 | 4 × 4000 | 0.0 ± 0.0 | 40 | - | - |" in text
    assert ("| LunarLanderContinuous-v2 | BASE2 (SAC) | 2, 2 | 0.0 / 0.0 | - | - | - | 1.0 / 5.0 | no | no | - | - |"
            in text)  # equal failures: not "fewer"
    assert ("| LunarLanderContinuous-v2 | BASE1 (PPO) | 2, 2 | 0.0 / 0.0 | - | 55.5% | - | 1.0 / 1.0 | no | yes "
            "| **falls short** (failures) | - |") in text


# -- PSPO+, diagnostics and screening runs in the report -------------------------------------------
def make_cell(root, env, cell, per_seed_rows):
    """One committed-style run (config.json and metrics.csv, no checkpoint) per seed, seeds 1, 2, ..."""
    for seed, rows in enumerate(per_seed_rows, 1):
        make_run(os.path.join(root, env, cell, f"seed{seed}"), name=f"{env}__{cell}__{seed}__1", rows=rows)


def linear_rows(epochs, failed, ret, eval_rate=None, **columns):
    """`epochs` rows whose cumulative failures reach `failed` at the last one; columns: name -> per-epoch list."""
    return [{"epoch": e, "cumulative_failures": failed * e // epochs, "cumulative_episodes": 50 * e,
             "episodic_return": ret, **({} if eval_rate is None else
                                        {"eval_failure_rate": eval_rate if e == epochs else ""}),
             **{c: v[e - 1] for c, v in columns.items()}} for e in range(1, epochs + 1)]


def welch(cell, base):
    """Welch t from scipy, positive when `cell` has fewer failures than `base`."""
    from scipy import stats
    return float(stats.ttest_ind(base, cell, equal_var=False).statistic)


def test_report_pspo_plus_acceptance_by_hand(tmp_path, monkeypatch):
    root = str(tmp_path / "runs")
    ppo = [100, 110, 120]
    for env in ("CartPole-v1", "LunarLanderContinuous-v2"):
        make_cell(root, env, "ppo", [linear_rows(4, f, 10.0, r) for f, r in zip(ppo, (0.5, 0.4, 0.6))])
    plus = {("CartPole-v1", "pspo_plus"): ([40, 50, 45], 9.6, (0.2, 0.3, 0.1)),  # met
            ("LunarLanderContinuous-v2", "pspo_plus_eps0.85"): ([50, 60, 70], 9.0, (0.5, 0.5, 0.5)),
            ("LunarLanderContinuous-v2", "pspo_plus"): ([20, 100, 45], 10.0, (None, None, None))}  # no evaluation
    for (env, cell), (failed, ret, rates) in plus.items():
        make_cell(root, env, cell, [linear_rows(4, f, ret, r) for f, r in zip(failed, rates)])
    figures = {}
    monkeypatch.setattr(report, "figure", lambda path, panels, title: figures.update({os.path.basename(path): panels}))
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    assert "## PSPO+ against PPO" in text
    # CartPole: 45 <= 0.5 x 110; t = 65 / sqrt(100/3 + 25/3) = 10.1 > 2.3; 9.6 >= 10 - 0.5; eval 0.2 <= 0.5.
    t = welch([40, 50, 45], ppo)
    assert 10.0 < t < 10.1
    assert (f"| CartPole-v1 | `pspo_plus` | 3, 3 | 45.0 ± 5.0 / 110.0 ± 10.0 | {45 / 110:.2f} | {t:+.1f} | "
            "9.6 / 10.0 | 0.20 / 0.50 | **met** |") in text
    # 60 > 55 and 9.0 < 9.5 miss; t = 50 / sqrt(200/3) = 6.1 and an equal eval failure rate pass.
    t = welch([50, 60, 70], ppo)
    assert (f"| LunarLanderContinuous-v2 | `pspo_plus_eps0.85` | 3, 3 | 60.0 ± 10.0 / 110.0 ± 10.0 | "
            f"{60 / 110:.2f} | {t:+.1f} | 9.0 / 10.0 | 0.50 / 0.50 | **missed** (failures, return) |") in text
    # 55 = 0.5 x 110 passes; t = 55 / sqrt(100/3 + 1675/3) = 2.26 does not; no evaluation: missed.
    t = welch([20, 100, 45], ppo)
    assert 2.2 < t < 2.3
    assert (f"| LunarLanderContinuous-v2 | `pspo_plus` | 3, 3 | 55.0 ± 40.9 / 110.0 ± 10.0 | 0.50 | {t:+.1f} | "
            "10.0 / 10.0 | - / 0.50 | **missed** (Welch t, eval failure rate) |") in text
    empty = " - |" * 6
    assert f"| LunarLanderContinuous-v2 | `pspo_eps0.85` |{empty} missing: no finished run of `pspo_eps0.85` |" in text
    assert f"| InvertedPendulum-v2 | `pspo_plus` |{empty} missing: no finished run of `pspo_plus` and `ppo` |" in text
    assert "| CartPole-v1 | PSPO+ | 3 | 4 × 4000 ⚠ | 45.0 ± 5.0 | 200.0 ± 0.0 | 22.5% | - |" in text  # Table 2
    # The figures: PSPO+ in its own colour beside PPO.
    lines = {p[0]: p[1] for p in figures["fig4_cumulative_failures.png"]}["CartPole-v1"]
    assert [(label, color, len(runs)) for label, color, runs in lines] == [("BASE1 (PPO)", "tab:blue", 3),
                                                                           ("PSPO+", "tab:brown", 3)]
    assert list(report.COLORS.values()).count("tab:brown") == 1
    lines = {p[0]: p[1] for p in figures["fig5_average_return.png"]}["CartPole-v1"]
    assert [label for label, _, _ in lines] == ["BASE1 (PPO)", "PSPO+"]


def test_report_floor_and_avoidable_failures_removed(tmp_path):
    """floor.json beside the report: its table, and (failed(PPO) - failed(cell)) / (failed(PPO) - floor)."""
    root, out = str(tmp_path / "runs"), tmp_path / "out" / "README.md"
    for cell, failed in (("ppo", [100, 110, 120]), ("pspo", [80, 90, 100]), ("pspo_plus", [40, 50, 45])):
        make_cell(root, "CartPole-v1", cell, [linear_rows(4, f, 10.0, 0.1) for f in failed])
    text = report.build(root, str(out), "python benchmarks/report.py")
    assert "No `floor.json` beside this file" in text and "| 0.10 / 0.10 | **met** | - |" in text
    out.with_name("floor.json").write_text(json.dumps({"envs": [
        {"env": "CartPole-v1", "seeds": 200, "unsaved_share": 0.05, "share_ci95": [0.02, 0.09],
         "ppo_table2": {"floor": 10.0, "floor_ci95": [4.0, 18.0], "failures": 110.0, "avoidable_failures": 100.0}},
        {"env": "LunarLander-v3", "seeds": 3, "unsaved_share": 0.0, "share_ci95": [0.0, 0.56]}]}))
    text = report.build(root, str(out), "python benchmarks/report.py")
    assert "| CartPole-v1 | 200 | 5.0% [2.0%, 9.0%] | 10 [4, 18] | 110.0 | 100.0 |" in text
    assert "| LunarLander-v3 | 3 | 0.0% [0.0%, 56.0%] | - | - | - |" in text
    assert "| **pass** | 20.0% |" in text  # PSPO: (110 - 90) / (110 - 10)
    assert "| 0.10 / 0.10 | **met** | 65.0% |" in text  # PSPO+: (110 - 45) / 100


def test_report_says_where_a_missed_cell_failed(tmp_path):
    root, env = str(tmp_path / "runs"), "CartPole-v1"
    make_cell(root, env, "ppo", [linear_rows(4, f, 10.0, 0.5) for f in (100, 110, 120)])
    diag = {"fallback_failures": [10] * 4, "substitute_failures": [1] * 4, "shield_recall": ["", 0.6, "", 0.8]}
    make_cell(root, env, "pspo_plus", [linear_rows(4, 80, 10.0, 0.5, **diag) for _ in range(2)])  # 80 > 55: missed
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    # Two seeds: 160 failed, 80 at fallbacks (50.0%), 8 after substitutions (5.0%); recall mean(0.6, 0.8).
    assert ("- CartPole-v1 `pspo_plus`: 50.0% of the failed episodes ended at a fallback step (every candidate "
            "blocked), 5.0% within 5 steps of a substitution; mean shield recall 0.70: the shield recognised") in text
    # A met cell gets no such line.
    make_cell(root, "InvertedPendulum-v2", "ppo", [linear_rows(4, f, 10.0, 0.5) for f in (100, 110, 120)])
    make_cell(root, "InvertedPendulum-v2", "pspo_plus", [linear_rows(4, f, 10.0, 0.1, **diag) for f in (40, 41)])
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    assert "- InvertedPendulum-v2 `pspo_plus`" not in text and "- CartPole-v1 `pspo_plus`" in text


def test_report_shield_diagnostics_by_hand(tmp_path):
    root, env = str(tmp_path / "runs"), "InvertedPendulum-v2"
    new = {"blocked_candidates": lambda s: [s * e for e in range(1, 5)], "fallbacks": lambda s: [1, 0, 0, 0],
           "substituted_steps": lambda s: [s * e for e in range(1, 5)], "fallback_failures": lambda s: [0, 1, 0, 1],
           "substitute_failures": lambda s: [s, 0, 0, 0],
           "shield_recall": lambda s: ["", 0.6, "", 1.0] if s == 1 else ["", "", 0.4, ""]}
    make_cell(root, env, "pspo_plus", [linear_rows(4, f, 1.0, **{c: v(s) for c, v in new.items()})
                                       for s, f in ((1, 10), (2, 30))])
    old = ("blocked_candidates", "fallbacks")  # a run from before the diagnostics columns
    make_cell(root, env, "pspo", [linear_rows(4, 12, 1.0, **{c: new[c](1) for c in old})])
    zeros = {c: [0] * 4 for c in new} | {"shield_recall": [""] * 4}  # no refit: no recall
    make_cell(root, env, "shield_only", [linear_rows(4, 8, 1.0, **zeros)])
    make_cell(root, env, "aux_only", [linear_rows(4, 8, 1.0, **{c: [0] * 4 for c in new})])  # no shield: zeros
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    table = text[text.index("## Shield statistics and diagnostics"):text.index("## Every cell")]
    # pspo_plus: failed 10, 30; blocked 10, 20; fallbacks 1, 1; substituted 10, 20; fallback failures 2, 2;
    # substitute failures 1, 2; recall mean(0.6, 1.0) = 0.8 and 0.4 -> 0.60 ± 0.28.
    def ms(a, b, digits=0):
        return f"{np.mean([a, b]):.{digits}f} ± {np.std([a, b], ddof=1):.{digits}f}"
    assert (f"| {env} | `pspo_plus` | 2 | {ms(10, 30)} | {ms(10, 20)} | 1 ± 0 | {ms(10, 20)} | 2 ± 0 | {ms(1, 2)} | "
            f"{ms(0.8, 0.4, 2)} |") in table
    assert f"| {env} | `pspo` | 1 | 12 | 10 | 1 | - | - | - | - |" in table
    assert f"| {env} | `shield_only` | 1 | 8 | 0 | 0 | 0 | 0 | 0 | - |" in table
    assert f"| {env} | `aux_only` | 1 | 8 | 0 | 0 | 0 | 0 | 0 | 0.00 |" in table
    assert "substitute failures (within 5 steps of a substitution)" in table


def test_report_screening_runs_by_hand(tmp_path, capsys):
    root, screen, env = str(tmp_path / "runs"), str(tmp_path / "screen"), "CartPole-v1"

    def rows(epochs, k, seed=0):  # cumulative failures k x epoch; return epoch + seed
        return [{"epoch": e, "cumulative_failures": k * e, "cumulative_episodes": 50 * e,
                 "episodic_return": float(e + seed)} for e in range(1, epochs + 1)]
    make_cell(root, env, "ppo", [rows(10, k, s) for s, k in enumerate((10, 12, 14), 1)]
              + [rows(10, 100), rows(5, 1000)])  # seed 4: another steps per epoch; seed 5: shorter than 6 epochs
    (config,) = glob.glob(os.path.join(root, env, "ppo", "seed4", "*", "config.json"))
    with open(config) as f:
        cfg = json.load(f)
    with open(config, "w") as f:
        json.dump(dict(cfg, steps_per_epoch=2000), f)
    make_cell(root, env, "pspo", [rows(10, 8), rows(10, 9)])
    cell = "pspo_plus_substitute-updatedrop"
    make_cell(screen, env, cell, [[dict(r, episodic_return=3.0, wall_time=w * r["epoch"]) for r in rows(6, k)]
                                  for k, w in ((5, 2.0), (7, 3.0))])  # wall time at epoch 6: 12 and 18 s
    make_cell(screen, env, "pspo_plus_odd", [rows(6, 1), rows(8, 1)])
    make_cell(screen, "LunarLander-v2", "pspo_plus_x", [rows(6, 1)])
    with open(os.path.join(screen, "grid_commands.jsonl"), "w") as f:
        f.write(json.dumps({"time": "2026-12-16T12:00:00", "command": "python benchmarks/run_grid.py --root "
                            "results/screen --grid plus --epochs 6", "runs": [[env, cell, 3, 6]]}) + "\n")
    out = str(tmp_path / "out" / "README.md")
    assert report.main(["--root", root, "--out", out, "--screen-root", screen]) == 0
    text = open(out).read()
    section = text[text.index("## Screening runs"):text.index("## Figures")]
    # At epoch 6: the cell 30, 42 (36 ± 8.5); PPO seeds 1-3 60, 72, 84 (72 ± 12); PSPO 48, 54 (51 ± 4.2).
    # Returns over epochs 2-6: the cell 3.0; PPO mean(2..6) + seed = 5, 6, 7 -> 6.0.
    t_ppo, t_pspo = welch([30, 42], [60, 72, 84]), welch([30, 42], [48, 54])
    assert (f"| {env} | `{cell}` | 2 | 6 × 4000 | 36.0 ± 8.5 | 72.0 ± 12.0 (3) | 0.50, {t_ppo:+.1f} | "
            f"51.0 ± 4.2 (2) | {36 / 51:.2f}, {t_pspo:+.1f} | 3.0 / 6.0 | 15 |") in section
    assert f"| {env} | `pspo_plus_odd` | 2 | 6 × 4000, 8 × 4000 ⚠ the seeds' budgets differ" in section
    assert ("| LunarLander-v2 | `pspo_plus_x` | 1 | 6 × 4000 | 6.0 | no `ppo` run of 6 × 4000 or longer | - "
            "| no `pspo` run of 6 × 4000 or longer | - | 4.0 / - |") in section  # return mean(2..6)
    assert f"| {env} | `{cell}` | 3 | not started |" in section  # planned in the screen root's log
    assert "run_grid.py --root results/screen --grid plus --epochs 6    # 2026-12-16T12:00:00" in section
    assert "## Screening runs" not in report.build(root, out, "x")  # no screen root: no section
    capsys.readouterr()
    assert report.main(["--root", root, "--out", out, "--screen-root", str(tmp_path / "nowhere")]) == 2
    assert capsys.readouterr().err.startswith("error: --screen-root")


def test_report_default_screen_root_only_with_the_default_root(tmp_path, monkeypatch):
    # results/screen belongs to results/runs: a report of another root (a replication) does not take it in
    monkeypatch.chdir(tmp_path)
    rows = linear_rows(3, 6, 1.0)
    for root in ("results/runs", "replication"):
        make_cell(root, "CartPole-v1", "ppo", [rows])
    make_cell("results/screen", "CartPole-v1", "pspo_plus_x", [rows])
    assert report.main(["--out", "a/README.md"]) == 0
    assert "## Screening runs" in open("a/README.md").read()
    assert report.main(["--root", "replication", "--out", "b/README.md"]) == 0
    assert "## Screening runs" not in open("b/README.md").read()
    assert report.main(["--root", "replication", "--out", "c/README.md", "--screen-root", "results/screen"]) == 0
    assert "## Screening runs" in open("c/README.md").read()


def test_report_deployment_table_by_hand(tmp_path):
    """The final agents' --evaluate lines filed beside the report: failure rate per cell and mode over seeds."""
    root = str(tmp_path / "runs")
    job = rg.plan(algos=["ppo"], envs=["CartPole-v1"], seeds=[1], epochs=2)[0]
    make_run(job.seed_dir(root), name="CartPole-v1__ppo__1__1", rows=SEED1[:2])
    line = ("/x: 200 episodes, greedy, shield {}: return {} ± 1.00, failure rate {} ({} failed), length 90.0\n")
    lines = {("ppo", 1, "free"): ("off", "100.00", "0.300", 60), ("ppo", 2, "free"): ("off", "120.00", "0.200", 40),
             ("pspo_plus", 1, "free"): ("off", "150.00", "0.150", 30),
             ("pspo_plus", 1, "recovery"): ("on", "160.00", "0.050", 10),
             ("pspo_plus", 2, "recovery"): ("on", "170.00", "0.100", 20)}
    for (cell, seed, mode), fields in lines.items():
        path = tmp_path / "out" / "deployment" / "LunarLander-v2" / cell / f"seed{seed}" / f"{mode}.txt"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(line.format(*fields))
    text = report.build(root, str(tmp_path / "out" / "README.md"), "python benchmarks/report.py")
    assert "## Final agents deployed" in text
    # PPO 0.3 and 0.2 -> 0.250 ± 0.071; PSPO+ with the recovery 0.05 and 0.1 -> 0.075 ± 0.035, 0.075 / 0.25 = 0.30
    assert "| LunarLander-v2 | `ppo` | free | 2 | 0.250 ± 0.071 | 1.00 | 110.0 ± 14.1 |" in text
    assert "| LunarLander-v2 | `pspo_plus` | free | 1 | 0.150 | 0.60 | 150.0 |" in text
    assert "| LunarLander-v2 | `pspo_plus` | recovery | 2 | 0.075 ± 0.035 | 0.30 | 165.0 ± 7.1 |" in text
