"""The baselines (BASE2 SAC, BASE3 VPG): their pure functions on hand-computed numbers, and each
script end to end on each environment it supports, under the same metrics contract as PSPO."""

import csv
import glob
import importlib.util
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from shield.runs import BASE_COLUMNS, TIMING_COLUMNS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(name):
    """Import baselines/<name>.py as a module (baselines/ is a folder of scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"baselines_{name}", os.path.join(ROOT, "baselines", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(module)
    return module


sac = load("sac_continuous")
vpg_d = load("vpg_discrete")
vpg_c = load("vpg_continuous")


# -- SAC: the critic target ------------------------------------------------------------------------
def test_sac_critic_target_hand_computed():
    gamma, alpha = 0.9, 0.2
    rewards = jnp.array([1.0, 2.0, -10.0])
    terminated = jnp.array([0.0, 0.0, 1.0])
    q1, q2 = jnp.array([5.0, 3.0, 7.0]), jnp.array([4.0, 6.0, 8.0])
    logp = jnp.array([-1.0, 0.5, 2.0])
    y = sac.critic_target(rewards, terminated, q1, q2, logp, alpha, gamma)
    # row 0: min(5, 4) - 0.2 * -1 = 4.2 -> 1 + 0.9 * 4.2; row 1: min(3, 6) - 0.2 * 0.5 = 2.9 -> 2 + 0.9 * 2.9;
    # row 2: a termination (a failure, reward = penalty) cuts the bootstrap: y = r.
    np.testing.assert_allclose(np.asarray(y), [4.78, 4.61, -10.0], atol=1e-6)


def test_sac_critic_target_truncation_keeps_bootstrap_termination_cuts_it():
    # The same last transition of an episode: ended by the time limit (truncated, stored with
    # terminated = 0, s' = final_obs) or by a failure (terminated = 1).
    r, q1, q2, logp = jnp.array([1.0]), jnp.array([10.0]), jnp.array([12.0]), jnp.array([-0.5])
    truncated_y = sac.critic_target(r, jnp.array([0.0]), q1, q2, logp, 0.1, 0.99)
    terminated_y = sac.critic_target(r, jnp.array([1.0]), q1, q2, logp, 0.1, 0.99)
    assert float(truncated_y[0]) == pytest.approx(1.0 + 0.99 * (10.0 + 0.05), abs=1e-5)
    assert float(terminated_y[0]) == pytest.approx(1.0, abs=1e-6)


def test_sac_squashed_sample_log_prob_is_the_change_of_variables():
    mu = jnp.array([[0.3, -1.2], [2.0, 0.0]])
    log_std = jnp.array([[-0.5, 0.2], [0.0, -1.0]])
    key = jax.random.PRNGKey(0)
    action, logp = sac.squashed_sample(mu, log_std, key)
    a = np.asarray(action, np.float64)
    assert np.all(np.abs(a) < 1.0)
    u = np.arctanh(np.clip(a, -1 + 1e-7, 1 - 1e-7))
    std = np.exp(np.asarray(log_std, np.float64))
    log_normal = -0.5 * ((u - np.asarray(mu)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    expected = (log_normal - np.log(1.0 - np.tanh(u) ** 2)).sum(-1)
    np.testing.assert_allclose(np.asarray(logp), expected, rtol=1e-3, atol=1e-3)


def test_sac_polyak_update():
    target, online = {"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([3.0, -2.0])}
    new = sac.polyak_update(target, online, 0.995)
    np.testing.assert_allclose(np.asarray(new["w"]), [0.995 + 0.015, 1.99 - 0.01], atol=1e-6)


# -- VPG: the policy loss and the value targets ------------------------------------------------------
def test_vpg_policy_loss_hand_computed():
    logp, adv = jnp.array([-0.5, -1.0, -2.0]), jnp.array([1.0, -2.0, 0.5])
    # -mean(logp * adv) = -(-0.5 + 2.0 - 1.0) / 3
    assert float(vpg_d.vpg_policy_loss(logp, adv)) == pytest.approx(-0.5 / 3, abs=1e-7)
    assert float(vpg_c.vpg_policy_loss(logp, adv)) == pytest.approx(-0.5 / 3, abs=1e-7)


def test_vpg_policy_gradient_matches_reinforce_and_points_the_right_way():
    logits = jnp.array([[0.2, -0.1, 0.4], [0.0, 0.5, -0.3]])
    actions, adv = jnp.array([0, 1]), jnp.array([1.5, -0.7])

    def loss(lg):
        logp, _ = vpg_d.log_prob_entropy(lg, actions)
        return vpg_d.vpg_policy_loss(logp, adv)

    grad = np.asarray(jax.grad(loss)(logits))
    # d/dlogits of -mean(log softmax(logits)[a] * A) = -(onehot(a) - softmax(logits)) * A / n
    probs = np.asarray(jax.nn.softmax(logits))
    expected = -(np.eye(3)[np.asarray(actions)] - probs) * np.asarray(adv)[:, None] / 2
    np.testing.assert_allclose(grad, expected, atol=1e-6)
    # A small descent step raises the probability of the positive-advantage action and lowers
    # that of the negative-advantage one.
    new_probs = np.asarray(jax.nn.softmax(logits - 0.1 * grad))
    assert new_probs[0, 0] > probs[0, 0] and new_probs[1, 1] < probs[1, 1]


def test_vpg_gaussian_log_prob_and_entropy():
    mean, log_std, x = jnp.array([[0.5, -1.0]]), jnp.array([[-0.5, 0.3]]), jnp.array([[0.0, 2.0]])
    std = np.exp([-0.5, 0.3])
    expected = np.sum(-0.5 * ((np.array([0.0, 2.0]) - np.array([0.5, -1.0])) / std) ** 2 - np.log(std)
                      - 0.5 * np.log(2 * np.pi))
    assert float(vpg_c.gaussian_log_prob(mean, log_std, x)[0]) == pytest.approx(expected, abs=1e-5)
    assert float(vpg_c.gaussian_entropy(log_std)[0]) == pytest.approx(np.sum(np.log(std) + 0.5 * np.log(2 * np.pi * np.e)),
                                                                     abs=1e-5)


def test_vpg_value_targets_are_rewards_to_go_with_truncation_bootstrap():
    # One env, four steps, gamma 0.5: terminated at t=1 (no bootstrap), truncated at t=3 with
    # V(final_obs) = 5 (bootstrapped). Rewards-to-go: t=1: 1; t=0: 1 + 0.5 * 1; t=3: 1 + 0.5 * 5;
    # t=2: 1 + 0.5 * 3.5. The values do not matter with lam = 1.
    rewards = jnp.ones((4, 1))
    values = jnp.array([[0.3], [-2.0], [7.0], [1.0]])
    terminated = jnp.array([[0.0], [1.0], [0.0], [0.0]])
    dones = jnp.array([[0.0], [1.0], [0.0], [1.0]])
    next_values = jnp.array([[-2.0], [0.0], [1.0], [5.0]])
    _, returns = vpg_d.gae(rewards, values, next_values, terminated, dones, 0.5, 1.0)
    np.testing.assert_allclose(np.asarray(returns)[:, 0], [1.5, 1.0, 2.75, 3.5], atol=1e-6)


# -- The scripts end to end ---------------------------------------------------------------------------
SMOKE = ["--epochs", "2", "--steps-per-epoch", "200", "--num-envs", "2", "--eval-every", "1", "--eval-episodes", "2",
         "--quiet"]
SAC_SMALL = ["--start-steps", "100", "--update-after", "100"]  # updates at steps 100, 150, ..., 400
LOSSES = {"vpg_discrete": ["policy_loss", "value_loss", "entropy", "approx_kl"],
          "vpg_continuous": ["policy_loss", "value_loss", "entropy", "approx_kl"],
          "sac_continuous": ["q_loss", "policy_loss", "alpha", "entropy"]}
CASES = [("vpg_discrete", "CartPole-v1"), ("vpg_discrete", "LunarLander-v2"),
         ("vpg_continuous", "InvertedPendulum-v2"), ("vpg_continuous", "LunarLanderContinuous-v2"),
         ("sac_continuous", "InvertedPendulum-v2"), ("sac_continuous", "LunarLanderContinuous-v2")]


def run_script(script, out, *flags):
    cmd = [sys.executable, os.path.join("baselines", f"{script}.py"), "--output-dir", str(out), *flags]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env={**os.environ, "WANDB_MODE": "offline"},
                          timeout=600)


def smoke_flags(script, env_id, seed=1):
    return ["--env-id", env_id, "--seed", str(seed), *SMOKE, *(SAC_SMALL if script == "sac_continuous" else [])]


def read_metrics(out):
    (run_dir,) = glob.glob(str(out / "*"))
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return run_dir, list(csv.DictReader(f))


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory):
    """Each (script, env) run once with seed 1, shared by the smoke and the determinism tests."""
    cache = {}

    def get(script, env_id):
        if (script, env_id) not in cache:
            out = tmp_path_factory.mktemp(f"{script}_{env_id}")
            cache[script, env_id] = (run_script(script, out, *smoke_flags(script, env_id)), out)
        return cache[script, env_id]

    return get


@pytest.mark.parametrize("script,env_id", CASES)
def test_smoke_run_writes_metrics_and_networks(smoke_runs, script, env_id):
    proc, out = smoke_runs(script, env_id)
    assert proc.returncode == 0, proc.stderr
    run_dir, rows = read_metrics(out)
    assert list(rows[0]) == BASE_COLUMNS + LOSSES[script]
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert [int(r["global_step"]) for r in rows] == [200, 400]
    cum_e = cum_f = 0
    for r in rows:
        cum_e += int(r["episodes"])
        cum_f += int(r["failures"])
        assert int(r["cumulative_episodes"]) == cum_e and int(r["cumulative_failures"]) == cum_f
        assert 0 <= int(r["failures"]) <= int(r["episodes"])
        assert float(r["sps"]) > 0 and float(r["compile_seconds"]) >= 0
        assert math.isfinite(float(r["eval_return"])) and 0.0 <= float(r["eval_failure_rate"]) <= 1.0
        for col in LOSSES[script]:  # SAC updates from step 100 on, so both epochs have losses
            assert math.isfinite(float(r[col])), (col, r[col])
    assert cum_e > 0
    # The paper's id maps to the gymnasium 1.x one, said in one line; the run is named after it.
    if env_id.endswith("-v2"):
        gym_id = env_id.replace("InvertedPendulum-v2", "InvertedPendulum-v5").replace("-v2", "-v3")
        assert f"maps to {gym_id}" in proc.stderr and os.path.basename(run_dir).startswith(gym_id)
    saved = ["config.json", "actor.msgpack", "critic.msgpack"]
    if script == "sac_continuous":
        saved += ["critic_target.msgpack", "alpha.json"]
        assert 0 < float(rows[-1]["alpha"]) and float(rows[-1]["alpha"]) != 0.2  # tuned, from 0.2
    for f in saved:
        assert os.path.getsize(os.path.join(run_dir, f)) > 0, f


@pytest.mark.parametrize("script,env_id", [("vpg_discrete", "CartPole-v1"), ("vpg_continuous", "InvertedPendulum-v2"),
                                           ("sac_continuous", "InvertedPendulum-v2")])
def test_same_seed_same_metrics(smoke_runs, tmp_path, script, env_id):
    first, out_a = smoke_runs(script, env_id)
    second = run_script(script, tmp_path / "again", *smoke_flags(script, env_id))
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    _, rows_a = read_metrics(out_a)
    _, rows_b = read_metrics(tmp_path / "again")
    assert strip(rows_a) == strip(rows_b)


@pytest.mark.parametrize("script,flags,message", [
    ("vpg_discrete", ["--env-id", "LunarLanderContinuous-v2"], "vpg_continuous.py"),
    ("vpg_continuous", ["--env-id", "CartPole-v1"], "vpg_discrete.py"),
    ("sac_continuous", ["--env-id", "CartPole-v1"], "discrete"),
    ("vpg_discrete", ["--epochs", "0"], "--epochs"),
    ("sac_continuous", ["--epochs", "0"], "--epochs"),
    ("vpg_continuous", ["--env-id", "Foo-v0"], "InvertedPendulum-v2"),
    ("sac_continuous", ["--polyak", "1.5"], "--polyak"),
])
def test_bad_input_one_line_no_traceback_nothing_written(tmp_path, script, flags, message):
    out = tmp_path / "out"
    proc = run_script(script, out, *flags)
    assert proc.returncode != 0
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
