"""The benchmark's own bookkeeping (benchmarks/speed.py): whole runs side by side (alternating pairs, the ratio
of the medians, their targets), where a short run's time goes, and the report. The timings are never asserted."""

import argparse
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import speed  # noqa: E402
from shield import resolve_env  # noqa: E402

REPORT_CTX = {"date": "d", "command": "c", "platform": "p", "cpus": 2, "backend": "cpu", "load_before": "0",
              "load_after": "0", "versions": {}, "measured": 1, "defaults": {}, "total_s": 1.0, "envs": {}}


def test_pspo_gap_splits_the_epoch_into_refits_update_and_collection():
    # PSPO: 4000 steps at 2,000 sps = a 2 s epoch, 0.8 s of refits over 2 measured epochs = 0.4 s each.
    runs = {"pspo": {"sps": 2000, "steps_per_epoch": 4000, "fit_measured_s": 0.8, "measured": 2, "update_s": 0.3,
                     "collect_sps_no_fit": 5000, "sps_no_fit": 2500},
            "ppo": {"sps": 8000, "steps_per_epoch": 4000, "update_s": 0.1, "collect_sps": 10000}}
    env = {"gym_id": "LunarLander-v3", "runs": runs,
           "variants": [("pspo", "PSPO (defaults)", ()), ("ppo", "PPO", ())]}
    rows = {name: (measured, ok, why) for name, measured, ok, why in speed.targets({"envs": {"LunarLander-v2": env}})}
    measured, ok, why = rows["LunarLander-v2: PSPO (defaults) sps >= 70% of the PPO ablation's"]
    assert ok is False and measured == "2,000 / 8,000 = 25% (refits taken out: 31%)"
    assert why == ("refits 0.40 s of its 2.00 s epoch; update 0.30 s vs PPO's 0.10 s (aux + distillation); "
                   "collection without refits 5,000 vs PPO's 10,000 steps/s (shield query, blocked candidates)")
    runs["pspo"]["compile_measured_s"] = 1.0  # 0.5 s an epoch of recompiles: named, since update_s holds them
    assert "; recompiles 0.50 s an epoch (" in speed.pspo_gap(env, "pspo")


def test_whole_runs_alternate_and_report_the_ratio_of_the_medians(capsys):
    """Real runs of PSPO+ and PPO on CartPole at a tiny budget (1 epoch of 256 steps), two pairs."""
    cartpole = speed.comparisons([("CartPole-v1", resolve_env("CartPole-v1", verbose=False))])
    assert [c[0] for c in cartpole] == ["CartPole-v1: PSPO (the paper's experiment)", "CartPole-v1: PSPO+"]
    opts = argparse.Namespace(epochs=1, steps_per_epoch=256, timeout=600.0, keep_runs=None)
    (c,) = speed.whole_runs(cartpole[1:], 2, opts)
    runs = c["runs"]
    assert [(r["pair"], r["side"]) for r in runs] == [(1, "PSPO"), (1, "PPO"), (2, "PPO"), (2, "PSPO")]
    assert [r.get("error") for r in runs] == [None] * 4 and {r["epochs"] for r in runs} == {1}
    budget = "--epochs 1 --steps-per-epoch 256 --quiet"
    assert runs[0]["command"] == f"python pspo_discrete.py --env-id CartPole-v1 --variant plus {budget}"
    assert runs[1]["command"] == f"python pspo_discrete.py --env-id CartPole-v1 --no-shield --no-aux {budget}"
    assert runs[1]["fits"] == 0 and runs[0]["fit_share"] is not None
    seconds = {(r["pair"], r["side"]): r["seconds"] for r in runs}
    pspo, ppo = ([seconds[p, side] for p in (1, 2)] for side in ("PSPO", "PPO"))
    assert c["pairs"] == [1, 2]
    assert c["ratio"] == pytest.approx(np.median(pspo) / np.median(ppo))
    assert c["pair_ratios"] == pytest.approx([pspo[0] / ppo[0], pspo[1] / ppo[1]])
    err = capsys.readouterr().err  # a progress line before and after every run
    assert [err.count(f"CartPole-v1: PSPO+: pair {p}, {side}: ") for p in (1, 2) for side in ("PSPO", "PPO")] == [1] * 4

    ctx = {**REPORT_CTX, "whole": [c], "budget_override": "--epochs 1 --steps-per-epoch 256"}
    report = speed.build_report(ctx)
    assert (f"| CartPole-v1: PSPO+ | `python pspo_discrete.py --env-id CartPole-v1 --variant plus` | "
            f"`python pspo_discrete.py --env-id CartPole-v1 --no-shield --no-aux` | 2 | {np.median(pspo):.1f} | "
            f"{np.median(ppo):.1f} | {c['ratio']:.2f} | {c['pair_ratios'][0]:.2f}, {c['pair_ratios'][1]:.2f} |") in report
    assert report.count("| CartPole-v1: PSPO+ | 2 | PPO | ") == 1  # every run has its row
    assert "Budget: `--epochs 1 --steps-per-epoch 256` (a quick check: the targets are not judged)." in report
    # At a budget other than Table 2's the targets are printed, not judged.
    rows = {name: ok for name, _, ok, _ in speed.targets(ctx)}
    assert rows["CartPole-v1: PSPO+, `python pspo_discrete.py --env-id CartPole-v1 --variant plus`: "
                "whole run <= 1.3x its PPO ablation's"] is None


def test_whole_run_targets_at_the_table2_budget(monkeypatch):
    """Hand-made run seconds: medians over the pairs where both runs finished, the targets met or missed."""
    seconds = {"--variant": [60.0, 66.0], "--epsilon": [124.0, 130.0], "plain": [50.0, 80.0]}
    ppo_seconds = iter([40.0, 50.0, 60.0, 100.0, 100.0, 100.0, 30.0, 40.0])

    def fake_run(cmd, opts):
        if "--no-shield" in cmd:
            return {"seconds": next(ppo_seconds), "compile_s": 2.0, "fit_s": 0.0, "fits": 0, "fit_share": 0.0}
        kind = next((k for k in ("--variant", "--epsilon") if k in cmd), "plain")
        fits = 0 if kind == "plain" else 10
        return {"seconds": seconds[kind].pop(0), "compile_s": 3.0, "fit_s": 1.0 * fits, "fits": fits,
                "fit_share": 0.2 if kind == "--epsilon" else 0.05 if fits else 0.0}

    calls = []

    def first_fails(cmd, opts):  # LunarLanderContinuous's PSPO+ run of pair 1: only pair 2 counts
        calls.append(cmd)
        return {"seconds": 1.0, "error": "rc=1, 0 epochs; boom"} if len(calls) == 1 else fake_run(cmd, opts)

    comps = [c for env in ("CartPole-v1", "LunarLanderContinuous-v2")
             for c in speed.comparisons([(env, resolve_env(env, verbose=False))])]
    monkeypatch.setattr(speed, "whole_run", fake_run)
    whole = speed.whole_runs(comps[:3], 2, None)
    seconds["--variant"] = [90.0]
    monkeypatch.setattr(speed, "whole_run", first_fails)
    paper, plus_cp, user, plus_llc = whole + speed.whole_runs(comps[3:], 2, None)
    assert (paper["ratio"], plus_cp["ratio"], user["ratio"]) == (65.0 / 45.0, 63.0 / 80.0, 127.0 / 100.0)
    assert plus_llc["pairs"] == [2] and plus_llc["ratio"] == 90.0 / 40.0 and plus_llc["pair_ratios"] == [90.0 / 40.0]
    rows = {name: (measured, ok, why) for name, measured, ok, why in speed.targets({"envs": {}, "whole": whole})}
    assert rows["`python pspo_discrete.py --env-id CartPole-v1` (the Table 2 budget) under 60 s"][:2] == ("65.0 s", False)
    user_row = rows["LunarLanderContinuous-v2: the user's command, `python pspo_continuous.py --env-id "
                    "LunarLanderContinuous-v2 --epsilon 0.85`: whole run <= 1.2x its PPO ablation's"]
    assert user_row == ("127.0 / 100.0 s = 1.27x", False,
                        "fitting 10.0 s of PSPO's 127.0 s (10 fits); compiles 3.0 s against PPO's 2.0 s; "
                        "the rest 114.0 s against PPO's 98.0 s (collection and update: section 1)")
    assert rows["CartPole-v1: PSPO+, `python pspo_discrete.py --env-id CartPole-v1 --variant plus`: "
                "whole run <= 1.3x its PPO ablation's"][1] is True
    assert rows["LunarLanderContinuous-v2: the user's command: shield fitting <= 10% of the PSPO run's wall time"][:2] \
        == ("20.0%", False)
    assert rows["CartPole-v1: PSPO+: shield fitting <= 10% of the PSPO run's wall time"][:2] == ("5.0%", True)
    assert not any("PSPO (the paper's experiment): shield fitting" in name for name in rows)  # epsilon 1: no fits


def test_start_up_target_takes_the_median_of_the_measured_seconds():
    ctx = {**REPORT_CTX, "first_step": [(("pspo_discrete.py", "--epsilon", "0.6"), [2.4, 1.5, 1.9])]}
    rows = {name: (measured, ok) for name, measured, ok, _ in speed.targets(ctx)}
    first = rows["`python pspo_discrete.py --epsilon 0.6`: process start to the first env step <= 2 s (warm compilation cache)"]
    assert first == ("1.90 s", True)  # the median of 2.4, 1.5, 1.9
    report = speed.build_report(ctx)
    assert "## 3. Start-up" in report and "median 1.90 s (2.40, 1.50, 1.90)" in report
    assert "## 2. Whole runs side by side\n\nNot measured in this run: `python benchmarks/speed.py --whole-runs 2`" in report
