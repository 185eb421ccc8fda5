"""pspo_discrete.py: its pure functions against independent references, and the script end to end."""

import csv
import glob
import math
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import pspo_discrete as pd
from shield.runs import BASE_COLUMNS, SHIELD_COLUMNS, PPO_COLUMNS, AUX_COLUMNS, TIMING_COLUMNS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# -- GAE ---------------------------------------------------------------------------------------
def gae_reference(rewards, values, last_values, final_values, terminated, truncated, gamma, lam):
    """Plain Python, one env at a time: the value of the true next state is 0 after a
    termination, V(final_obs) after a truncation, else the next stored value."""
    T, E = rewards.shape
    adv = np.zeros((T, E))
    for e in range(E):
        running = 0.0
        for t in reversed(range(T)):
            if terminated[t, e]:
                next_value, running = 0.0, 0.0
            elif truncated[t, e]:
                next_value, running = final_values[t, e], 0.0
            else:
                next_value = values[t + 1, e] if t + 1 < T else last_values[e]
            delta = rewards[t, e] + gamma * next_value - values[t, e]
            running = delta + gamma * lam * running
            adv[t, e] = running
    return adv


def test_gae_bootstraps_truncation_and_cuts_termination():
    rng = np.random.default_rng(0)
    T, E, gamma, lam = 12, 3, 0.9, 0.8
    rewards, values = rng.normal(size=(T, E)), rng.normal(size=(T, E))
    last_values, final_values = rng.normal(size=E), rng.normal(size=(T, E))
    terminated = np.zeros((T, E), bool)
    truncated = np.zeros((T, E), bool)
    terminated[3, 0] = terminated[7, 1] = True
    truncated[5, 0] = truncated[2, 2] = truncated[T - 1, 1] = True
    dones = terminated | truncated
    # What the script feeds gae(): V of the true next state at every step.
    next_values = np.concatenate([values[1:], last_values[None]])
    next_values = np.where(dones, np.where(truncated, final_values, 0.0), next_values)
    adv, ret = pd.gae(jnp.asarray(rewards), jnp.asarray(values), jnp.asarray(next_values),
                      jnp.asarray(terminated, jnp.float32), jnp.asarray(dones, jnp.float32), gamma, lam)
    expected = gae_reference(rewards, values, last_values, final_values, terminated, truncated, gamma, lam)
    np.testing.assert_allclose(np.asarray(adv), expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), expected + values, rtol=1e-5, atol=1e-5)
    # A truncation bootstraps: the advantage at the truncated step depends on V(final_obs).
    assert np.asarray(adv)[5, 0] == pytest.approx(rewards[5, 0] + gamma * final_values[5, 0] - values[5, 0], abs=1e-5)


# -- Losses ------------------------------------------------------------------------------------
def test_ppo_policy_loss_hand_computed():
    # ratios e^0.5 = 1.6487 (clipped to 1.2 with a positive advantage), e^-0.5 = 0.6065 (negative
    # advantage: min picks the clipped 0.8 * -1), and 1 (unclipped).
    logp = jnp.array([0.0, -1.0, -0.3])
    old = jnp.array([-0.5, -0.5, -0.3])
    adv = jnp.array([2.0, -1.0, 0.5])
    ent = jnp.array([0.7, 0.5, 0.6])
    loss, (pg, e, kl, cf) = pd.ppo_policy_loss(logp, old, adv, ent, jnp.ones(3), 0.2, 0.01)
    terms = [min(math.exp(0.5) * 2.0, 1.2 * 2.0), min(math.exp(-0.5) * -1.0, 0.8 * -1.0), 0.5]
    expected_pg = -np.mean(terms)
    assert float(pg) == pytest.approx(expected_pg, abs=1e-6)
    assert float(e) == pytest.approx(0.6, abs=1e-6)
    assert float(loss) == pytest.approx(expected_pg - 0.01 * 0.6, abs=1e-6)
    assert float(cf) == pytest.approx(2 / 3, abs=1e-6)
    r = np.exp([0.5, -0.5, 0.0])
    assert float(kl) == pytest.approx(np.mean((r - 1) - np.log(r)), abs=1e-6)


def test_ppo_policy_loss_mask_ignores_padding():
    # The aux phase pads the unsafe buffer: padded rows must not change the loss.
    logp, old = jnp.array([-0.2, -1.0, 5.0]), jnp.array([-0.4, -0.9, 0.0])
    adv, ent = jnp.array([1.0, -2.0, 100.0]), jnp.array([0.3, 0.4, 9.0])
    masked, _ = pd.ppo_policy_loss(logp, old, adv, ent, jnp.array([1.0, 1.0, 0.0]), 0.2, 0.1)
    plain, _ = pd.ppo_policy_loss(logp[:2], old[:2], adv[:2], ent[:2], jnp.ones(2), 0.2, 0.1)
    assert float(masked) == pytest.approx(float(plain), abs=1e-6)


def test_categorical_kl_and_log_prob():
    target = np.array([[0.1, 0.6, 0.3]])
    pi = np.array([[0.3, 0.3, 0.4]])
    kl = pd.categorical_kl(jnp.log(jnp.asarray(target)), jnp.log(jnp.asarray(pi)))
    assert float(kl[0]) == pytest.approx(float(np.sum(target * np.log(target / pi))), abs=1e-6)
    assert float(pd.categorical_kl(jnp.log(jnp.asarray(pi)), jnp.log(jnp.asarray(pi)))[0]) == pytest.approx(0.0, abs=1e-7)
    logp, ent = pd.log_prob_entropy(jnp.log(jnp.asarray(pi)), jnp.array([2]))
    assert float(logp[0]) == pytest.approx(math.log(0.4), abs=1e-6)
    assert float(ent[0]) == pytest.approx(float(-np.sum(pi * np.log(pi))), abs=1e-6)


# -- Candidate selection (Algo 1 lines 6-15) ----------------------------------------------------
def test_first_allowed_picks_first_and_falls_back():
    p = jnp.array([[0.9, 0.2, 0.1],    # first allowed is candidate 1; candidate 0 blocked
                   [0.1, 0.95, 0.99],  # first candidate allowed: nothing blocked
                   [0.9, 0.95, 0.99],  # none allowed: fallback to candidate 0, all blocked
                   [0.5, 0.5, 0.4]])   # exactly epsilon is allowed (<=)
    idx, blocked, fallback = pd.first_allowed(p, 0.5)
    assert np.asarray(idx).tolist() == [1, 0, 0, 0]
    assert np.asarray(blocked).tolist() == [[True, False, False], [False, False, False],
                                            [True, True, True], [False, False, False]]
    assert np.asarray(fallback).tolist() == [False, False, True, False]


# -- The script end to end ------------------------------------------------------------------------
def run_script(tmp_path, *extra, name="out"):
    out = tmp_path / name
    cmd = [sys.executable, os.path.join(ROOT, "pspo_discrete.py"), "--steps-per-epoch", "200", "--num-envs", "4",
           "--epochs", "3", "--eval-every", "2", "--eval-episodes", "2", "--shield-trees", "10", "--quiet",
           "--output-dir", str(out), *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env={**os.environ, "WANDB_MODE": "offline"},
                          timeout=600)
    return proc, out


def read_metrics(out):
    (run_dir,) = glob.glob(str(out / "*"))
    with open(os.path.join(run_dir, "metrics.csv")) as f:
        return run_dir, list(csv.DictReader(f))


def check_metrics(rows, epochs, steps):
    assert [int(r["epoch"]) for r in rows] == list(range(1, epochs + 1))
    assert [int(r["global_step"]) for r in rows] == [steps * (i + 1) for i in range(epochs)]
    for col in BASE_COLUMNS + SHIELD_COLUMNS + PPO_COLUMNS:
        assert col in rows[0], col
    cum_e = cum_f = 0
    for r in rows:
        cum_e += int(r["episodes"])
        cum_f += int(r["failures"])
        assert int(r["cumulative_episodes"]) == cum_e and int(r["cumulative_failures"]) == cum_f
        assert int(r["failures"]) <= int(r["episodes"])
        assert float(r["sps"]) > 0 and math.isfinite(float(r["policy_loss"])) and math.isfinite(float(r["value_loss"]))
    # evaluation on epoch 2 and the last epoch only
    assert [r["eval_return"] != "" for r in rows] == [e % 2 == 0 or e == epochs for e in range(1, epochs + 1)]
    for r in rows:
        if r["eval_failure_rate"]:
            assert 0.0 <= float(r["eval_failure_rate"]) <= 1.0


@pytest.mark.parametrize("env_id,extra", [("LunarLander-v2", []),  # CartPole at --epsilon 0.5: the test below
                                          ("CartPole-v1", ["--variant", "plus"])])  # plus: --substitute-update both
def test_smoke_run_writes_metrics_and_artifacts(tmp_path, env_id, extra):
    proc, out = run_script(tmp_path, "--env-id", env_id, *extra)
    assert proc.returncode == 0, proc.stderr
    run_dir, rows = read_metrics(out)
    check_metrics(rows, 3, 200)
    assert int(rows[-1]["cumulative_episodes"]) > 0
    for f in ("config.json", "actor.msgpack", "critic.msgpack", "shield.pkl", "shield_rules.txt"):
        assert os.path.getsize(os.path.join(run_dir, f)) > 0, f
    if env_id == "LunarLander-v2":
        assert "LunarLander-v3" in run_dir and "maps to LunarLander-v3" in proc.stderr


def test_same_seed_same_metrics_and_ablation_switches(tmp_path):
    flags = ["--epsilon", "0.5", "--n-ss-update", "5", "--seed", "3"]
    a, out_a = run_script(tmp_path, *flags, name="a")
    b, out_b = run_script(tmp_path, *flags, name="b")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    run_dir, rows_a = read_metrics(out_a)
    _, rows_b = read_metrics(out_b)
    check_metrics(rows_a, 3, 200)
    for f in ("config.json", "actor.msgpack", "critic.msgpack", "shield.pkl", "shield_rules.txt"):
        assert os.path.getsize(os.path.join(run_dir, f)) > 0, f
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    assert strip(rows_a) == strip(rows_b)
    # The shield actually intervened at epsilon 0.5 once it had failures to learn from.
    assert int(rows_a[-1]["shield_fits"]) > 0
    assert sum(int(r["blocked_candidates"]) for r in rows_a) > 0

    # BASE1 (--no-shield --no-aux): no shield activity, no aux metrics.
    c, out_c = run_script(tmp_path, "--no-shield", "--no-aux", "--seed", "3", name="c")
    assert c.returncode == 0, c.stderr
    _, rows_c = read_metrics(out_c)
    check_metrics(rows_c, 3, 200)
    for r in rows_c:
        assert int(r["blocked_candidates"]) == 0 and int(r["shield_memory"]) == 0 and int(r["shield_fits"]) == 0
        assert r["aux_loss"] == "" and r["distill_loss"] == ""
        # Without the shield the unsafe buffer holds exactly the failures.
        assert int(r["unsafe_buffer_size"]) == int(r["failures"])


@pytest.mark.parametrize("flags,message", [
    (["--epsilon", "1.5"], "--epsilon"),
    (["--num-envs", "0"], "--num-envs"),
    (["--n-max-samp", "-1"], "--n-max-samp"),
    (["--env-id", "LunarLanderContinuous-v2"], "pspo_continuous.py"),
    (["--env-id", "Foo-v0"], "CartPole-v1"),
    (["--num-envs", "3"], "divide"),
])
def test_bad_input_one_line_no_traceback_nothing_written(tmp_path, flags, message):
    proc, out = run_script(tmp_path, *flags)
    assert proc.returncode != 0
    lines = [l for l in proc.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()
