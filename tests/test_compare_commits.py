"""benchmarks/compare_commits.py: the result check and the medians it reports, and one real
comparison of HEAD against itself. The speeds themselves are never asserted."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import compare_commits as cc  # noqa: E402


def _rows(sps, failures):
    return [{"epoch": str(i + 1), "sps": str(s), "wall_time": str(10.0 * (i + 1)), "failures": str(f)}
            for i, (s, f) in enumerate(zip(sps, failures))]


def test_warm_sps_leaves_out_the_first_epoch():
    assert cc.warm_sps(_rows([100, 300, 200, 900], [0] * 4)) == 300  # median of 300, 200, 900
    assert cc.warm_sps(_rows([100], [0])) is None


def test_result_difference_ignores_timing_columns_only():
    a = _rows([100, 200, 300], [1, 2, 3])
    assert cc.result_difference(a, _rows([999, 1, 5], [1, 2, 3])) is None
    assert cc.result_difference(a, _rows([100, 200, 300], [1, 4, 3])) == "epoch 2: failures 2 vs 4"
    assert cc.result_difference(a, a[:2]) == "3 vs 2 epochs"


def test_summarise_takes_medians_over_repeats_and_their_ratio():
    base = [_rows([1, 100, 100], [0, 0, 0]), _rows([1, 300, 300], [0, 0, 0]), _rows([1, 200, 200], [0, 0, 0])]
    head = [_rows([1, 400, 400], [0, 0, 0]), _rows([1, 500, 500], [0, 0, 0]), _rows([1, 450, 450], [0, 0, 0])]
    s = cc.summarise("x.py", base, head)
    assert (s["base_sps"], s["head_sps"], s["ratio"]) == (200, 450, 2.25) and s["same_results"]
    head[0][1]["failures"] = "7"
    s = cc.summarise("x.py", base, head)
    assert not s["same_results"] and s["difference"] == "epoch 2: failures 0 vs 7"


def _in_git_checkout():
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode == 0


@pytest.mark.skipif(not _in_git_checkout(), reason="needs the repository's git history")
def test_head_against_itself_gives_the_same_results(tmp_path):
    out = tmp_path / "ab.md"
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "compare_commits.py"), "--base", "HEAD", "--head", "HEAD", "--repeats", "1",
         "--epochs", "2", "--out", str(out), "--command",
         "pspo_discrete.py --env-id CartPole-v1 --num-envs 4 --steps-per-epoch 200"],
        cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    row = [line for line in out.read_text().splitlines() if line.startswith("| `pspo_discrete.py")]
    assert len(row) == 1 and row[0].endswith("| yes |")  # same seed, same code: same metrics.csv
    worktrees = subprocess.run(["git", "worktree", "list"], cwd=ROOT, capture_output=True, text=True).stdout
    assert "pspo_compare_" not in worktrees  # both temporary checkouts are removed


def test_a_revision_that_is_not_a_commit_is_one_line_and_exit_2():
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "compare_commits.py"), "--base",
                           "no-such-revision-x"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.strip().count("\n") == 0 and "not a commit" in proc.stderr
