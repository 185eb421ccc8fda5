"""The benchmark's own bookkeeping (benchmarks/speed.py): whole runs side by side (alternating pairs, the ratio
of the medians, their targets, where a run's time goes), the report and its command line. The timings are never
asserted."""

import argparse
import csv
import importlib
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import speed  # noqa: E402
from shield import resolve_env  # noqa: E402

REPORT_CTX = {"date": "d", "command": "c", "platform": "p", "cpus": 2, "backend": "cpu", "load_before": "0",
              "load_after": "0", "versions": {}, "defaults": {}, "total_s": 1.0}
TINY = argparse.Namespace(epochs=1, steps_per_epoch=256, timeout=600.0, keep_runs=None)


def comparisons(*envs):
    return [c for env in envs for c in speed.comparisons([(env, resolve_env(env, verbose=False))])]


def test_whole_run_sums_where_the_time_goes_from_the_metrics_csv(monkeypatch):
    """A fake training process writes two epochs of metrics.csv; a failing one writes nothing."""
    rows = [{"wall_time": 10.0, "collect_seconds": 6.0, "update_seconds": 3.0, "shield_fit_seconds": 1.0,
             "compile_seconds": 2.0, "shield_fits": 3, "cumulative_failures": 4, "cumulative_episodes": 20},
            {"wall_time": 18.0, "collect_seconds": 5.0, "update_seconds": 2.5, "shield_fit_seconds": 0.8,
             "compile_seconds": 0.5, "shield_fits": 5, "cumulative_failures": 7, "cumulative_episodes": 45}]
    commands = []

    def fake_run(cmd, timeout, env=None):
        commands.append(cmd)
        if "--variant" in cmd:
            return 1, "", "Traceback ...\nValueError: boom\n\n", 3.0
        with open(env["PSPO_PHASES"], "w") as f:  # as the probe writes it at the script's exit
            f.write('{"select_action": 5.0, "env": 2.0, "policy_phase": 1.0, "gae": 0.5, "compiles": 2.5}')
        os.makedirs(os.path.join(cmd[-1], "run1"))
        with open(os.path.join(cmd[-1], "run1", "metrics.csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        return 0, "", "", 20.0

    monkeypatch.setattr(speed, "run", fake_run)
    r = speed.whole_run(["pspo_discrete.py", "--env-id", "CartPole-v1"], TINY)
    assert commands[0][1:3] == ["-c", speed.PHASES_PROBE]
    assert commands[0][3:-1] == ["pspo_discrete.py", "--env-id", "CartPole-v1", "--epochs", "1",
                                 "--steps-per-epoch", "256", "--quiet", "--output-dir"]
    assert r["command"] == "python pspo_discrete.py --env-id CartPole-v1 --epochs 1 --steps-per-epoch 256 --quiet"
    assert {k: r[k] for k in ("seconds", "epochs", "wall_s", "fits", "failed", "episodes")} == \
        {"seconds": 20.0, "epochs": 2, "wall_s": 18.0, "fits": 5, "failed": 7, "episodes": 45}
    assert r["fit_s"] == pytest.approx(1.8)
    assert r["fit_share"] == pytest.approx(1.8 / 18.0)
    assert {k: v for k, v in r["phases"].items() if v} == pytest.approx({
        "action selection (pi, shield, recovery)": 5.0, "env steps": 2.0, "PPO update, GAE, values": 1.5,
        "compiles": 2.5, "the rest (imports, the loop, checkpoints)": 20.0 - 11.0})
    failed = speed.whole_run(["pspo_discrete.py", "--variant", "plus"], argparse.Namespace(**{
        **vars(TINY), "epochs": None, "steps_per_epoch": None}))
    assert failed == {"command": "python pspo_discrete.py --variant plus --quiet", "seconds": 3.0,
                      "error": "rc=1, 0 epochs; ValueError: boom"}


def test_whole_runs_alternate_and_report_the_ratio_of_the_medians(capsys):
    """Real runs of PSPO+ and PPO on CartPole at a tiny budget (1 epoch of 256 steps), two pairs."""
    cartpole = comparisons("CartPole-v1")
    assert [(c[0], c[3]) for c in cartpole] == [("CartPole-v1: PSPO+", 1.5),  # the parts: no target
                                                 ("CartPole-v1: PSPO+ --recovery none (the forest alone)", None),
                                                 ("CartPole-v1: PSPO+ --epsilon 1 (the planner alone)", None)]
    assert cartpole[2][1][-4:] == ["--variant", "plus", "--epsilon", "1"] and cartpole[2][2] == cartpole[0][2]
    (c,) = speed.whole_runs(cartpole[:1], 2, TINY)
    runs = c["runs"]
    assert [(r["pair"], r["side"]) for r in runs] == [(1, "PSPO"), (1, "PPO"), (2, "PPO"), (2, "PSPO")]
    assert [r.get("error") for r in runs] == [None] * 4 and {r["epochs"] for r in runs} == {1}
    assert [len(r["collect_fifths"]) for r in runs] == [1] * 4 and runs[0]["collect_fifths"][0] > 0
    budget = "--epochs 1 --steps-per-epoch 256 --quiet"
    assert runs[0]["command"] == f"python pspo_discrete.py --env-id CartPole-v1 --variant plus {budget}"
    assert runs[1]["command"] == f"python pspo_discrete.py --env-id CartPole-v1 --no-shield --no-aux {budget}"
    assert runs[1]["fits"] == 0 and runs[1]["fit_s"] == 0.0 and runs[0]["fit_share"] is not None
    # The probe timed every phase of both: they and the rest add up to the process seconds.
    for r in runs:
        assert set(r["phases"]) == {*speed.PHASES, "the rest (imports, the loop, checkpoints)"}
        assert sum(r["phases"].values()) == pytest.approx(r["seconds"])
        assert r["phases"]["action selection (pi, shield, recovery)"] > 0 and r["phases"]["env steps"] > 0
    assert runs[0]["phases"]["aux phase and AuxUpdate"] > 0 and runs[1]["phases"]["aux phase and AuxUpdate"] == 0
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
    assert f"| {c['pair_ratios'][0]:.2f}, {c['pair_ratios'][1]:.2f} | {runs[0]['failed']} / {runs[1]['failed']} | " in report
    assert "Budget: `--epochs 1 --steps-per-epoch 256` (a quick check: the targets are not judged)." in report
    # At a budget other than Table 2's the targets are printed, not judged.
    assert "| CartPole-v1: PSPO+ | PSPO | " in report.split("phase by phase")[1]  # the phases' table
    rows = {name: ok for name, _, ok, _ in speed.targets(ctx)}
    assert rows["CartPole-v1: PSPO+, `python pspo_discrete.py --env-id CartPole-v1 --variant plus`: "
                "whole run <= 1.5x its PPO ablation's"] is None


def fake_whole_run(seconds):
    """A whole run of hand-made seconds: PSPO's per kind of command ("--epsilon" given or not) in the order
    run, PPO's from an iterator; PSPO fits 10 times for 1 s each."""
    def fake(cmd, opts):
        run = {"command": " ".join(cmd), "epochs": 2, "wall_s": 50.0, "failed": 1, "episodes": 9, "collect_fifths": [4.0, 2.0]}
        if "--no-shield" in cmd:
            return {**run, "seconds": next(seconds["PPO"]), "fit_s": 0.0, "fits": 0, "fit_share": 0.0, "failed": 4,
                    "phases": {"action selection (pi, shield, recovery)": 5.0, "env steps": 10.0, "compiles": 2.0}}
        kind = "--epsilon" if "--epsilon" in cmd else "--variant"
        return {**run, "seconds": seconds[kind].pop(0), "fit_s": 10.0, "fits": 10,
                "fit_share": 0.2 if kind == "--epsilon" else 0.05,
                "phases": {"action selection (pi, shield, recovery)": 30.0, "env steps": 10.0, "compiles": 3.0}}
    return fake


def test_whole_run_targets_at_the_table2_budget(monkeypatch):
    """Medians over the pairs where both runs finished, the ratios' and fit shares' targets met or missed."""
    seconds = {"--variant": [50.0, 56.0], "--epsilon": [160.0, 170.0], "PPO": iter([40.0, 50.0, 100.0, 100.0, 30.0, 40.0])}
    monkeypatch.setattr(speed, "whole_run", fake_whole_run(seconds))
    cartpole, _, _, plus_llc, user, *parts = comparisons("CartPole-v1", "LunarLanderContinuous-v2")
    assert [c[0] for c in parts] == ["LunarLanderContinuous-v2: PSPO+ --recovery none (the forest alone)",
                                     "LunarLanderContinuous-v2: PSPO+ --epsilon 1 (the planner alone)"]
    assert user[1:3] == (["pspo_continuous.py", "--env-id", "LunarLanderContinuous-v2", "--variant", "plus", "--epsilon",
                          "0.85"], ["pspo_continuous.py", "--env-id", "LunarLanderContinuous-v2", "--epsilon", "0.85",
                                    "--no-shield", "--no-aux"])
    whole = speed.whole_runs([cartpole, user], 2, None)
    seconds["--variant"] = [90.0]
    fake, calls = speed.whole_run, []

    def first_fails(cmd, opts):  # LunarLanderContinuous's PSPO+ run of pair 1: only pair 2 counts
        calls.append(cmd)
        return {"seconds": 1.0, "error": "rc=1, 0 epochs; boom"} if len(calls) == 1 else fake(cmd, opts)

    monkeypatch.setattr(speed, "whole_run", first_fails)
    plus_cp, user, plus_llc = whole + speed.whole_runs([plus_llc], 2, None)
    assert [r["side"] for r in plus_llc["runs"]] == ["PSPO", "PPO", "PPO", "PSPO"]
    assert (plus_cp["ratio"], user["ratio"]) == (53.0 / 45.0, 165.0 / 100.0)
    assert plus_cp["pair_ratios"] == [50.0 / 40.0, 56.0 / 50.0]
    assert plus_llc["pairs"] == [2] and plus_llc["ratio"] == 90.0 / 40.0 and plus_llc["pair_ratios"] == [90.0 / 40.0]
    part = {**plus_cp, "name": "a part", "max_ratio": None}  # no target of its own
    rows = {name: (measured, ok, why) for name, measured, ok, why in speed.targets({"whole": [plus_cp, user, plus_llc, part]})}
    assert not [name for name in rows if name.startswith("a part")]
    user_row = rows["LunarLanderContinuous-v2: PSPO+ --epsilon 0.85, `python pspo_continuous.py --env-id "
                    "LunarLanderContinuous-v2 --variant plus --epsilon 0.85`: whole run <= 1.5x its PPO ablation's"]
    assert user_row == ("165.0 / 100.0 s = 1.65x", False,  # the phases, the largest difference first
                        "with its action selection (pi, shield, recovery) as cheap as PPO's, PSPO would still take "
                        "140.0 s = 1.40x; "  # 165 - 30 + 5
                        "of PSPO's 165.0 s against PPO's 100.0 s: action selection (pi, shield, recovery) 30.0 s "
                        "against 5.0 s; compiles 3.0 s against 2.0 s; env steps 10.0 s against 10.0 s")
    assert rows["CartPole-v1: PSPO+, `python pspo_discrete.py --env-id CartPole-v1 --variant plus`: "
                "whole run <= 1.5x its PPO ablation's"][:2] == ("53.0 / 45.0 s = 1.18x", True)
    assert rows["LunarLanderContinuous-v2: PSPO+, `python pspo_continuous.py --env-id LunarLanderContinuous-v2 "
                "--variant plus`: whole run <= 1.5x its PPO ablation's"][1] is False
    assert rows["LunarLanderContinuous-v2: PSPO+ --epsilon 0.85: shield fitting <= 10% of the PSPO run's wall time"][:2] \
        == ("20.0%", False)
    assert rows["CartPole-v1: PSPO+: shield fitting <= 10% of the PSPO run's wall time"][:2] == ("5.0%", True)


def test_failures_and_screened_settings_by_hand(monkeypatch, tmp_path):
    """Section 1's failures, collection seconds by fifth and the ratio with PPO's action selection; section 3: the
    screened cells of a hand-made screen root, and nothing else of it."""
    monkeypatch.setattr(speed, "whole_run", fake_whole_run({"--variant": [50.0, 56.0], "PPO": iter([40.0, 50.0])}))
    whole = speed.whole_runs(comparisons("CartPole-v1")[:1], 2, None)
    assert speed.seed1(whole[0]) == ["1 / 4", "4.0, 2.0", "0.62"]  # (53 - 30 + 5) / 45
    for cell, per_seed in (("pspo_plus_recovery-horizon25", [(30, 9.0)]), ("pspo_plus_ent-coef0.1", [(1, 1.0)]),
                           ("pspo_plus_recovery-horizon50", [(10, 6.0), (14, 8.0)])):
        for seed, (failed, wall) in enumerate(per_seed, 1):
            run_dir = tmp_path / "CartPole-v1" / cell / f"seed{seed}" / "run"
            run_dir.mkdir(parents=True)
            (run_dir / "config.json").write_text('{"epochs": 3, "steps_per_epoch": 4000}')
            (run_dir / "metrics.csv").write_text("epoch,cumulative_failures,cumulative_episodes,episodic_return,wall_time\n"
                                                 + "".join(f"{e},{failed * e // 3},{9 * e},1.0,{wall * e / 3}\n" for e in (1, 2, 3)))
    monkeypatch.setattr(speed, "SCREEN_ROOT", str(tmp_path))
    monkeypatch.setattr(speed, "RUNS_ROOT", str(tmp_path / "no_runs"))  # no PPO or PSPO cell to compare with
    report = speed.build_report({**REPORT_CTX, "whole": whole})
    assert "| CartPole-v1: PSPO+ | " in report and " | 1 / 4 | 4.0, 2.0 | 0.62 |" in report
    rows = [line for line in report.split("## 3. ")[1].splitlines() if line.startswith("| CartPole-v1 | ")]
    none = "no `{}` run of 3 × 4000 or longer | -"
    assert rows == [f"| CartPole-v1 | `pspo_plus_recovery-horizon25` | 1 | 3 × 4000 | 30.0 | {none.format('ppo')} | "
                    f"{none.format('pspo')} | 1.0 / - | 9 |",
                    f"| CartPole-v1 | `pspo_plus_recovery-horizon50` | 2 | 3 × 4000 | 12.0 ± 2.8 | {none.format('ppo')} | "
                    f"{none.format('pspo')} | 1.0 / - | 7 |"]  # the wall times 6 and 8 s, failures 10 and 14


def test_start_up_target_takes_the_median_of_the_measured_seconds():
    ctx = {**REPORT_CTX, "whole": [], "first_step": [(("pspo_discrete.py", "--epsilon", "0.6"), [2.4, 1.5, 1.9])]}
    rows = {name: (measured, ok) for name, measured, ok, _ in speed.targets(ctx)}
    first = rows["`python pspo_discrete.py --epsilon 0.6`: process start to the first env step <= 2 s (warm compilation cache)"]
    assert first == ("1.90 s", True)  # the median of 2.4, 1.5, 1.9
    assert list(rows) == [next(iter(rows))]  # section 1 not measured: no target of it
    report = speed.build_report(ctx)
    assert "## 2. Start-up" in report and "median 1.90 s (2.40, 1.50, 1.90)" in report
    assert "## 1. Whole runs side by side\n\nNot measured in this run (`--whole-runs 0`)" in report


def test_main_quick_writes_and_prints_the_report(monkeypatch, tmp_path, capsys):
    """--quick: section 1 at a tiny budget (the targets then n/a), one start-up timing; the scripts' defaults."""
    seconds = {"--variant": [60.0, 66.0, 70.0, 80.0], "--epsilon": [90.0, 99.0], "PPO": iter([40.0, 50.0] * 3)}
    budgets = []

    def fake(cmd, opts):
        budgets.append(speed.budget_flags(opts))
        return fake_whole_run(seconds)(cmd, opts)

    monkeypatch.setattr(speed, "whole_run", fake)
    monkeypatch.setattr(speed, "first_step_seconds", lambda cmd, repeats, timeout: [1.0] * repeats)
    out = tmp_path / "speed.md"
    speed.main(["--envs", "CartPole-v1", "--quick", "--out", str(out)])
    report = out.read_text()
    assert report in capsys.readouterr().out
    assert budgets == [["--epochs", "1", "--steps-per-epoch", "256"]] * 12  # PSPO+ and its two parts, 2 pairs
    for script in ("pspo_discrete", "pspo_continuous"):  # the Args defaults of both scripts
        d = importlib.import_module(script).Args()
        assert f"{script}.py: shield_memory {d.shield_memory}, shield_fit {d.shield_fit}, num_envs {d.num_envs}, " in report
    assert "| 2 | 63.0 | 45.0 | 1.40 | 1.50, 1.32 |" in report and "median 1.00 s (1.00)" in report
    assert "**missed**" not in report.split("## Targets")[1].split("first env step")[0]  # n/a at a quick budget


@pytest.mark.parametrize("argv, message", [
    (["--whole-runs", "-1"], "--whole-runs must be >= 0"),
    (["--epochs", "0"], "--epochs and --steps-per-epoch >= 1"),
    (["--envs", "NoSuchEnv-v0"], "NoSuchEnv"),
    (["--whole-runs", "two"], "invalid int value"),
])
def test_bad_input_is_one_line_and_a_non_zero_exit(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        speed.main([*argv, "--out", str(tmp_path / "speed.md")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert ": error: " in err[-1] and message in err[-1] and not (tmp_path / "speed.md").exists()
