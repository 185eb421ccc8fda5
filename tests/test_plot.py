"""benchmarks/plot.py on real run directories: three short pspo_discrete runs (seeds 1 and 2, and seed 1
with --no-shield --no-aux) in run_grid.py's layout; the curves drawn against metrics.csv read with csv,
--group's means, several envs, a run in progress, the command line, and bad input. About 30 s."""

import csv
import json
import os
import shutil
import struct
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import plot  # noqa: E402

SCRIPT = os.path.join(ROOT, "benchmarks", "plot.py")
TINY = ["--epochs", "2", "--steps-per-epoch", "320", "--num-envs", "16", "--eval-every", "0", "--shield-trees", "10",
        "--quiet"]
RUNS = {"pspo_discrete seed 1": ("pspo", 1, []), "pspo_discrete seed 2": ("pspo", 2, []),
        "pspo_discrete --no-shield --no-aux seed 1": ("ppo", 1, ["--no-shield", "--no-aux"])}


def cli(*args, cwd=ROOT):
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def png_size(path) -> tuple[int, int]:
    """(width, height) of a PNG, from its signature and IHDR chunk; fails on anything else."""
    with open(path, "rb") as f:
        head = f.read(24)
    assert os.path.getsize(path) > 1000 and head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def csv_columns(run_dir) -> dict[str, list[float]]:
    with open(os.path.join(run_dir, "metrics.csv"), newline="") as f:
        rows = list(csv.DictReader(f))
    return {c: [float(r[c]) for r in rows] for c in ("epoch", *plot.COLUMNS)}


def check_error(proc, message):
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), proc.stderr
    assert message in lines[0] and "Traceback" not in proc.stderr and proc.stdout == ""


def test_real_runs(tmp_path):
    root = tmp_path / "grid"
    run_dirs = {}  # label -> run directory
    for label, (cell, seed, flags) in RUNS.items():
        seed_dir = root / "CartPole-v1" / cell / f"seed{seed}"
        proc = subprocess.run([sys.executable, "pspo_discrete.py", *TINY, "--seed", str(seed), *flags,
                               "--output-dir", str(seed_dir)], capture_output=True, text=True, cwd=ROOT,
                              env={**os.environ, "WANDB_MODE": "offline"}, timeout=300)
        assert proc.returncode == 0, proc.stderr
        (run_dirs[label],) = [str(p) for p in seed_dir.iterdir()]
    expected = {label: csv_columns(d) for label, d in run_dirs.items()}

    # Found under the grid's root and under its env directory alike; a run directory given directly too.
    found = plot.find_runs([str(root)])
    assert sorted(found) == sorted(os.path.realpath(d) for d in run_dirs.values())
    assert plot.find_runs([str(root / "CartPole-v1"), run_dirs["pspo_discrete seed 1"]]) == found

    # One curve per run, labelled by seed and the flags that differ, drawing exactly metrics.csv.
    drawn = plot.plot(found, str(tmp_path / "a.png"))
    assert set(drawn) == {("CartPole-v1", c) for c in plot.COLUMNS}
    for (env, column), lines in drawn.items():
        assert sorted(label for label, _, _ in lines) == sorted(RUNS)
        for label, x, y in lines:
            assert list(x) == expected[label]["epoch"] == [1.0, 2.0]
            np.testing.assert_allclose(y, expected[label][column])
    single_height = png_size(tmp_path / "a.png")[1]

    # --group: the two seeds make one curve, their mean; the ablation stays apart.
    drawn = plot.plot(found, str(tmp_path / "g.png"), group=True)
    png_size(tmp_path / "g.png")
    for (env, column), lines in drawn.items():
        curves = {label: y for label, _, y in lines}
        assert set(curves) == {"pspo_discrete (n=2)", "pspo_discrete --no-shield --no-aux (n=1)"}
        seeds = [expected[f"pspo_discrete seed {s}"][column] for s in (1, 2)]
        np.testing.assert_allclose(curves["pspo_discrete (n=2)"], np.mean(seeds, axis=0))
        np.testing.assert_allclose(curves["pspo_discrete --no-shield --no-aux (n=1)"],
                                   expected["pspo_discrete --no-shield --no-aux seed 1"][column])

    # A run in progress (one row logged so far) is drawn as far as it goes; another env gets its own row.
    partial, other = tmp_path / "more" / "partial", tmp_path / "more" / "other"
    shutil.copytree(run_dirs["pspo_discrete seed 2"], partial)
    shutil.copytree(run_dirs["pspo_discrete seed 1"], other)
    with open(partial / "metrics.csv") as f:
        header, first = f.readlines()[:2]
    (partial / "metrics.csv").write_text(header + first)
    config = json.loads((other / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "gym_id": "LunarLander-v3"}))
    drawn = plot.plot(plot.find_runs([str(tmp_path / "more")]), str(tmp_path / "m.png"))
    assert sorted(drawn) == sorted((env, c) for env in ("CartPole-v1", "LunarLander-v3") for c in plot.COLUMNS)
    (label, x, y), = drawn["CartPole-v1", "cumulative_failures"]
    assert label == "pspo_discrete seed 2" and list(x) == [1.0]
    assert list(y) == expected["pspo_discrete seed 2"]["cumulative_failures"][:1]
    assert png_size(tmp_path / "m.png")[1] == 2 * single_height

    # The command line: default --out in the current directory, the path printed last.
    work = tmp_path / "work"
    work.mkdir()
    proc = cli(root, cwd=work)
    assert proc.returncode == 0 and proc.stdout.strip().splitlines()[-1] == "runs.png", proc.stderr
    png_size(work / "runs.png")
    # An --out that cannot be written: the error line, nothing written.
    for out in (tmp_path / "missing" / "x.png", work):
        check_error(cli(root, "--out", out), "cannot write --out")
    assert not (tmp_path / "missing").exists() and os.listdir(work) == ["runs.png"]


def fake_run(path, metrics="epoch,cumulative_failures,episodic_return\n", config='{"gym_id": "CartPole-v1"}'):
    path.mkdir(parents=True)
    (path / "metrics.csv").write_text(metrics)
    (path / "config.json").write_text(config)
    return path


@pytest.mark.parametrize("case,message", [
    ("missing", "does not exist"),
    ("empty", "no run directory"),
    ("no_metrics", "no run directory"),
    ("no_epoch_yet", "has logged an epoch yet"),
    ("bad_config", "cannot read the run"),
    ("no_args", "required"),
])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, case, message):
    arg = tmp_path / "arg"
    if case == "empty":
        arg.mkdir()
    elif case == "no_metrics":
        (arg / "run").mkdir(parents=True)
        (arg / "run" / "config.json").write_text("{}")
    elif case == "no_epoch_yet":
        fake_run(arg / "run")
    elif case == "bad_config":
        fake_run(arg / "run", metrics="epoch,cumulative_failures,episodic_return\n1,0,1.0\n", config="{")
    out = tmp_path / "out.png"
    check_error(cli(*([] if case == "no_args" else [arg]), "--out", out), message)
    assert not out.exists()
