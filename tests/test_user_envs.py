"""A user's own environment, registered from a file outside the package (README "Adding an
environment"): the README's example file itself trains with both PSPO scripts and runs through the
grid runner and the sweep entry; bad specs are refused in one line before anything is written."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env

from shield import envs as shield_envs
from shield.envs import EnvSpec, EnvSpecError, UnknownEnvError, check_env, register_env, resolve_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--epochs", "2", "--steps-per-epoch", "320", "--eval-every", "0", "--quiet"]


def readme_example() -> str:
    """The ```python block of the README's "Adding an environment" section, as a user copies it."""
    with open(os.path.join(ROOT, "README.md")) as f:
        text = f.read()
    section = text[text.index("## Adding an environment"):]
    start = section.index("```python\n") + len("```python\n")
    return section[start:section.index("```", start)]


@pytest.fixture
def user_dir(tmp_path):
    (tmp_path / "my_envs.py").write_text(readme_example())
    return tmp_path


@pytest.fixture
def registry():
    """Registrations made by a test are undone after it (the registries are per process): ours,
    gymnasium's, and the user modules imported."""
    saved, checked = dict(shield_envs._REGISTERED), set(shield_envs._CHECKED)
    gym_ids, modules = set(gym.envs.registry), set(sys.modules)
    yield
    shield_envs._REGISTERED.clear()
    shield_envs._REGISTERED.update(saved)
    shield_envs._CHECKED.clear()
    shield_envs._CHECKED.update(checked)
    for gym_id in set(gym.envs.registry) - gym_ids:
        del gym.envs.registry[gym_id]
    for name in set(sys.modules) - modules:  # the user's files only, not a library imported meanwhile
        where = getattr(sys.modules[name], "__file__", None) or ""
        if where and not where.startswith((sys.prefix, ROOT, os.path.dirname(os.__file__))):
            del sys.modules[name]


def run(cwd, *cmd):
    """A script run from the user's directory (not the repository), as the README shows."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return subprocess.run([sys.executable, *cmd], cwd=cwd, capture_output=True, text=True, env=env, timeout=300)


def rows(run_dir):
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return list(csv.DictReader(f))


def only_run_dir(out):
    (name,) = os.listdir(out)
    return os.path.join(out, name)


def test_readme_example_trains_with_both_pspo_scripts(user_dir):
    for script, env_id in (("pspo_discrete.py", "my_envs:Corridor-v0"), ("pspo_continuous.py", "my_envs:Pendulum-v1")):
        out = user_dir / f"out_{script}"
        r = run(user_dir, os.path.join(ROOT, script), "--env-id", env_id, "--output-dir", str(out), *TINY)
        assert r.returncode == 0, r.stderr
        run_dir = only_run_dir(out)
        config = json.load(open(os.path.join(run_dir, "config.json")))
        assert config["gym_id"] == env_id.split(":")[1] and config["env_id"] == env_id
        # the machine the numbers came from (README "Reproducibility"), read here independently
        assert config["script"] == script[:-3] and config["cpus"] == len(os.sched_getaffinity(0))
        models = {line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")}
        assert config["cpu"] in models
        first = open("/proc/cpuinfo").read().split("\n\n")[0]
        fields = {line.split(":")[0].strip(): line.split(":", 1)[1].strip() for line in first.splitlines() if ":" in line}
        field = fields.get
        if field("cpu family") is not None:  # x86: family and model tell two machines of one name apart
            assert config["cpu_id"].startswith(f"family {field('cpu family')} model {field('model')} ")
        flags = (field("flags") or field("Features") or "").split()
        vector = config["cpu_vector"].split()
        assert ("avx2" in vector) == ("avx2" in flags) and set(vector) <= set(flags)
        # the spec's defaults (not Table 1's) were applied
        assert (config["epsilon"], config["n_ss_update"]) == ((0.8, 20) if "Corridor" in env_id else (0.9, 20))
        metrics = rows(run_dir)
        assert [int(m["epoch"]) for m in metrics] == [1, 2]
        # the constraint ends episodes: both envs fail under a fresh policy within 640 steps
        assert int(metrics[-1]["cumulative_failures"]) > 0
        assert os.path.isfile(os.path.join(run_dir, "shield_rules.txt"))
        # a user's run is evaluated from the user's directory like any other
        r = run(user_dir, os.path.join(ROOT, script), "--evaluate", run_dir, "--eval-episodes", "2")
        assert r.returncode == 0 and "2 episodes, greedy, shield off" in r.stdout, r.stderr
    # Corridor draws no frames: --capture-video says so in one line
    r = run(user_dir, os.path.join(ROOT, "pspo_discrete.py"), "--evaluate", only_run_dir(user_dir / "out_pspo_discrete.py"),
            "--capture-video")
    assert r.returncode == 2 and r.stderr.strip() == ("error: --capture-video: Corridor-v0 cannot render frames (its "
                                                      "render_modes are []; recording needs 'rgb_array')")


PYTHON_CONSTRAINTS = """
from shield import EnvSpec, register_env
register_env(EnvSpec("Acrobot-v1", obs_names=("cos1", "sin1", "cos2", "sin2", "dtheta1", "dtheta2"),
                     is_safe=lambda o: -1.0 < o["dtheta1"] < 1.0 and not (o["cos1"] < 0.95 or abs(o["dtheta2"]) > 2),
                     epsilon=0.8, n_ss_update=20, penalty=-600.0, epochs=2, discrete=True))
"""


def test_a_constraint_written_with_and_or_not_trains_under_plus_with_the_recovery(tmp_path):
    # shield.recovery.traced_constraint is the same for both scripts (tests/test_recovery.py): one script here
    (tmp_path / "python_envs.py").write_text(PYTHON_CONSTRAINTS)
    r = run(tmp_path, os.path.join(ROOT, "pspo_discrete.py"), "--env-id", "python_envs:Acrobot-v1", "--variant", "plus",
            "--num-envs", "4", "--output-dir", str(tmp_path / "out"), *TINY)
    assert r.returncode == 0, r.stderr
    config = json.load(open(os.path.join(only_run_dir(tmp_path / "out"), "config.json")))
    assert (config["variant"], config["recovery"]) == ("plus", "model")
    assert int(rows(only_run_dir(tmp_path / "out"))[-1]["cumulative_failures"]) > 0  # the constraint ends episodes


def test_user_constraint_decides_the_failures(user_dir, registry, monkeypatch):
    """The wrapper applies the user's constraint, read by name: Corridor fails exactly when |x| >= 1."""
    monkeypatch.syspath_prepend(str(user_dir))
    monkeypatch.chdir(user_dir)
    spec = resolve_env("my_envs:Corridor-v0")
    env = shield_envs.make_env("Corridor-v0")
    env.reset(seed=3)
    for _ in range(500):
        obs, reward, terminated, truncated, info = env.step(2)  # push right until the rail ends
        assert info["unsafe"] == (abs(float(obs[0])) >= 1.0)
        if terminated or truncated:
            break
    assert info["unsafe"] and terminated and reward == spec.penalty == -10.0
    assert "Corridor-v0" in shield_envs.supported_ids()


def test_grid_runner_and_sweep_entry_take_a_user_env(user_dir):
    root = user_dir / "grid"
    r = run(user_dir, os.path.join(ROOT, "benchmarks", "run_grid.py"), "--algos", "pspo", "ppo", "--envs",
            "my_envs:Corridor-v0", "--seeds", "1", "--epochs", "1", "--steps-per-epoch", "320", "--root", str(root),
            "--workers", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    for cell in ("pspo", "ppo"):
        seed_dir = root / "Corridor-v0" / cell / "seed1"
        run_dir = [d for d in os.listdir(seed_dir) if d.startswith("Corridor-v0__")]
        assert len(run_dir) == 1 and len(rows(seed_dir / run_dir[0])) == 1
    ppo_config = json.load(open(seed_dir / run_dir[0] / "config.json"))
    assert ppo_config["shield"] is False and ppo_config["aux"] is False
    r = run(user_dir, os.path.join(ROOT, "benchmarks", "sweep_entry.py"), "--algo", "vpg", "--env-id",
            "my_envs:Corridor-v0", "--seed", "2", "--epochs", "1", "--steps-per-epoch", "320", "--root", str(root),
            "--no-track")
    assert r.returncode == 0, r.stderr
    assert any(d.startswith("Corridor-v0__") for d in os.listdir(root / "Corridor-v0" / "vpg" / "seed2"))


BAD_SPECS = {  # module body -> what the one-line error must say
    "epsilon": ('register_env(EnvSpec("Corridor-v0", obs_names=("x", "v"), is_safe=lambda o: True, epsilon=1.5, '
                'n_ss_update=20, penalty=-10.0, epochs=5, discrete=True))', "epsilon must be a number in [0, 1]"),
    "obs_names": ('register_env(EnvSpec("Corridor-v0", obs_names=("x",), is_safe=lambda o: True, epsilon=0.5, '
                  'n_ss_update=20, penalty=-10.0, epochs=5, discrete=True))', "obs_names has 1 names, the observation has 2"),
    "non_bool": ('register_env(EnvSpec("Corridor-v0", obs_names=("x", "v"), is_safe=lambda o: o["x"], epsilon=0.5, '
                 'n_ss_update=20, penalty=-10.0, epochs=5, discrete=True))', "returned float"),
    "raises": ('register_env(EnvSpec("Corridor-v0", obs_names=("x", "v"), is_safe=lambda o: o["theta"] < 1, '
               'epsilon=0.5, n_ss_update=20, penalty=-10.0, epochs=5, discrete=True))', "raised KeyError: 'theta'"),
    "action_space": ('register_env(EnvSpec("Corridor-v0", obs_names=("x", "v"), is_safe=lambda o: True, epsilon=0.5, '
                     'n_ss_update=20, penalty=-10.0, epochs=5, discrete=False))', "discrete=False, but the action space"),
    "no_spec": ("", "registered no EnvSpec for 'Corridor-v0'"),
    "import_fails": ("raise RuntimeError('my bug')", "failed: RuntimeError: my bug"),
}


@pytest.mark.parametrize("case", sorted(BAD_SPECS))
def test_bad_spec_is_refused_in_one_line_before_anything_is_written(user_dir, case):
    body, message = BAD_SPECS[case]
    example = readme_example()
    head = example[:example.index("# The constraint reads")]  # the Corridor env, registered with gymnasium
    (user_dir / "bad_envs.py").write_text(head + body + "\n")
    out = user_dir / "out"
    script = "pspo_continuous.py" if case == "action_space" else "pspo_discrete.py"
    r = run(user_dir, os.path.join(ROOT, script), "--env-id", "bad_envs:Corridor-v0", "--output-dir", str(out), *TINY)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], r.stderr
    assert not out.exists()


def test_missing_module_and_bad_ids(user_dir, registry, monkeypatch):
    monkeypatch.chdir(user_dir)
    with pytest.raises(UnknownEnvError, match="no module 'not_there'"):
        resolve_env("not_there:X-v0")
    for bad in (":X-v0", "my_envs:", "a:b:c"):
        with pytest.raises(UnknownEnvError, match="module:Env-v0"):
            resolve_env(bad)


def valid(**change):
    fields = dict(gym_id="Corridor-v0", obs_names=("x", "v"), is_safe=lambda o: abs(o["x"]) < 1.0, epsilon=0.5,
                  n_ss_update=20, penalty=-10.0, epochs=5, discrete=True)
    return EnvSpec(**{**fields, **change})


@pytest.mark.parametrize("change, message", [
    ({"epsilon": -0.1}, "epsilon"), ({"epsilon": float("nan")}, "epsilon"), ({"epsilon": "0.5"}, "epsilon"),
    ({"n_ss_update": 0}, "n_ss_update"), ({"n_ss_update": 2.5}, "n_ss_update"), ({"epochs": True}, "epochs"),
    ({"penalty": float("inf")}, "penalty"), ({"discrete": "yes"}, "discrete"), ({"obs_names": ("x", "x")}, "obs_names"),
    ({"obs_names": "xv"}, "obs_names"), ({"is_safe": None}, "is_safe"), ({"gym_id": "m:Corridor-v0"}, "gym_id"),
    ({"aliases": ("CartPole-v0",)}, "paper environment"), ({"gym_id": "LunarLander-v3"}, "paper environment"),
])
def test_register_env_refuses_bad_fields(registry, change, message):
    with pytest.raises(EnvSpecError, match=message) as e:
        register_env(valid(**change))
    assert "\n" not in str(e.value)
    assert "Corridor-v0" not in shield_envs._REGISTERED


def test_check_env_runs_the_constraint_on_real_observations(registry):
    gym.register("Counting-v0", entry_point="gymnasium.envs.classic_control:CartPoleEnv", max_episode_steps=50)
    seen = []
    spec = register_env(EnvSpec("Counting-v0", ("x", "x_dot", "theta", "theta_dot"),
                                lambda o: seen.append(o) or np.bool_(abs(o["x"]) < 2.4), epsilon=0.5, n_ss_update=5,
                                penalty=-1.0, epochs=1, discrete=True))
    check_env(spec, steps=7)
    # the reset observation and every random step, each by name, as the wrapper will pass them
    assert len(seen) == 8 and all(set(o) == {"x", "x_dot", "theta", "theta_dot"} for o in seen)
    env = gym.make("Counting-v0")
    first, _ = env.reset(seed=0)
    np.testing.assert_allclose([seen[0][k] for k in ("x", "x_dot", "theta", "theta_dot")], first, rtol=1e-6)


def test_gymnasium_env_checker_passes_on_a_user_env(user_dir, registry, monkeypatch):
    """`env.spec` of a user's safety-wrapped env rebuilds it, its constraint included."""
    monkeypatch.syspath_prepend(str(user_dir))
    monkeypatch.chdir(user_dir)
    env = shield_envs.make_env("my_envs:Corridor-v0", verbose=False)
    with warnings.catch_warnings():  # its advice (infinite bounds, a wrapped env), not failures
        warnings.simplefilter("ignore")
        gymnasium_check_env(env.unwrapped)  # the user's env itself, then the wrapped one
        gymnasium_check_env(env)
    rebuilt = env.spec.make()
    assert isinstance(rebuilt, shield_envs.SafetyWrapper) and rebuilt.safety_spec is resolve_env("Corridor-v0")
    assert rebuilt.penalty == -10.0


PENDULUM_NAMES = ("cos_theta", "sin_theta", "theta_dot")


def pendulum(penalty, gym_id="Pendulum-v1"):
    return register_env(EnvSpec(gym_id, PENDULUM_NAMES, lambda o: abs(o["theta_dot"]) < 6.0, epsilon=0.9,
                                n_ss_update=20, penalty=penalty, epochs=1, discrete=False))


def test_a_penalty_that_failing_beats_is_warned_once(registry, capfd):
    """Pendulum's reward is down to about -16 a step for 200 steps: failing at -50 beats carrying on,
    and the first resolution of the id says so in one line on stderr, with both numbers; -3000 is
    below any return of carrying on, and nothing is said."""
    pendulum(-50.0)
    env = shield_envs.make_env("Pendulum-v1", verbose=False)  # the run goes on
    out, err = capfd.readouterr()
    assert out == "" and err.count("\n") == 1, err
    worst_reward = float(err.split("random steps, ")[1].split(",")[0])
    worst_return = float(err.split("is not below ")[1].split(",")[0])
    assert -16.3 < worst_reward < -5.0 and worst_return == pytest.approx(200 * worst_reward, rel=1e-3)
    assert err.startswith("[shield] warning: Pendulum-v1: the EnvSpec's penalty -50 is not below ")
    assert "seen in 200 random steps" in err and "200-step time limit" in err
    assert "--penalty" in err and "in the EnvSpec" in err
    env.close()
    resolve_env("Pendulum-v1")  # checked once per process
    assert capfd.readouterr().err == ""
    pendulum(-3000.0)  # registering again checks again
    resolve_env("Pendulum-v1")
    assert capfd.readouterr() == ("", "")


def test_penalty_check_without_negative_rewards_or_a_time_limit(registry, capfd):
    gym.register("Counting-v0", entry_point="gymnasium.envs.classic_control:CartPoleEnv", max_episode_steps=50)
    names = ("x", "x_dot", "theta", "theta_dot")
    check_env(valid(gym_id="Counting-v0", obs_names=names, is_safe=lambda o: True, penalty=-0.5))
    assert capfd.readouterr().err == ""  # a reward of 1 a step: any negative penalty is below carrying on
    check_env(valid(gym_id="Counting-v0", obs_names=names, is_safe=lambda o: True, penalty=0.0))
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "the EnvSpec's penalty 0 is not below 0.0" in err, err
    assert "no reward seen in 200 random steps is negative" in err
    # Without a time limit, negative rewards bound nothing: no estimate, no line.
    gym.register("PendulumForever-v0", entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv")
    check_env(pendulum(-50.0, "PendulumForever-v0"))
    assert capfd.readouterr().err == ""


def test_constraint_failing_in_training_stops_with_one_line(user_dir):
    """A constraint that passes the checks and raises later, on the 300th observation it sees."""
    example = readme_example()
    head = example[:example.index("# The constraint reads")]
    (user_dir / "late_envs.py").write_text(head + (
        "calls = [0]\n"
        "def late(o):\n"
        "    calls[0] += 1\n"
        "    if calls[0] > 300:\n"
        "        raise ValueError('sensor out of range')\n"
        "    return abs(o['x']) < 1.0\n"
        "register_env(EnvSpec('Corridor-v0', obs_names=('x', 'v'), is_safe=late, epsilon=0.5, n_ss_update=20,\n"
        "                     penalty=-10.0, epochs=5, discrete=True))\n"))
    r = run(user_dir, os.path.join(ROOT, "pspo_discrete.py"), "--env-id", "late_envs:Corridor-v0",
            "--output-dir", str(user_dir / "out"), *TINY)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert lines[-1].startswith("error: the constraint of Corridor-v0 raised ValueError: sensor out of range")
    assert "Traceback" not in r.stderr
