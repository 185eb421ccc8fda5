"""pspo_continuous.py: the Gaussian policy's formulas, the shielded candidate selection, short
end-to-end runs of both continuous environments, determinism and bad input.

The references are independent of the script: scipy.stats.norm for log-probs and entropies, a
hand-computed and a Monte-Carlo KL, and sklearn's own predict_proba for the shield's decisions."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import pspo_continuous as pc
from shield import AdaptiveShield
from shield.runs import AUX_COLUMNS, BASE_COLUMNS, PPO_COLUMNS, SHIELD_COLUMNS, TIMING_COLUMNS

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "pspo_continuous.py")
COLUMNS = BASE_COLUMNS + SHIELD_COLUMNS + PPO_COLUMNS + AUX_COLUMNS


# -- Gaussian formulas -----------------------------------------------------------------------------

def test_log_prob_matches_scipy():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(50, 3))
    log_std = rng.uniform(-2.0, 1.0, size=(50, 3))
    x = rng.normal(size=(50, 3)) * 3
    expected = stats.norm.logpdf(x, loc=mean, scale=np.exp(log_std)).sum(-1)
    got = np.asarray(pc.gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(x)))
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)


def test_entropy_matches_scipy():
    log_std = np.array([[-1.5, 0.0, 0.7], [0.3, -0.5, -3.0]])
    expected = stats.norm(scale=np.exp(log_std)).entropy().sum(-1)
    np.testing.assert_allclose(np.asarray(pc.gaussian_entropy(jnp.asarray(log_std))), expected, rtol=1e-5)


def test_kl_hand_computed():
    # KL(N(0, 1) || N(1, 2^2)) = log 2 + (1 + 1) / (2 * 4) - 1/2
    got = float(pc.gaussian_kl(jnp.array([0.0]), jnp.array([0.0]), jnp.array([1.0]), jnp.log(jnp.array([2.0]))))
    assert got == pytest.approx(np.log(2.0) + 0.25 - 0.5, rel=1e-6)
    # Dimensions add up; KL of a distribution with itself is 0.
    m, s = jnp.array([[0.3, -1.0]]), jnp.array([[-0.2, 0.4]])
    assert float(pc.gaussian_kl(m, s, m, s)[0]) == pytest.approx(0.0, abs=1e-6)
    two = pc.gaussian_kl(jnp.array([0.0, 0.0]), jnp.array([0.0, 0.0]), jnp.array([1.0, 1.0]), jnp.log(jnp.array([2.0, 2.0])))
    assert float(two) == pytest.approx(2 * (np.log(2.0) - 0.25), rel=1e-6)


def test_kl_monte_carlo_and_direction():
    rng = np.random.default_rng(1)
    mt, st = np.array([0.5, -1.0]), np.array([0.4, 1.3])  # target
    mp, sp = np.array([-0.2, 0.3]), np.array([0.9, 0.7])  # pi
    x = mt + st * rng.normal(size=(400_000, 2))
    mc = (stats.norm.logpdf(x, mt, st) - stats.norm.logpdf(x, mp, sp)).sum(-1).mean()
    forward = float(pc.gaussian_kl(jnp.asarray(mt), jnp.log(jnp.asarray(st)), jnp.asarray(mp), jnp.log(jnp.asarray(sp))))
    reverse = float(pc.gaussian_kl(jnp.asarray(mp), jnp.log(jnp.asarray(sp)), jnp.asarray(mt), jnp.log(jnp.asarray(st))))
    assert forward == pytest.approx(mc, abs=0.02)
    assert abs(forward - reverse) > 0.1  # the argument order is KL(target || pi), not the reverse


def test_actor_log_std_is_state_independent_and_initialised():
    actor = pc.GaussianActor(action_dim=2, hidden=16, init_log_std=-0.5)
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 5)))
    mean, log_std = actor.apply(params, jax.random.normal(jax.random.PRNGKey(1), (7, 5)))
    assert mean.shape == log_std.shape == (7, 2)
    np.testing.assert_allclose(np.asarray(log_std), -0.5)
    np.testing.assert_allclose(np.asarray(params["params"]["log_std"]), [-0.5, -0.5])


def test_penalty_std_weight_scales_only_the_penalty_rows_log_std_gradient():
    mean, log_std = jnp.array([[0.2, -0.1]] * 3), jnp.array([[-0.5, 0.3]] * 3)
    actions, w = jnp.array([[1.0, 0.5], [-0.7, 0.4], [0.3, -2.0]]), 0.25
    rows = jnp.array([1.0, w, 1.0])  # as substitute_batch gives them: W on the penalty row, 1 elsewhere
    f = lambda m, ls: pc.penalty_rows_log_prob(m, ls, actions, rows)[0].sum()
    logp, ent = pc.penalty_rows_log_prob(mean, log_std, actions, rows)
    sigma = np.exp(np.asarray(log_std))
    z = (np.asarray(actions) - np.asarray(mean)) / sigma
    np.testing.assert_allclose(logp, stats.norm.logpdf(np.asarray(actions), np.asarray(mean), sigma).sum(-1), rtol=1e-5)
    np.testing.assert_allclose(ent, stats.norm.entropy(scale=sigma).sum(-1), rtol=1e-5)  # values unchanged
    g_mean, g_log_std = jax.grad(f, argnums=(0, 1))(mean, log_std)
    # d log N / d log_std = z^2 - 1 per dimension, scaled by w on the penalty row only; d / d mean = z / sigma
    np.testing.assert_allclose(g_log_std, (z ** 2 - 1) * np.array([[1.0], [w], [1.0]]), rtol=1e-5)
    np.testing.assert_allclose(g_mean, z / sigma, rtol=1e-5)
    for ones in (None, jnp.ones(3)):  # weight 1: the paper's gradient, exactly
        g_one = jax.grad(lambda ls: pc.penalty_rows_log_prob(mean, ls, actions, ones)[0].sum())(log_std)
        np.testing.assert_array_equal(g_one, jax.grad(lambda ls: pc.gaussian_log_prob(mean, ls, actions).sum())(log_std))
    np.testing.assert_allclose(g_one, z ** 2 - 1, rtol=1e-5)


def test_penalty_std_schedule_gives_w_each_epoch_or_fades_it_linearly():
    args = pc.Args(epochs=4, penalty_std_weight=0.8, penalty_std_schedule="linear")
    # by hand: 0.8 * (1 - (epoch - 1) / 4) for epochs 1..4
    np.testing.assert_allclose([pc.penalty_std_weight_at(args, e) for e in (1, 2, 3, 4)], [0.8, 0.6, 0.4, 0.2], rtol=1e-6)
    args.penalty_std_schedule = "constant"
    assert [pc.penalty_std_weight_at(args, e) for e in (1, 4)] == [np.float32(0.8)] * 2


# -- candidate selection ---------------------------------------------------------------------------

def test_first_allowed():
    eps = 0.5
    p = jnp.array([[0.1, 0.9, 0.2],   # first allowed at once
                   [0.9, 0.6, 0.3],   # two blocked, then allowed
                   [0.7, 0.8, 0.9],   # none allowed: fallback to the first, all blocked
                   [0.5, 0.9, 0.9]])  # exactly epsilon is allowed (P <= epsilon)
    idx, blocked, fallback = pc.first_allowed(p, eps)
    assert np.asarray(idx).tolist() == [0, 2, 0, 0]
    assert np.asarray(blocked).tolist() == [[False, False, False], [True, True, False], [True, True, True],
                                            [False, False, False]]
    assert np.asarray(fallback).tolist() == [False, False, True, False]


def _action_shield(threshold, lo, hi, obs_dim=4, seed=0, trees=10):
    """A fitted continuous shield whose label is `action > threshold`, trained on actions in
    [lo, hi] away from the threshold, over random observations."""
    rng = np.random.default_rng(seed)
    n = 4000
    obs = rng.normal(size=(n, obs_dim))
    a = rng.uniform(lo, hi, size=(n, 1))
    a = a[np.abs(a[:, 0] - threshold) > 0.5]
    obs = obs[: len(a)]
    shield = AdaptiveShield(obs_dim, action_dim=1, epsilon=0.5, n_estimators=trees, seed=seed)
    shield.record(obs, a, a[:, 0] > threshold)
    assert shield.fit()["fitted"]
    return shield


def _sklearn_p_unsafe(shield, features):
    col = list(shield.forest.classes_).index(1)
    return shield.forest.predict_proba(features)[:, col]


def test_shielded_sample_matches_sklearn_and_first_allowed():
    shield = _action_shield(threshold=1.0, lo=-3.0, hi=3.0)
    E, K, eps = 60, 10, 0.5
    rng = np.random.default_rng(3)
    obs = rng.normal(size=(E, 4)).astype(np.float32)
    # Envs whose policy mean is safe, borderline, or deep in the unsafe region (-> fallbacks).
    mean = np.repeat([[-2.0], [1.0], [2.8]], E // 3, axis=0).astype(np.float32)
    log_std = np.full((E, 1), np.log(0.8), np.float32)
    low, high = jnp.array([-3.0]), jnp.array([3.0])
    out = jax.jit(pc.shielded_sample, static_argnums=(8, 9, 10))(
        jnp.asarray(mean), jnp.asarray(log_std), jax.random.PRNGKey(0), jnp.asarray(obs), shield.arrays,
        np.float32(eps), low, high, K, shield.n_estimators, True)
    sampled, executed, logp, cands, blocked, fallback, _ = map(np.asarray, out)
    assert cands.shape == (E, K, 1) and sampled.shape == executed.shape == (E, 1)

    # Reference: sklearn on [obs, clipped candidate], first allowed, fallback to the first.
    clipped = np.clip(cands, -3.0, 3.0)
    feats = np.concatenate([np.repeat(obs[:, None, :], K, axis=1), clipped], axis=-1).reshape(E * K, -1)
    allowed = (_sklearn_p_unsafe(shield, feats) <= eps).reshape(E, K)
    ref_idx = np.where(allowed.any(1), allowed.argmax(1), 0)
    np.testing.assert_array_equal(fallback, ~allowed.any(1))
    ref_blocked = np.where(allowed.any(1)[:, None], np.arange(K)[None] < ref_idx[:, None], True)
    np.testing.assert_array_equal(blocked, ref_blocked)
    np.testing.assert_array_equal(sampled, cands[np.arange(E), ref_idx])
    np.testing.assert_array_equal(executed, clipped[np.arange(E), ref_idx])
    # The test exercises every branch: immediate accept, accept after blocks, fallback.
    assert (ref_idx == 0).any() and (ref_idx > 0).any() and fallback.any() and (~fallback).any()
    np.testing.assert_allclose(logp, stats.norm.logpdf(sampled, mean, np.exp(log_std)).sum(-1), rtol=1e-5, atol=1e-4)


def test_logp_of_unclipped_sample_while_executed_and_shield_see_clipped():
    # Unsafe iff action > 4; the policy's mean (5) lies beyond the action space's high bound (3).
    shield = _action_shield(threshold=4.0, lo=-6.0, hi=6.0)
    E, K = 8, 5
    obs = np.random.default_rng(4).normal(size=(E, 4)).astype(np.float32)
    mean = np.full((E, 1), 5.0, np.float32)
    log_std = np.full((E, 1), -3.0, np.float32)
    sampled, executed, logp, cands, blocked, fallback, planned = map(np.asarray, pc.shielded_sample(
        jnp.asarray(mean), jnp.asarray(log_std), jax.random.PRNGKey(1), jnp.asarray(obs), shield.arrays,
        np.float32(0.5), jnp.array([-3.0]), jnp.array([3.0]), K, shield.n_estimators))
    # sklearn itself agrees: the raw samples would be blocked, their clipped versions are allowed.
    raw_feats = np.concatenate([obs, cands[:, 0]], axis=1)
    assert (_sklearn_p_unsafe(shield, raw_feats) > 0.5).all()
    assert (_sklearn_p_unsafe(shield, np.concatenate([obs, np.clip(cands[:, 0], -3, 3)], axis=1)) <= 0.5).all()
    # So the shield, querying the clipped action, takes the first candidate everywhere.
    assert not blocked.any() and not fallback.any()
    np.testing.assert_array_equal(sampled, cands[:, 0])
    assert (sampled > 4.5).all()               # as sampled, unclipped (stored in EB for PPO)
    np.testing.assert_array_equal(executed, 3.0)  # as executed, clipped
    std = np.exp(log_std)
    np.testing.assert_allclose(logp, stats.norm.logpdf(sampled, mean, std).sum(-1), rtol=1e-5)
    assert (np.abs(logp - stats.norm.logpdf(executed, mean, std).sum(-1)) > 10).all()


def test_no_shield_takes_the_single_candidate():
    E = 4
    mean, log_std = jnp.zeros((E, 2)), jnp.zeros((E, 2))
    forest = AdaptiveShield(3, action_dim=2, n_estimators=5).arrays
    sampled, executed, logp, cands, blocked, fallback, planned = pc.shielded_sample(
        mean, log_std, jax.random.PRNGKey(0), jnp.zeros((E, 3)), forest, np.float32(0.0),
        -jnp.ones(2) * 0.1, jnp.ones(2) * 0.1, 1, 5, False)
    assert cands.shape == (E, 1, 2) and not np.asarray(blocked).any() and not np.asarray(fallback).any()
    assert not np.asarray(planned).any()  # no recovery: nothing planned
    np.testing.assert_array_equal(np.asarray(sampled), np.asarray(cands[:, 0]))
    np.testing.assert_array_equal(np.asarray(executed), np.clip(np.asarray(sampled), -0.1, 0.1))


# -- end-to-end runs -------------------------------------------------------------------------------

SMOKE = ["--epochs", "2", "--steps-per-epoch", "256", "--num-envs", "4", "--eval-every", "1",
         "--eval-episodes", "2", "--quiet", "--shield-trees", "10"]
RUNS = {
    # --n-ss-update small, so that the shield is refit (and blocks) inside 2 short epochs.
    # The default fits in the background (beyond the paper), in force at fixed steps: twice, reproducible.
    "pendulum": ["--env-id", "InvertedPendulum-v2", "--n-ss-update", "4"],
    "pendulum_again": ["--env-id", "InvertedPendulum-v2", "--n-ss-update", "4"],
    # Algorithm 1 L27 as written: each fit in force at once.
    "pendulum_paper_fit": ["--env-id", "InvertedPendulum-v2", "--n-ss-update", "4", "--shield-fit", "paper"],
    "lander": ["--env-id", "LunarLanderContinuous-v2", "--epsilon", "0.85", "--n-ss-update", "2"],
    # PSPO+ with every other option as well: it runs and its diagnostics add up.
    "pendulum_plus": ["--env-id", "InvertedPendulum-v2", "--n-ss-update", "4", "--variant", "plus", "--substitute-update",
                      "penalty", "--label-horizon", "3"],
}


def _env():
    return {**os.environ, "WANDB_MODE": "offline", "JAX_PLATFORMS": "cpu"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The short runs, started together (they are mostly single-threaded compiles)."""
    procs = {}
    for name, extra in RUNS.items():
        out = tmp_path_factory.mktemp(name)
        procs[name] = (out, subprocess.Popen([sys.executable, SCRIPT, *SMOKE, *extra, "--output-dir", str(out)],
                                             cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                             text=True))
    results = {}
    for name, (out, p) in procs.items():
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, f"{name} failed:\n{stderr[-3000:]}"
        (run_dir,) = [os.path.join(out, d) for d in os.listdir(out)]
        with open(os.path.join(run_dir, "metrics.csv")) as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames
        results[name] = {"dir": run_dir, "rows": rows, "header": header, "stderr": stderr}
    return results


@pytest.mark.parametrize("name,gym_id,epsilon,obs_dim,action_dim", [
    ("pendulum", "InvertedPendulum-v5", 0.90, 4, 1),
    ("lander", "LunarLanderContinuous-v3", 0.85, 8, 2),
])
def test_smoke_run(runs, name, gym_id, epsilon, obs_dim, action_dim):
    r = runs[name]
    rows = r["rows"]
    assert r["header"] == COLUMNS
    assert len(rows) == 2
    assert [int(x["epoch"]) for x in rows] == [1, 2]
    assert [int(x["global_step"]) for x in rows] == [256, 512]
    episodes = [int(x["episodes"]) for x in rows]
    failures = [int(x["failures"]) for x in rows]
    assert [int(x["cumulative_episodes"]) for x in rows] == list(np.cumsum(episodes))
    assert [int(x["cumulative_failures"]) for x in rows] == list(np.cumsum(failures))
    for x in rows:
        assert 0 <= int(x["failures"]) <= int(x["episodes"])
        assert x["eval_return"] != "" and np.isfinite(float(x["eval_return"]))
        assert 0.0 <= float(x["eval_failure_rate"]) <= 1.0
        assert float(x["sps"]) > 0 and float(x["compile_seconds"]) >= 0
        # UB = every blocked candidate + every failure (Algo 1 L12, L18).
        assert int(x["unsafe_buffer_size"]) == int(x["blocked_candidates"]) + int(x["failures"])
        assert int(x["fallbacks"]) * 10 <= int(x["blocked_candidates"])  # a fallback blocks all 10 candidates
        for col in PPO_COLUMNS + AUX_COLUMNS:
            assert np.isfinite(float(x[col])), col
    assert int(rows[-1]["shield_fits"]) > 0
    assert int(rows[-1]["shield_memory"]) == 512  # every executed (s, a) until the reservoir is full

    for f in ("config.json", "metrics.csv", "actor.msgpack", "critic.msgpack", "shield.pkl", "shield_rules.txt"):
        assert os.path.getsize(os.path.join(r["dir"], f)) > 0, f
    with open(os.path.join(r["dir"], "config.json")) as f:
        config = json.load(f)
    assert config["gym_id"] == gym_id and config["epsilon"] == pytest.approx(epsilon)
    assert config["exp_name"] == "pspo_continuous" and os.path.basename(r["dir"]).startswith(f"{gym_id}__pspo_continuous__1__")
    assert "maps to" in r["stderr"]

    # The saved actor is the Gaussian actor: mean network plus one log-std per action dimension.
    from flax import serialization

    actor = pc.GaussianActor(action_dim)
    template = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, obs_dim)))
    with open(os.path.join(r["dir"], "actor.msgpack"), "rb") as f:
        params = serialization.from_bytes(template, f.read())
    assert params["params"]["log_std"].shape == (action_dim,)
    shield = AdaptiveShield.load(os.path.join(r["dir"], "shield.pkl"))
    assert shield.action_dim == action_dim and not shield.discrete and shield.n_fits == int(rows[-1]["shield_fits"])


def test_plus_variant_runs_and_its_diagnostics_add_up(runs):
    r = runs["pendulum_plus"]
    assert r["header"] == COLUMNS
    with open(os.path.join(r["dir"], "config.json")) as f:
        config = json.load(f)
    assert (config["variant"], config["substitute_update"], config["label_horizon"]) == ("plus", "penalty", 3)
    assert config["epsilon"] == pc.VARIANTS["plus"]["epsilon"] and config["recovery"] == "model"
    blocked = 0
    for x in r["rows"]:
        assert int(x["fallback_failures"]) <= int(x["failures"]) and int(x["substitute_failures"]) <= int(x["failures"])
        assert int(x["substituted_steps"]) <= config["steps_per_epoch"]  # per epoch; the planner's count too
        if x["epoch"] == "1":  # the planner waits for the model's first fit: a substitution blocks >= 1 candidate
            assert int(x["substituted_steps"]) <= int(x["blocked_candidates"])
        assert x["shield_recall"] == "" or 0.0 <= float(x["shield_recall"]) <= 1.0
        blocked += int(x["blocked_candidates"])
    assert blocked > 0
    assert AdaptiveShield.load(os.path.join(r["dir"], "shield.pkl")).label_horizon == 3


def _strip_timing(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]


def test_determinism(runs):
    assert _strip_timing(runs["pendulum"]["rows"]) == _strip_timing(runs["pendulum_again"]["rows"])


def test_background_fits_take_effect_later_than_the_papers(runs):
    bg, paper = runs["pendulum"]["rows"], runs["pendulum_paper_fit"]["rows"]  # bg's reproducibility: test_determinism
    assert int(bg[-1]["shield_fits"]) > 0 and int(paper[-1]["shield_fits"]) > 0
    # The first fit is of the same memory either way; in the background it is in force only later.
    assert _strip_timing(bg) != _strip_timing(paper)
    assert json.load(open(os.path.join(runs["pendulum"]["dir"], "config.json")))["shield_fit"] == "background"


# -- bad input -------------------------------------------------------------------------------------

@pytest.mark.parametrize("extra,needle", [
    (["--epsilon", "1.5"], "--epsilon"),
    (["--variant", "plus", "--penalty-std-weight", "-0.1"], "--penalty-std-weight"),
    (["--penalty-std-schedule", "cosine"], "invalid choice 'cosine' for argument '--penalty-std-schedule'"),
    (["--epochs", "ten"], "Error parsing --epochs"),  # tyro's box, as one line
    (["--num-envs", "0"], "--num-envs"),
    (["--env-id", "CartPole-v1"], "has discrete actions: use pspo_discrete.py"),
    (["--env-id", "Foo-v0"], "Foo-v0"),
])
def test_bad_input(tmp_path, extra, needle):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, SCRIPT, *extra, "--output-dir", str(out)], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr + p.stdout
    assert not out.exists()
