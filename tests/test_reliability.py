"""Checkpoints and resume, the non-finite guard, and bad input for every training script."""

import csv
import glob
import os
import pickle
import signal
import subprocess
import sys
import time

import pytest

from shield.runs import CHECKPOINT_VERSION, TIMING_COLUMNS, ArgumentError, NonFiniteError, parse

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = {**os.environ, "WANDB_MODE": "offline"}

# script -> (an env it accepts, an env of the other action space, its small smoke flags)
PSPO = {
    "pspo_discrete.py": ("CartPole-v1", "InvertedPendulum-v2",
                         ["--steps-per-epoch", "200", "--num-envs", "4", "--shield-trees", "10", "--epsilon", "0.5",
                          "--n-ss-update", "5", "--eval-every", "2", "--eval-episodes", "2"]),
    "pspo_continuous.py": ("InvertedPendulum-v2", "CartPole-v1",
                           ["--steps-per-epoch", "200", "--num-envs", "4", "--shield-trees", "10", "--epsilon", "0.5",
                            "--n-ss-update", "3", "--eval-every", "2", "--eval-episodes", "2"]),
}
SCRIPTS = {
    **PSPO,
    "baselines/vpg_discrete.py": ("CartPole-v1", "InvertedPendulum-v2",
                                  ["--steps-per-epoch", "200", "--num-envs", "2", "--eval-every", "2",
                                   "--eval-episodes", "2"]),
    "baselines/vpg_continuous.py": ("InvertedPendulum-v2", "CartPole-v1",
                                    ["--steps-per-epoch", "200", "--num-envs", "2", "--eval-every", "2",
                                     "--eval-episodes", "2"]),
    "baselines/sac_continuous.py": ("InvertedPendulum-v2", "CartPole-v1",
                                    ["--steps-per-epoch", "100", "--num-envs", "1", "--start-steps", "50",
                                     "--update-after", "50", "--update-every", "50", "--eval-every", "2",
                                     "--eval-episodes", "2"]),
}


def pspo_state_continues(cut, final, total_steps):
    """The shield keeps learning from the one it was cut at: its unsafe samples are all kept."""
    assert final["shield"].n_unsafe >= cut["shield"].n_unsafe


def replay_continues(cut, final, total_steps):
    """The replay buffer holds every transition of both parts (its capacity is the total steps)."""
    assert cut["replay"]["size"] == total_steps // 2
    assert final["replay"]["size"] == total_steps and final["replay"]["capacity"] == total_steps
    assert all(len(v) == total_steps for v in final["replay"]["data"].values())


# script -> (epochs of the kill-and-resume test, a check of the final checkpoint's state against
# the one the run was cut at); checkpoints every 2 epochs, the kill comes once epoch 3 is logged.
RESUME = {
    "pspo_discrete.py": (5, pspo_state_continues),
    "pspo_continuous.py": (5, pspo_state_continues),
    "baselines/sac_continuous.py": (4, replay_continues),
}


def load_script(script):
    """Import a training script as a module (its main() is not run)."""
    import importlib.util

    name = os.path.basename(script)[:-3]
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, script))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def cmd(script, *flags):
    return [sys.executable, os.path.join(ROOT, script), "--quiet", *flags]


def rows_of(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def untimed(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def check_continuity(rows, epochs):
    assert [int(r["epoch"]) for r in rows] == list(range(1, epochs + 1))
    steps = int(rows[0]["global_step"])
    cum_e = cum_f = 0
    for i, r in enumerate(rows):
        assert int(r["global_step"]) == steps * (i + 1)
        cum_e += int(r["episodes"])
        cum_f += int(r["failures"])
        assert (int(r["cumulative_episodes"]), int(r["cumulative_failures"])) == (cum_e, cum_f)


@pytest.mark.parametrize("script", sorted(RESUME))
def test_kill_and_resume_continues_the_run(tmp_path, script):
    env_id, _, small = SCRIPTS[script]
    epochs, check_state = RESUME[script]
    flags = ["--env-id", env_id, *small, "--epochs", str(epochs), "--checkpoint-every", "2"]
    full = subprocess.run(cmd(script, *flags, "--output-dir", str(tmp_path / "full")), capture_output=True, text=True,
                          cwd=ROOT, env=ENV, timeout=600)
    assert full.returncode == 0, full.stderr
    (full_dir,) = glob.glob(str(tmp_path / "full" / "*"))

    # Hard kill once epoch 3 is logged: the checkpoint is from epoch 2, the row of epoch 3 must go.
    proc = subprocess.Popen(cmd(script, *flags, "--output-dir", str(tmp_path / "cut")), cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:
        dirs = glob.glob(str(tmp_path / "cut" / "*"))
        if dirs and os.path.exists(os.path.join(dirs[0], "metrics.csv")) and len(rows_of(dirs[0])) >= 3:
            break
        time.sleep(0.02)  # an epoch of the small SAC run takes well under a second
    proc.kill()
    proc.wait()
    (cut_dir,) = glob.glob(str(tmp_path / "cut" / "*"))
    with open(os.path.join(cut_dir, "checkpoint.pkl"), "rb") as f:
        saved = pickle.load(f)
    assert saved["epoch"] == 2

    resumed = subprocess.run(cmd(script, "--resume", cut_dir), capture_output=True, text=True, cwd=ROOT, env=ENV,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    assert "continuing at epoch 3" in resumed.stderr
    rows, reference = rows_of(cut_dir), rows_of(full_dir)
    check_continuity(rows, epochs)
    # Up to the checkpoint the run is the uninterrupted one; the counters then continue from it.
    assert untimed(rows[:2]) == untimed(reference[:2])
    assert int(rows[2]["cumulative_episodes"]) == int(reference[1]["cumulative_episodes"]) + int(rows[2]["episodes"])
    # The resumed run continued from the saved state (shield, replay buffer).
    with open(os.path.join(cut_dir, "checkpoint.pkl"), "rb") as f:
        final = pickle.load(f)
    assert final["epoch"] == epochs and final["args"]["seed"] == saved["args"]["seed"]
    check_state(saved["state"], final["state"], int(rows[-1]["global_step"]))
    # Resuming a finished run does nothing, successfully.
    again = subprocess.run(cmd(script, "--resume", cut_dir), capture_output=True, text=True, cwd=ROOT, env=ENV)
    assert again.returncode == 0 and "already finished" in again.stderr
    assert len(rows_of(cut_dir)) == epochs


@pytest.mark.parametrize("script", sorted(PSPO))
def test_sigterm_checkpoints_after_the_epoch(tmp_path, script):
    env_id, _, small = PSPO[script]
    flags = ["--env-id", env_id, *small, "--epochs", "50", "--checkpoint-every", "0"]
    proc = subprocess.Popen(cmd(script, *flags, "--output-dir", str(tmp_path)), cwd=ROOT, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline:
        dirs = glob.glob(str(tmp_path / "*"))
        if dirs and os.path.exists(os.path.join(dirs[0], "metrics.csv")) and len(rows_of(dirs[0])) >= 1:
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "--resume" in err and "Traceback" not in err
    (run_dir,) = glob.glob(str(tmp_path / "*"))
    with open(os.path.join(run_dir, "checkpoint.pkl"), "rb") as f:
        saved = pickle.load(f)
    rows = rows_of(run_dir)
    assert saved["epoch"] == len(rows) and len(rows) < 50
    assert not glob.glob(os.path.join(run_dir, "*.tmp"))


@pytest.mark.parametrize("script", sorted(PSPO))
def test_non_finite_loss_stops_with_checkpoint(tmp_path, monkeypatch, script):
    import jax
    import jax.numpy as jnp

    module = load_script(script)
    # A PPO loss that turns NaN in epoch 1: the guard must name the phase and the epoch, and leave
    # the state the epoch started from (epoch 0, finite) as the checkpoint.
    real = module.ppo_policy_loss
    monkeypatch.setattr(module, "ppo_policy_loss", lambda *a: (lambda l, aux: (l * jnp.nan, aux))(*real(*a)))
    env_id = PSPO[script][0]
    args, spec, _ = parse(module.Args, script[:-3], module.validate,
                          ["--env-id", env_id, "--steps-per-epoch", "64", "--num-envs", "2", "--epochs", "2",
                           "--quiet", "--eval-every", "0", "--output-dir", str(tmp_path)])
    with pytest.raises(NonFiniteError, match="non-finite policy phase .* at epoch 1"):
        module.main(args, spec)
    (run_dir,) = glob.glob(str(tmp_path / "*"))
    with open(os.path.join(run_dir, "checkpoint.pkl"), "rb") as f:
        saved = pickle.load(f)
    assert saved["epoch"] == 0
    leaves = jax.tree.leaves(saved["state"]["actor"]["params"])
    assert leaves and all(bool(jnp.isfinite(x).all()) for x in leaves)


def _bad_inputs(script, tmp_path):
    env_id, other_env, _ = SCRIPTS[script]
    not_a_run = tmp_path / "not_a_run"
    not_a_run.mkdir()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    for name in ("metrics.csv", "config.json"):
        (foreign / name).write_text("epoch\n")
    with open(foreign / "checkpoint.pkl", "wb") as f:
        pickle.dump({"script": "some_other_script", "version": 1}, f)
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    for name in ("metrics.csv", "config.json"):
        (garbage / name).write_text("epoch\n")
    (garbage / "checkpoint.pkl").write_bytes(b"not a pickle")
    a_file = tmp_path / "a_file"  # an output dir below a file cannot be created, even by root
    a_file.write_text("")
    return [
        (["--epochs", "0"], "--epochs"),
        (["--steps-per-epoch", "-5"], "--steps-per-epoch"),
        (["--seed", "x"], None),  # tyro's own message
        (["--seed", "-1"], "--seed"),  # numpy, sklearn and gymnasium would fail on it after the run dir exists
        (["--seed", str(2**32)], "--seed"),
        (["--env-id", "NoSuchEnv-v9"], "supported"),
        (["--env-id", other_env], "use "),
        (["--resume", str(tmp_path / "missing")], "not a directory"),
        (["--resume", str(not_a_run)], "checkpoint"),
        (["--resume", str(foreign)], "some_other_script"),
        (["--resume", str(garbage)], "cannot read"),
        (["--resume", str(not_a_run), "--seed", "7"], "only --epochs and --quiet"),  # would be ignored silently
        (["--output-dir", str(a_file / "sub")], "not writable"),
    ] + ([(["--output-dir", "/proc/pspo_no_such_dir"], "not writable")]  # writable by mode bits to root, yet not
         if os.path.isdir("/proc/self") else [])


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_bad_input_table(tmp_path, script):
    """Every bad input is refused by the parser with a message naming it, before anything is written."""
    module = load_script(script)
    out = tmp_path / "out"
    for flags, message in _bad_inputs(script, tmp_path):
        if message is None:
            continue
        extra = [] if "--output-dir" in flags or "--resume" in flags else ["--output-dir", str(out)]
        with pytest.raises(ArgumentError) as err:
            parse(module.Args, script[:-3], module.validate, [*flags, *extra])
        assert message in str(err.value), (flags, str(err.value))
        assert "\n" not in str(err.value)
        assert not out.exists(), flags


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_bad_input_from_the_shell_is_one_line(tmp_path, script):
    """The same refusal from the command line: one "error:" line, a non-zero exit, no traceback; tyro's own
    refusals (a word for a number, a value not among the choices, an unknown flag) too, not its box."""
    out = tmp_path / "out"
    for flags, needle in ((["--env-id", SCRIPTS[script][1]], ""), (["--seed", "x"], "Error parsing --seed"),
                          (["--bogus"], "Unrecognized options: --bogus")):
        proc = subprocess.run(cmd(script, *flags, "--output-dir", str(out)), capture_output=True, text=True,
                              cwd=ROOT, env=ENV, timeout=120)
        assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr
        lines = [l for l in proc.stderr.splitlines() if l.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], proc.stderr
        assert not out.exists()


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_help_says_what_a_none_default_means_once(script, capsys):
    """Fields defaulting to None explain the default in their docstring; tyro's "(default: None)" is left out."""
    import tyro

    with pytest.raises(SystemExit):
        tyro.cli(load_script(script).Args, args=["--help"])
    text = capsys.readouterr().out
    assert "--epochs" in text and "Table 2 budget" in text
    assert "(default: None)" not in text and "(default: 4000)" in text
    assert "{None" not in text and "None}" not in text  # metavars read as numbers or words
    variants = getattr(load_script(script), "VARIANTS", None)
    if variants:  # every option a variant sets names both variants' values in its help
        flags, flag = {}, None
        for line in text.splitlines():  # each flag's block of the help, its lines joined
            cells = line.strip("│ ").split()
            if cells and cells[0].startswith("--"):
                flag = cells[0][2:].replace("-", "_")
            if flag is not None:
                flags[flag] = flags.get(flag, "") + " " + " ".join(cells)
        for name in variants["plus"]:
            said = flags[name]
            assert str(variants["plus"][name]) in said, (name, said)
            assert ("Table 1" if variants["paper"][name] is None else str(variants["paper"][name])) in said, (name, said)


def test_write_probe_tries_for_real_and_leaves_nothing(tmp_path):
    from shield.runs import _creatable_dir, check_output_file
    assert _creatable_dir(str(tmp_path / "new" / "deeper"))
    assert not (tmp_path / "new").exists() and os.listdir(tmp_path) == []  # the probe is gone
    if os.path.isdir("/proc/self"):  # os.access says yes to root here; making a directory does not
        assert not _creatable_dir("/proc/pspo_no_such_dir")
        with pytest.raises(ArgumentError, match="cannot be written"):
            check_output_file("/proc/pspo_no_such_file.md")


def test_resume_of_a_checkpoint_older_than_an_option_keeps_the_run_as_it_began(tmp_path):
    """A variant option added after a checkpoint was written takes its paper value there (the code as it was),
    not the variant's new one; an option the code no longer has is refused in one line."""
    import dataclasses

    module = load_script("pspo_continuous.py")
    fresh, _, _ = parse(module.Args, "pspo_continuous", module.validate,
                        ["--env-id", "LunarLanderContinuous-v2", "--variant", "plus", "--output-dir", str(tmp_path / "out")])
    assert fresh.penalty_std_schedule == "linear"
    old_args = dataclasses.asdict(fresh)
    del old_args["penalty_std_schedule"]  # as a checkpoint written before the option existed
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}")
    (run / "metrics.csv").write_text("")

    def write(args):
        with open(run / "checkpoint.pkl", "wb") as f:
            pickle.dump({"version": CHECKPOINT_VERSION, "script": "pspo_continuous", "args": args, "epoch": 1}, f)

    write(old_args)
    resumed, _, _ = parse(module.Args, "pspo_continuous", module.validate, ["--resume", str(run)])
    assert resumed.penalty_std_schedule == "constant" and resumed.substitute_update == "penalty"  # still plus
    write({**old_args, "fallback": "lowest"})  # an option since removed
    with pytest.raises(ArgumentError) as err:
        parse(module.Args, "pspo_continuous", module.validate, ["--resume", str(run)])
    assert "no longer has (fallback)" in str(err.value) and "\n" not in str(err.value)
