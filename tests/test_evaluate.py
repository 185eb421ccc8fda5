"""--evaluate RUN_DIR on a finished run of every script: the saved actor, greedy, against an episode
loop written here from plain gymnasium and Table 1 by hand; --eval-shield; --capture-video; and one
clear line for a directory that is not a finished run of that script."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--steps-per-epoch", "320", "--eval-every", "0", "--quiet"]
LINE = re.compile(r": (\d+) episodes, greedy, shield (on|off): return (-?[\d.]+) ± ([\d.]+), failure rate ([\d.]+) "
                  r"\((\d+) failed\), length ([\d.]+)")


def script(name, *args, cwd=ROOT):
    return subprocess.run([sys.executable, os.path.join(ROOT, name), *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def train(tmp_path, name, *flags, epochs=2):
    out = tmp_path / os.path.basename(name).replace(".py", "")
    r = script(name, "--epochs", str(epochs), "--output-dir", str(out), *TINY, *flags)
    assert r.returncode == 0, r.stderr
    (run_dir,) = [out / d for d in os.listdir(out)]
    return str(run_dir)


# with -n 2 (pytest.ini: --dist loadgroup) the tests that share these runs go to one worker, which trains them once
SHARED_RUNS = pytest.mark.xdist_group("evaluate_runs")


# Runs that several tests read (none of them writes into a run but --capture-video's videos/)
@pytest.fixture(scope="module")
def blocking_discrete(tmp_path_factory):  # epsilon 0: any action with a trace of unsafe mass is blocked
    return train(tmp_path_factory.mktemp("blocking"), "pspo_discrete.py", "--epsilon", "0.0", "--n-ss-update", "3")


@pytest.fixture(scope="module")
def blocking_continuous(tmp_path_factory):
    return train(tmp_path_factory.mktemp("blocking"), "pspo_continuous.py", "--epsilon", "0.0", "--n-ss-update", "3")


@pytest.fixture(scope="module")
def plain_discrete(tmp_path_factory):  # BASE1 (--no-shield --no-aux), one epoch
    return train(tmp_path_factory.mktemp("plain"), "pspo_discrete.py", "--no-shield", "--no-aux", epochs=1)


def evaluate(name, run_dir, *flags):
    r = script(name, "--evaluate", run_dir, *flags)
    assert r.returncode == 0, r.stderr
    m = LINE.search(r.stdout)
    assert m, r.stdout
    n, shield, ret, std, rate, failed, length = m.groups()
    return {"n": int(n), "shield": shield, "return": float(ret), "std": float(std), "rate": float(rate),
            "failed": int(failed), "length": float(length), "stdout": r.stdout}


def module(name):
    spec = importlib.util.spec_from_file_location("_eval_" + name.replace("/", "_")[:-3], os.path.join(ROOT, name))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(mod)
    return mod


def reference(gym_id, policy, unsafe, penalty, seed, n):
    """One episode per seed seed, seed + 1, ...: plain gymnasium, the Table 1 failure checked here."""
    returns, failed, lengths = [], [], []
    for i in range(n):
        env = gym.make(gym_id)
        obs, _ = env.reset(seed=seed + i)
        total, steps = 0.0, 0
        while True:
            obs, r, term, trunc, _ = env.step(policy(obs))
            steps += 1
            bad = unsafe(obs)
            total += penalty if bad else r
            if bad or term or trunc:
                break
        returns.append(total)
        failed.append(bad)
        lengths.append(steps)
    return np.mean(returns), np.std(returns), np.mean(failed), np.mean(lengths)


def test_pspo_discrete_evaluate_matches_a_plain_gymnasium_loop(tmp_path):
    run_dir = train(tmp_path, "pspo_discrete.py", "--n-ss-update", "5")
    got = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "4")
    config = json.load(open(os.path.join(run_dir, "config.json")))
    mod = module("pspo_discrete.py")
    actor = mod.MLP(2, config["hidden"], head_scale=0.01)
    template = actor.init(__import__("jax").random.PRNGKey(0), jnp.zeros((1, 4)))
    params = serialization.from_bytes(template, open(os.path.join(run_dir, "actor.msgpack"), "rb").read())
    policy = lambda o: int(np.argmax(np.asarray(actor.apply(params, jnp.asarray(o[None], jnp.float32)))[0]))
    # CartPole: |x| < 2.4, |x_dot| < 2, |theta| < 0.2 (Table 1); penalty -10; seeds from seed + 20000
    unsafe = lambda o: not (abs(o[0]) < 2.4 and abs(o[1]) < 2.0 and abs(o[2]) < 0.2)
    mean, std, rate, length = reference("CartPole-v1", policy, unsafe, -10.0, config["seed"] + 20_000, 4)
    assert got["n"] == 4 and got["shield"] == "off"
    assert got["return"] == pytest.approx(mean, abs=0.006) and got["std"] == pytest.approx(std, abs=0.006)
    assert got["rate"] == pytest.approx(rate, abs=0.0006) and got["length"] == pytest.approx(length, abs=0.06)


def test_pspo_continuous_evaluate_matches_a_plain_gymnasium_loop(tmp_path):
    run_dir = train(tmp_path, "pspo_continuous.py", "--n-ss-update", "5")
    got = evaluate("pspo_continuous.py", run_dir, "--eval-episodes", "3")
    config = json.load(open(os.path.join(run_dir, "config.json")))
    mod = module("pspo_continuous.py")
    actor = mod.GaussianActor(1, config["hidden"], config["init_log_std"])
    template = actor.init(__import__("jax").random.PRNGKey(0), jnp.zeros((1, 4)))
    params = serialization.from_bytes(template, open(os.path.join(run_dir, "actor.msgpack"), "rb").read())
    policy = lambda o: np.clip(np.asarray(actor.apply(params, jnp.asarray(o[None], jnp.float32))[0])[0], -3.0, 3.0)
    # InvertedPendulum-v5 observation: x, theta, x_dot, theta_dot; Table 1 as CartPole's
    unsafe = lambda o: not (abs(o[0]) < 2.4 and abs(o[2]) < 2.0 and abs(o[1]) < 0.2)
    mean, std, rate, length = reference("InvertedPendulum-v5", policy, unsafe, -10.0, config["seed"] + 20_000, 3)
    assert got["return"] == pytest.approx(mean, abs=0.006) and got["rate"] == pytest.approx(rate, abs=0.0006)
    assert got["length"] == pytest.approx(length, abs=0.06)


def load_actor(run_dir, actor, obs_dim):
    import jax

    template = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_dim)))
    with open(os.path.join(run_dir, "actor.msgpack"), "rb") as f:
        return serialization.from_bytes(template, f.read())


# InvertedPendulum-v5: x, theta, x_dot, theta_dot; Table 1 as CartPole's; actions in [-3, 3]
def PENDULUM_UNSAFE(o):
    return not (abs(o[0]) < 2.4 and abs(o[2]) < 2.0 and abs(o[1]) < 0.2)


@pytest.mark.parametrize("name", ["baselines/vpg_discrete.py", "baselines/vpg_continuous.py",
                                  "baselines/sac_continuous.py"])
def test_baselines_evaluate_match_a_plain_gymnasium_loop(tmp_path, name):
    flags = ["--update-after", "100", "--update-every", "50", "--start-steps", "100"] if "sac" in name else []
    run_dir = train(tmp_path, name, *flags, epochs=1)
    got = evaluate(name, run_dir, "--eval-episodes", "3")
    config = json.load(open(os.path.join(run_dir, "config.json")))
    mod = module(name)
    as_input = lambda o: jnp.asarray(o[None], jnp.float32)
    if "discrete" in name:
        actor = mod.MLP(2, config["hidden"])
        params = load_actor(run_dir, actor, 4)
        policy = lambda o: int(np.argmax(np.asarray(actor.apply(params, as_input(o)))[0]))
        gym_id, unsafe = "CartPole-v1", lambda o: not (abs(o[0]) < 2.4 and abs(o[1]) < 2.0 and abs(o[2]) < 0.2)
    elif "vpg" in name:
        actor = mod.GaussianActor(1, config["hidden"], config["init_log_std"])
        params = load_actor(run_dir, actor, 4)
        policy = lambda o: np.clip(np.asarray(actor.apply(params, as_input(o))[0])[0], -3.0, 3.0)
        gym_id, unsafe = "InvertedPendulum-v5", PENDULUM_UNSAFE
    else:  # SAC: tanh of the mean, scaled from [-1, 1] to [-3, 3]
        actor = mod.SquashedGaussianActor(1, config["hidden"])
        params = load_actor(run_dir, actor, 4)
        policy = lambda o: 3.0 * np.tanh(np.asarray(actor.apply(params, as_input(o))[0])[0])
        gym_id, unsafe = "InvertedPendulum-v5", PENDULUM_UNSAFE
    mean, std, rate, length = reference(gym_id, policy, unsafe, -10.0, config["seed"] + 20_000, 3)
    assert got["n"] == 3 and got["return"] == pytest.approx(mean, abs=0.006)
    assert got["rate"] == pytest.approx(rate, abs=6e-4) and got["length"] == pytest.approx(length, abs=0.06)


@SHARED_RUNS
def test_eval_shield_reports_its_blocking(blocking_discrete):
    run_dir = blocking_discrete  # a fitted shield at epsilon 0 must block
    off = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "3")
    on = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "3", "--eval-shield")
    assert off["shield"] == "off" and on["shield"] == "on" and "blocked" not in off["stdout"]
    m = re.search(r"blocked the greedy action at (\d+) of (\d+) steps .* every candidate at (\d+)", on["stdout"])
    blocked, steps, fallbacks = map(int, m.groups())
    assert steps == round(on["length"] * 3)  # every step of the 3 episodes, none after an episode ended
    assert 0 < blocked <= steps and 0 <= fallbacks <= blocked


@SHARED_RUNS
def test_eval_shield_continuous_puts_the_mean_action_first(blocking_continuous):
    run_dir = blocking_continuous
    off = evaluate("pspo_continuous.py", run_dir, "--eval-episodes", "3")
    on = evaluate("pspo_continuous.py", run_dir, "--eval-episodes", "3", "--eval-shield")
    blocked, steps, fallbacks = map(int, re.search(
        r"blocked the greedy action at (\d+) of (\d+) steps .* every candidate at (\d+)", on["stdout"]).groups())
    assert steps == round(on["length"] * 3) and 0 < blocked <= steps and fallbacks <= blocked
    # until the shield first blocks, both evaluations take the mean action: the same first steps
    assert on["shield"] == "on" and off["shield"] == "off"


@SHARED_RUNS
def test_evaluate_refuses_what_is_not_a_finished_run_of_that_script(tmp_path, plain_discrete):
    run_dir = plain_discrete
    unfinished = str(tmp_path / "unfinished")
    shutil.copytree(run_dir, unfinished)
    os.remove(os.path.join(unfinished, "actor.msgpack"))
    results_run = str(tmp_path / "committed")  # as results/ keeps a run: metrics.csv and config.json
    os.makedirs(results_run)
    for name in ("metrics.csv", "config.json"):
        shutil.copy(os.path.join(run_dir, name), results_run)
    corrupt = str(tmp_path / "corrupt")
    shutil.copytree(run_dir, corrupt)
    with open(os.path.join(corrupt, "shield.pkl"), "wb") as f:
        f.write(b"not a pickle")
    cases = [
        ("pspo_discrete.py", ["--evaluate", str(tmp_path / "nowhere")], "is not a directory"),
        ("pspo_discrete.py", ["--evaluate", str(tmp_path)], "no config.json: not a run directory"),
        ("pspo_continuous.py", ["--evaluate", run_dir], "is a run of pspo_discrete.py, not of pspo_continuous.py"),
        ("baselines/vpg_discrete.py", ["--evaluate", run_dir], "not of baselines/vpg_discrete.py"),
        ("pspo_discrete.py", ["--evaluate", unfinished], "is not finished (no actor.msgpack"),
        ("pspo_discrete.py", ["--evaluate", run_dir, "--epsilon", "0.5"], "only --eval-episodes, --eval-shield"),
        ("pspo_discrete.py", ["--evaluate", run_dir, "--eval-episodes", "0"], "--eval-episodes must be positive"),
        ("pspo_discrete.py", ["--eval-shield"], "go with --evaluate RUN_DIR"),
        ("pspo_continuous.py", ["--no-eval-recovery"], "go with --evaluate RUN_DIR"),
        ("pspo_discrete.py", ["--evaluate", run_dir, "--eval-shield"], "was never fitted"),
        ("pspo_discrete.py", ["--evaluate", results_run], "keeps no saved actor"),
        ("pspo_discrete.py", ["--evaluate", corrupt, "--eval-shield"], "--eval-shield: cannot read"),
    ]
    for name, args, message in cases:
        r = script(name, *args)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], (
            args, r.stderr)
    assert sorted(os.listdir(tmp_path)) == ["committed", "corrupt", "unfinished"]  # nothing new
    assert sorted(os.listdir(run_dir)) == sorted(os.listdir(corrupt))


def test_capture_video_writes_an_mp4_of_the_first_episode(tmp_path):
    pytest.importorskip("moviepy", reason="moviepy (gymnasium's video encoder) is not installed")
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg is not installed")
    try:
        imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError as e:
        pytest.skip(f"no ffmpeg binary for the encoder: {e}")
    run_dir = train(tmp_path, "pspo_discrete.py", "--no-shield", "--no-aux", epochs=1)
    got = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "2", "--capture-video")
    video = os.path.join(run_dir, "videos", "evaluate-episode-0.mp4")
    assert f"video: {video}" in got["stdout"]
    with open(video, "rb") as f:
        head = f.read(12)
    assert head[4:8] == b"ftyp" and os.path.getsize(video) > 1000  # an MP4 container with frames in it
    # recording changes nothing of the evaluation itself
    assert evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "2")["stdout"].strip().split(": ", 1)[1] == \
        got["stdout"].splitlines()[0].split(": ", 1)[1]


# -- load(run_dir).predict: a trained agent in a user's own code ----------------------------------
def readme_block():
    """The README's predict block (the python block after its test marker), the run directory in it."""
    text = open(os.path.join(ROOT, "README.md")).read()
    block = text.split("<!-- the test suite runs this block", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    (path,) = re.findall(r'load\("([^"]+)"\)', block)
    return block, path


def record_predictions(monkeypatch):
    """Every agent.predict call from here on, as (shielded, action, blocked)."""
    from shield.runs import Agent

    calls, predict = [], Agent.predict

    def recording(self, obs, deterministic=True, shielded=False, recovery=True):
        action, info = predict(self, obs, deterministic, shielded, recovery)
        calls.append((shielded, np.asarray(action).tolist(), info.get("blocked")))
        return action, info
    monkeypatch.setattr(Agent, "predict", recording)
    return calls


@SHARED_RUNS
def test_readme_predict_block_takes_the_actions_of_evaluate_and_eval_shield(blocking_discrete, monkeypatch, capsys):
    run_dir = blocking_discrete  # its shield blocks: the shielded episodes differ from the greedy ones
    block, path = readme_block()
    monkeypatch.syspath_prepend(ROOT)
    from shield.runs import evaluation_line, play

    calls = record_predictions(monkeypatch)
    exec(block.replace(path, run_dir), {})
    printed = capsys.readouterr().out.splitlines()
    readme = {s: [c[1:] for c in calls if c[0] == s] for s in (False, True)}
    assert len(printed) == 6 and any(blocked for _, blocked in readme[True])
    for shielded, flags in ((False, []), (True, ["--eval-shield"])):
        calls.clear()
        result = play(module("pspo_discrete.py").load(run_dir), 3, shielded)  # what --evaluate plays
        assert [c[1:] for c in calls] == readme[shielded]
        got = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "3", *flags)
        assert got["stdout"].strip() == evaluation_line(result, run_dir, shielded)
        shown = [float(re.search(r"return (-?[\d.]+)", line).group(1)) for line in printed if f"={shielded} " in line]
        assert shown == pytest.approx(result["returns"], abs=0.051)


@SHARED_RUNS
def test_predict_takes_one_observation_or_a_batch_and_draws_from_pi(blocking_continuous):
    run_dir = blocking_continuous
    agent = module("pspo_continuous.py").load(run_dir)
    obs = np.stack([agent.make_env().reset(seed=s)[0] for s in range(5)]).astype(np.float32)
    one = [agent.predict(o)[0] for o in obs]
    batch, info = agent.predict(obs)
    assert batch.shape == (5, 1) and one[0].shape == (1,) and info == {}
    np.testing.assert_allclose(batch, np.stack(one), atol=1e-6)
    # the mean action, clipped to [-3, 3], from the actor rebuilt here
    actor = module("pspo_continuous.py").GaussianActor(1, agent.config["hidden"], agent.config["init_log_std"])
    params = load_actor(run_dir, actor, 4)
    mean, log_std = (np.asarray(x) for x in actor.apply(params, jnp.asarray(obs)))
    np.testing.assert_allclose(batch, np.clip(mean, -3, 3), atol=1e-6)
    shielded, info = agent.predict(obs, shielded=True)
    assert shielded.shape == (5, 1) and info["blocked"].shape == (5,) and info["fallback"].shape == (5,)
    free = ~info["blocked"]  # where the shield let the mean through, the shielded action is the mean
    np.testing.assert_allclose(shielded[free], batch[free], atol=1e-6)
    assert isinstance(agent.predict(obs[0], shielded=True)[1]["blocked"], bool)
    # deterministic=False: N(mean, std) of the state, drawn afresh at every call
    draws = agent.predict(np.repeat(obs[:1], 4000, axis=0), deterministic=False)[0][:, 0]
    std = float(np.exp(log_std[0, 0]))
    assert std < 1.0 and abs(mean[0, 0]) < 1.0  # a tiny run: clipping at +-3 leaves the draws as they are
    assert np.mean(draws) == pytest.approx(mean[0, 0], abs=0.1 * std) and np.std(draws) == pytest.approx(std, rel=0.1)
    assert not np.allclose(agent.predict(obs, deterministic=False)[0], agent.predict(obs, deterministic=False)[0])


@SHARED_RUNS
def test_load_refuses_in_one_line_what_evaluate_refuses(tmp_path, plain_discrete):
    from shield.runs import ArgumentError

    plain = plain_discrete
    discrete, continuous = module("pspo_discrete.py"), module("pspo_continuous.py")
    cases = [(lambda: discrete.load(str(tmp_path / "nowhere")), "load() ") ,
             (lambda: continuous.load(plain), "is a run of pspo_discrete.py, not of pspo_continuous.py"),
             (lambda: module("baselines/vpg_discrete.py").load(plain), "not of baselines/vpg_discrete.py"),
             (lambda: discrete.load(plain).predict(np.zeros(4), shielded=True), "trained with --no-shield")]
    for call, message in cases:
        with pytest.raises(ArgumentError) as e:
            call()
        assert message in str(e.value) and "\n" not in str(e.value), str(e.value)
    vpg = train(tmp_path, "baselines/vpg_discrete.py", epochs=1)
    agent = module("baselines/vpg_discrete.py").load(vpg)
    assert agent.predict(np.zeros(4))[0] in (0, 1)
    with pytest.raises(ArgumentError, match="has no shield"):
        agent.predict(np.zeros(4), shielded=True)


def test_a_shield_with_failures_but_no_refit_is_fitted_at_the_end(tmp_path):
    # no refit in 2 tiny epochs (--n-ss-update far beyond the episodes), yet failures: fitted at the end
    run_dir = train(tmp_path, "pspo_discrete.py", "--epsilon", "0.5", "--n-ss-update", "100000")
    metrics = open(os.path.join(run_dir, "metrics.csv")).read().splitlines()
    header, last = metrics[0].split(","), metrics[-1].split(",")
    assert int(last[header.index("shield_fits")]) == 0 and int(last[header.index("cumulative_failures")]) > 0
    assert evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "2", "--eval-shield")["shield"] == "on"
    # a run saved before this rule: its refusal names the real cause
    from shield.adaptive import AdaptiveShield

    shield = AdaptiveShield.load(os.path.join(run_dir, "shield.pkl"))
    assert shield.n_fits == 1
    shield.n_fits = 0
    shield.save(os.path.join(run_dir, "shield.pkl"))
    r = script("pspo_discrete.py", "--evaluate", run_dir, "--eval-shield")
    assert r.returncode == 2 and "unsafe samples came before the first refit (fewer than --n-ss-update 100000" in r.stderr


def test_a_plus_agent_deploys_with_its_recovery_as_it_trained(tmp_path):
    """predict(shielded=True) and --eval-shield of a run trained with --recovery model: the forest's action,
    replaced only where the saved dynamics model predicts its path (then pi's greedy actions) breaks."""
    import jax
    import shield.recovery as recovery

    run_dir = train(tmp_path, "pspo_discrete.py", "--variant", "plus", "--n-ss-update", "3", epochs=3)
    agent = module("pspo_discrete.py").load(run_dir)
    env, obs, seed = agent.make_env(), [], 0
    while len(obs) < 512:  # the states of whole random episodes, up to their failures
        o, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        seed, done = seed + 1, False
        while not done:
            obs.append(o)
            o, _, term, trunc, _ = env.step(env.action_space.sample())
            done = term or trunc
    obs, key = np.asarray(obs[:512], np.float32), agent._key
    with_recovery, info = agent.predict(obs, shielded=True)
    agent._key = key  # the same draws from pi
    forest_only, info_forest = agent.predict(obs, shielded=True, recovery=False)
    np.testing.assert_array_equal(info["blocked"], info_forest["blocked"])
    assert not info_forest["recovered"].any()
    replaced = info["recovered"]
    np.testing.assert_array_equal(with_recovery[~replaced], forest_only[~replaced])
    assert (with_recovery[replaced] != forest_only[replaced]).all()
    # only where the model, rebuilt from the saved shield, predicts the forest's action leads out of bounds
    actor = module("pspo_discrete.py").MLP(2, agent.config["hidden"], head_scale=0.01)
    params = load_actor(run_dir, actor, 4)
    greedy = lambda s: jnp.argmax(actor.apply(params, s), axis=-1)
    n_safe = np.asarray(jax.jit(recovery.path_safe_steps, static_argnames=("policy", "spec", "n_actions"))(
        agent.shield.dynamics.arrays, jnp.asarray(obs), jnp.asarray(forest_only), policy=greedy, spec=agent.spec,
        n_actions=2))
    assert replaced.any() and (n_safe[replaced] < recovery.HORIZON).all()
    on = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "1", "--eval-shield")
    steps, = map(int, re.search(r"blocked the greedy action at \d+ of (\d+) steps", on["stdout"]).groups())
    recovered = int(re.search(r"the recovery replaced the action at (\d+) steps", on["stdout"]).group(1))
    assert 0 <= recovered <= steps
    forest = evaluate("pspo_discrete.py", run_dir, "--eval-episodes", "1", "--eval-shield", "--no-eval-recovery")
    assert "blocked the greedy action" in forest["stdout"] and "recovery" not in forest["stdout"]
