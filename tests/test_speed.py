"""The benchmark's own bookkeeping (benchmarks/speed.py): the fit share of whole runs kept apart by
shield flags, the targets and the report. The timings themselves are never asserted."""

import csv
import json
import os
import pathlib
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import speed  # noqa: E402


def _run(tmp_path, name, config, fit_per_epoch, epochs, wall_per_epoch=10.0, fits=60):
    d = tmp_path / name
    d.mkdir()
    (d / "config.json").write_text(json.dumps(config))
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["epoch", "shield_fit_seconds", "shield_fits", "wall_time"])
        w.writeheader()
        for e in range(1, epochs + 1):
            w.writerow({"epoch": e, "shield_fit_seconds": fit_per_epoch, "shield_fits": round(fits * e / epochs),
                        "wall_time": wall_per_epoch * e})
    return str(d)


def test_fit_share_targets_keep_the_fast_options_apart():
    share = {"env": "LunarLander-v3", "flags": "", "fits": 60, "fit_s": 600.0, "wall_s": 2000.0, "share": 0.3}
    fast = dict(share, flags=" ".join(speed.FAST_FLAGS), fit_s=100.0, share=0.05)
    rows = {name: (measured, ok, why) for name, measured, ok, why in speed.targets(
        {"envs": {}, "shares": [share, fast], "full": []})}
    measured, ok, why = rows["LunarLander-v3: shield fitting <= 10% of the run's wall time"]
    assert (measured, ok) == ("30.0% (600.0 of 2000.0 s)", False) and why.startswith("60 fits, 10.00 s each")
    fast_row = "LunarLander-v3 (--shield-memory 5000 --shield-fit background): shield fitting <= 10% of the run's wall time"
    assert rows[fast_row][:2] == ("5.0% (100.0 of 2000.0 s)", True)


def test_pspo_gap_splits_the_epoch_into_refits_update_and_collection():
    # PSPO: 4000 steps at 2,000 sps = a 2 s epoch, 0.8 s of refits over 2 measured epochs = 0.4 s each.
    runs = {"pspo": {"sps": 2000, "steps_per_epoch": 4000, "fit_measured_s": 0.8, "measured": 2, "update_s": 0.3,
                     "collect_sps_no_fit": 5000, "sps_no_fit": 2500},
            "ppo": {"sps": 8000, "steps_per_epoch": 4000, "update_s": 0.1, "collect_sps": 10000}}
    env = {"gym_id": "LunarLander-v3", "runs": runs,
           "variants": [("pspo", "PSPO (defaults)", ()), ("ppo", "PPO", ())]}
    rows = {name: (measured, ok, why) for name, measured, ok, why in speed.targets(
        {"envs": {"LunarLander-v2": env}, "shares": [], "full": []})}
    measured, ok, why = rows["LunarLander-v2: PSPO (defaults) sps >= 70% of the PPO ablation's"]
    assert ok is False and measured == "2,000 / 8,000 = 25% (refits taken out: 31%)"
    assert why == ("refits 0.40 s of its 2.00 s epoch; update 0.30 s vs PPO's 0.10 s (aux + distillation); "
                   "collection without refits 5,000 vs PPO's 10,000 steps/s (shield query, blocked candidates)")
    runs["pspo"]["compile_measured_s"] = 1.0  # 0.5 s an epoch of recompiles: named, since update_s holds them
    assert "; recompiles 0.50 s an epoch (" in speed.pspo_gap(env, "pspo")


def test_table2_runs_run_only_envs_whose_shield_blocks_and_label_rows_with_the_command(monkeypatch):
    from shield import resolve_env
    calls = []

    def fake_run(cmd, **kwargs):  # a finished "run": 100 epochs, 1 s of fitting in each 10 s epoch
        calls.append(cmd)
        _run(pathlib.Path(cmd[cmd.index("--output-dir") + 1]), "run",
             {"gym_id": "InvertedPendulum-v5", "epochs": 100, "steps_per_epoch": 4000, "epsilon": 0.9}, 1.0, 100, fits=9)
        return type("R", (), {"returncode": 0, "stdout": "", "stderr": ""})()

    monkeypatch.setattr(speed.subprocess, "run", fake_run)
    specs = [(env, resolve_env(env, verbose=False)) for env in ("CartPole-v1", "InvertedPendulum-v2")]
    shares = speed.table2_runs(specs, timeout=10)
    # CartPole's epsilon 1 never blocks: only InvertedPendulum, with its defaults and with the fast options.
    assert [c[1:4] for c in calls] == [["pspo_continuous.py", "--env-id", "InvertedPendulum-v2"]] * 2
    assert [c[4:8] for c in calls] == [["--seed", "1", "--quiet", "--output-dir"],
                                       ["--shield-memory", "5000", "--shield-fit", "background"]]
    share, fast = shares
    assert share["path"] == "`python pspo_continuous.py --env-id InvertedPendulum-v2 --seed 1 --quiet`"
    assert fast["path"] == ("`python pspo_continuous.py --env-id InvertedPendulum-v2 --shield-memory 5000 "
                            "--shield-fit background --seed 1 --quiet`")
    assert (share["env"], share["epochs"], share["budget"], share["fits"]) == ("InvertedPendulum-v5", 100, 100, 9)
    assert (share["flags"], fast["flags"]) == ("", "--shield-memory 5000 --shield-fit background")
    np.testing.assert_allclose(share["share"], 0.1)

    monkeypatch.setattr(speed.subprocess, "run",
                        lambda cmd, **kw: type("R", (), {"returncode": 2, "stdout": "", "stderr": "error: bad\n"})())
    failed = speed.table2_runs(specs, timeout=10)
    assert [f["error"] for f in failed] == ["rc=2; error: bad"] * 2


def test_start_up_target_takes_the_median_of_the_measured_seconds():
    ctx = {"envs": {}, "shares": [], "first_step": [(("pspo_discrete.py", "--epsilon", "0.6"), [2.4, 1.5, 1.9])]}
    rows = {name: (measured, ok) for name, measured, ok, _ in speed.targets(ctx)}
    first = rows["`python pspo_discrete.py --epsilon 0.6`: process start to the first env step <= 2 s (warm compilation cache)"]
    assert first == ("1.90 s", True)  # the median of 2.4, 1.5, 1.9
    report = speed.build_report({**ctx, "date": "d", "command": "c", "platform": "p", "cpus": 2, "backend": "cpu",
                                 "load_before": "0", "load_after": "0", "versions": {}, "measured": 1, "fit_repeats": 1,
                                 "defaults": {}, "total_s": 1.0})
    assert "## 4. Start-up" in report and "median 1.90 s (2.40, 1.50, 1.90)" in report
