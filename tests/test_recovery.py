"""--recovery model (shield/recovery.py) on hand-made cases: the traced constraint against the
per-observation one, the planner against a hand-built model whose best action is known, the
model's check of pi's path and the rows it may replace, the planner on some rows only (on_rows)
against the planner on all, and the dynamics model's memory and fit."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

import pspo_continuous as pc
import pspo_discrete as pd
import shield.recovery as recovery
from shield import ENV_SPECS, EnvSpec, EnvSpecError
from shield.forest import on_rows, slot_sizes
from shield.recovery import DynamicsModel, traced_constraint

# Jitted as the scripts call them (one compile per spec, not one eager pass per call).
plan = jax.jit(recovery.plan, static_argnames=("spec", "policy", "n_actions"))
recover = jax.jit(recovery.recover, static_argnames=("spec", "policy", "n_actions"))
path_safe_steps = jax.jit(recovery.path_safe_steps, static_argnames=("spec", "policy", "n_actions"))
from shield.runs import ArgumentError, parse


@pytest.mark.parametrize("spec", ENV_SPECS, ids=lambda s: s.gym_id)
def test_traced_constraint_equals_the_per_observation_constraint(spec):
    rng = np.random.default_rng(0)
    obs = rng.normal(0.0, 1.0, (2000, len(spec.obs_names))).astype(np.float32)
    obs[:, :3] *= 0.3  # both sides of every bound
    expected = np.array([spec.safe(o) for o in obs])
    assert 0.1 < expected.mean() < 0.9
    np.testing.assert_array_equal(np.asarray(traced_constraint(spec)(jnp.asarray(obs))), expected)


def test_a_constraint_written_with_and_is_refused_in_one_line():
    spec = EnvSpec("Mine-v0", ("x", "v"), lambda o: abs(o["x"]) < 1 and abs(o["v"]) < 1, epsilon=0.5, n_ss_update=5,
                   penalty=-1.0, epochs=1, discrete=True)
    assert spec.safe([0.0, 0.0])  # fine one observation at a time
    with pytest.raises(EnvSpecError, match="write it with & and |") as e:
        traced_constraint(spec)
    assert "\n" not in str(e.value)


# A hand-built model of one coordinate x: action 0 moves x by +0.05 a step, action 1 by -0.05,
# action 2 holds it (hidden unit i = swish(10 * one_hot_i) ~ 10 for the action taken, ~0 otherwise).
LINE = EnvSpec("Line-v0", ("x",), lambda o: abs(o["x"]) < 0.2, epsilon=0.5, n_ss_update=5, penalty=-1.0, epochs=1,
               discrete=True)


def line_model():
    w1 = np.zeros((4, recovery.HIDDEN), np.float32)
    w1[1:, :3] = 10.0 * np.eye(3)  # inputs: [x, one-hot action]
    w2 = np.zeros((recovery.HIDDEN, 1), np.float32)
    w2[:2, 0] = [0.005, -0.005]
    params = {"params": {"Dense_0": {"kernel": w1, "bias": np.zeros(recovery.HIDDEN, np.float32)},
                         "Dense_1": {"kernel": w2, "bias": np.zeros(1, np.float32)}}}
    assert recovery.LAYERS == 1
    one = lambda n: np.ones(n, np.float32)
    return {"params": params, "x_mean": np.zeros(4, np.float32), "x_std": one(4), "d_mean": np.zeros(1, np.float32),
            "d_std": one(1), "ready": np.asarray(True)}


def hold(s):  # pi holds x everywhere
    return jnp.full(s.shape[:-1], 2)


def push_right(s):  # pi pushes right of x = 0 (into the bound at 0.2) and holds left of it
    return jnp.where(s[..., 0] > 0, 0, 2)


def test_planner_steers_away_from_the_bound_and_keeps_a_candidate_that_stays_safe():
    model = line_model()
    np.testing.assert_allclose(recovery.predict_next(model, jnp.array([[0.0]] * 3), jnp.arange(3), 3)[:, 0],
                               [0.05, -0.05, 0.0], atol=1e-3)
    obs = jnp.array([[0.15], [0.0], [-0.18]])
    candidates = jnp.array([[0] * 10, [2] * 10, [1] * 10])  # pi pushes envs 0 and 2 over their nearest bound
    action, n_safe = plan(model, obs, candidates, jax.random.PRNGKey(0), spec=LINE, policy=push_right, n_actions=3)
    assert action[0] in (1, 2) and action[2] in (0, 2)  # away from the bound, or hold
    assert int(action[1]) == 2  # holding is safe for the whole horizon: pi's candidate wins the tie
    np.testing.assert_array_equal(n_safe, recovery.HORIZON)
    # Nothing can fail: every sequence ties, and the first candidate is kept.
    wide = EnvSpec("Wide-v0", ("x",), lambda o: abs(o["x"]) < 100.0, epsilon=0.5, n_ss_update=5, penalty=-1.0,
                   epochs=1, discrete=True)
    action, _ = plan(model, obs, candidates, jax.random.PRNGKey(1), spec=wide, policy=push_right, n_actions=3)
    np.testing.assert_array_equal(action, candidates[:, 0])


def test_the_check_follows_pi_from_the_executed_action():
    model, x = line_model(), jnp.array([[0.12], [0.12], [-0.1]])
    # 0.12 -> 0.17 (action 0), then pi pushes: 0.22 breaks |x| < 0.2 at the second step; held first, at
    # the third; from -0.1, -0.05 and then pi holds: never
    n = path_safe_steps(model, x, jnp.array([0, 2, 0]), spec=LINE, policy=push_right, n_actions=3)
    np.testing.assert_array_equal(n, [1, 2, recovery.HORIZON])
    np.testing.assert_array_equal(path_safe_steps(model, x, jnp.array([0, 2, 0]), spec=LINE, policy=hold,
                                                  n_actions=3), recovery.HORIZON)


def test_recover_plans_for_every_env_whose_path_breaks_and_only_with_a_fitted_model():
    model = line_model()
    E = 7
    x = jnp.array([0.12] * (E - 2) + [-0.1, 0.12])[:, None]
    candidates = jnp.zeros((E, 10), jnp.int32)  # every candidate pushes right
    executed = jnp.zeros(E, jnp.int32)
    key = jax.random.PRNGKey(0)
    action, planned = recover(model, x, candidates, executed, key, spec=LINE, policy=push_right, n_actions=3)
    # Every path from 0.12 breaks and is replaced by a push left or a hold; the one from -0.1 (-0.05, then
    # pi holds left of 0) does not, and keeps its action.
    rows = [i for i in range(E) if i != E - 2]
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(planned)), rows)
    assert (np.asarray(action)[rows] != 0).all() and int(action[E - 2]) == 0
    # Holding at 0.12 is safe, but pi pushes next: the path breaks. The best plan (hold on) starts with the
    # executed action, so nothing is replaced and nothing counts as planned.
    one = dict(x=x[:1], candidates=jnp.full((1, 10), 2), executed=jnp.full(1, 2))
    kept, none = recover(model, one["x"], one["candidates"], one["executed"], key, spec=LINE, policy=push_right,
                         n_actions=3)
    assert int(kept[0]) == 2 and not bool(none[0])
    assert path_safe_steps(model, one["x"], one["executed"], spec=LINE, policy=push_right, n_actions=3)[0] == 2
    # More candidates than sampled sequences: the first SEQUENCES lead a block sequence, the planner still runs.
    many = jnp.zeros((E, recovery.SEQUENCES + 8), jnp.int32)
    action, planned = recover(model, x, many, executed, key, spec=LINE, policy=push_right, n_actions=3)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(planned)), rows)
    # pi's own path safe everywhere (it holds after the executed push), or a model never fitted: nothing changes
    for arrays, policy in ((model, hold), (dict(model, ready=np.asarray(False)), push_right)):
        same, none = recover(arrays, x, candidates, executed, key, spec=LINE, policy=policy, n_actions=3)
        np.testing.assert_array_equal(same, executed)
        assert not np.asarray(none).any()


def test_recover_checks_only_the_envs_it_is_told_to():
    model, E = line_model(), 7
    x = jnp.array([0.12] * (E - 2) + [-0.1, 0.12])[:, None]  # every path but env E - 2's breaks (test above)
    candidates, executed, key = jnp.zeros((E, 10), jnp.int32), jnp.zeros(E, jnp.int32), jax.random.PRNGKey(0)
    full, planned_all = recover(model, x, candidates, executed, key, spec=LINE, policy=push_right, n_actions=3)
    check = jnp.array([True, False, True, False, False, True, False])  # env E - 2 checked, safe: kept
    action, planned = recover(model, x, candidates, executed, key, spec=LINE, policy=push_right, n_actions=3,
                              check=check)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(planned)), [0, 2])
    np.testing.assert_array_equal(np.asarray(action)[[0, 2]], np.asarray(full)[[0, 2]])  # the same plans
    np.testing.assert_array_equal(np.asarray(action)[[1, 3, 4, 5, 6]], 0)  # unchecked or safe: executed
    same, none = recover(model, x, candidates, executed, key, spec=LINE, policy=push_right, n_actions=3,
                         check=jnp.zeros(E, bool))
    np.testing.assert_array_equal(same, executed)
    assert not np.asarray(none).any()


def test_on_rows_runs_only_the_flagged_rows_in_the_smallest_slot_that_holds_them():
    assert slot_sizes(16) == (2, 4, 8, 16) and slot_sizes(5) == (2, 4, 5) and slot_sizes(2) == (2,) and slot_sizes(1) == (1,)
    E = 16
    x = jnp.arange(E, dtype=jnp.float32)
    # fn answers each row with its own value and the number of rows it was given
    fn = lambda rows: (x[rows] * 10.0, jnp.full(rows.shape, rows.shape[0]))
    run = jax.jit(lambda mask: on_rows(mask, fn, (-x, jnp.zeros(E, jnp.int32))))
    for flagged, slot in (([], 0), ([5], 2), ([0, 15], 2), ([1, 2, 3], 4), ([0, 3, 6, 9, 12], 8), (range(9), 16),
                          (range(16), 16)):
        mask = np.zeros(E, bool)
        mask[list(flagged)] = True
        values, given = run(jnp.asarray(mask))
        np.testing.assert_array_equal(values, np.where(mask, 10.0 * np.arange(E), -np.arange(E)))
        np.testing.assert_array_equal(given, np.where(mask, slot, 0))


@pytest.mark.parametrize("n_actions", [3, None], ids=["discrete", "continuous"])
def test_a_state_planned_with_others_or_alone_gets_the_same_plan(n_actions):
    # The recovery plans only the breaking rows: each row's plan must not depend on which others are planned.
    # A model fitted to a ~0.05-a-step push of (a, b) by the action, |a|, |b| < 0.3, pi pushing one way.
    E, D, K, T = 16, 4, 10, 60
    rng = np.random.default_rng(1)
    model = DynamicsModel(D, 2, n_actions, seed=3)
    actions = rng.integers(0, 3, (T, E)) if n_actions else rng.uniform(-1, 1, (T, E, 2)).astype(np.float32)
    push = (np.eye(3)[actions][..., :2] - np.eye(3)[actions][..., 1:]) if n_actions else actions
    obs = np.zeros((T, E, D), np.float32)
    obs[0] = rng.normal(0.0, 0.2, (E, D))
    for t in range(T - 1):
        obs[t + 1] = obs[t] + 0.05 * np.concatenate([push[t], np.zeros((E, 2))], -1)
    model.update(obs, actions, np.zeros((T, E)))
    spec = EnvSpec("Box-v0", ("a", "b", "c", "d"), lambda o: (abs(o["a"]) < 0.3) & (abs(o["b"]) < 0.3), epsilon=0.5,
                   n_ss_update=5, penalty=-1.0, epochs=1, discrete=bool(n_actions))
    if n_actions:
        policy, bounds = (lambda s: jnp.zeros(s.shape[:-1], jnp.int32)), {}
        candidates = jnp.asarray(rng.integers(0, 3, (E, K)))
    else:
        policy, bounds = (lambda s: jnp.ones(s.shape[:-1] + (2,))), {"low": -jnp.ones(2), "high": jnp.ones(2)}
        candidates = jnp.asarray(rng.normal(0.0, 1.0, (E, K, 2)).astype(np.float32))
    args = (model.arrays, jnp.asarray(obs[0]), candidates, jax.random.PRNGKey(4))
    kwargs = dict(spec=spec, policy=policy, n_actions=n_actions, **bounds)
    action, n_safe = plan(*args, **kwargs)
    assert 0 < (np.asarray(n_safe) < recovery.HORIZON).sum() < E  # some states break, some do not
    for rows in ([3, 11], [0, 5, 9, 15], [7], [12, 4, 4, 15]):
        some, n_some = plan(*args, rows=jnp.asarray(rows), **kwargs)
        np.testing.assert_array_equal(some, action[np.asarray(rows)])
        np.testing.assert_array_equal(n_some, n_safe[np.asarray(rows)])


def test_held_actions_are_the_action_boxs_grid_or_its_axis_ends():
    grid = np.asarray(recovery.held_actions(jnp.array([-1.0, 0.0]), jnp.array([1.0, 2.0])))
    expected = [(a, b) for a in (-1.0, 0.0, 1.0) for b in (0.0, 1.0, 2.0)]
    assert sorted(map(tuple, grid.tolist())) == sorted(expected)
    ends = np.asarray(recovery.held_actions(-jnp.ones(4), jnp.ones(4)))  # 3^4 = 81 > HELD_GRID: the axis ends
    assert ends.shape == (9, 4) and (ends[0] == 0).all()
    assert sorted(map(tuple, ends[1:].tolist())) == sorted(map(tuple, np.concatenate([-np.eye(4), np.eye(4)]).tolist()))


def test_continuous_planner_finds_the_held_centre_where_nothing_else_stays_safe():
    # x' = x + 0.1 a (swish(a) - swish(-a) = a), |x| < 0.05 from x = 0: any push of 0.5 or more in sum breaks
    # it, so pi (push right), its candidates and the random blocks all break; only a = 0 held stays safe.
    w1 = np.zeros((2, recovery.HIDDEN), np.float32)
    w1[1, 0], w1[1, 1] = 1.0, -1.0
    w2 = np.zeros((recovery.HIDDEN, 1), np.float32)
    w2[0, 0], w2[1, 0] = 0.1, -0.1
    model = {"params": {"params": {"Dense_0": {"kernel": w1, "bias": np.zeros(recovery.HIDDEN, np.float32)},
                                   "Dense_1": {"kernel": w2, "bias": np.zeros(1, np.float32)}}},
             "x_mean": np.zeros(2, np.float32), "x_std": np.ones(2, np.float32), "d_mean": np.zeros(1, np.float32),
             "d_std": np.ones(1, np.float32), "ready": np.asarray(True)}
    np.testing.assert_allclose(recovery.predict_next(model, jnp.zeros((3, 1)), jnp.array([[-1.0], [0.0], [0.5]]))[:, 0],
                               [-0.1, 0.0, 0.05], atol=1e-6)
    narrow = EnvSpec("LineC-v0", ("x",), lambda o: abs(o["x"]) < 0.05, epsilon=0.5, n_ss_update=5, penalty=-1.0,
                     epochs=1, discrete=False)
    push = lambda s: jnp.ones(s.shape[:-1] + (1,))
    action, n_safe = plan(model, jnp.zeros((1, 1)), jnp.ones((1, 10, 1)), jax.random.PRNGKey(0), spec=narrow,
                          policy=push, low=jnp.array([-1.0]), high=jnp.array([1.0]))
    assert int(n_safe[0]) == recovery.HORIZON and float(action[0, 0]) == 0.0


def test_dynamics_model_keeps_the_latest_transitions_within_episodes_and_learns_them():
    # x' = x + 0.1 a (a continuous), episodes of 5 steps restarting at x = 3: a jump the model must never see.
    T, E = 40, 4
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (T, E, 1)).astype(np.float32)
    obs = np.zeros((T, E, 1), np.float32)
    dones = np.zeros((T, E), np.float32)
    for t in range(T):
        if t % 5 == 0:
            obs[t] = 3.0
        else:
            obs[t] = obs[t - 1] + 0.1 * actions[t - 1]
        dones[t] = (t % 5 == 4)
    model = DynamicsModel(1, 1, None, seed=0, capacity=200, steps=600, batch=64)
    model.update(obs, actions, dones)
    pairs = (T - 1) * E - int(dones[:-1].sum())
    assert model.seen == pairs == 32 * E  # 39 pairs per env, less the 7 that cross a reset
    np.testing.assert_allclose(model.d[:pairs, 0], 0.1 * model.x[:pairs, 1], atol=1e-6)  # no reset jump kept
    test_obs, test_a = jnp.array([[3.0], [3.2], [2.9]]), jnp.array([[1.0], [-0.5], [0.3]])
    np.testing.assert_allclose(recovery.predict_next(model.arrays, test_obs, test_a)[:, 0], [3.1, 3.15, 2.93],
                               atol=0.02)
    model.update(obs, actions, dones)  # FIFO: the second epoch's rows wrap round and overwrite the oldest
    assert model.seen == 2 * pairs
    wrapped = 2 * pairs - 200  # positions 0.. hold the second epoch's last rows, the same as the first's
    np.testing.assert_array_equal(model.x[:wrapped], model.x[pairs - wrapped:pairs])


@pytest.mark.parametrize("module,script,env", [(pd, "pspo_discrete", "LunarLander-v2"),
                                               (pc, "pspo_continuous", "LunarLanderContinuous-v2")])
def test_recovery_is_refused_without_a_shield(module, script, env, tmp_path):
    ok = parse(module.Args, script, module.validate, ["--env-id", env, "--recovery", "model", "--output-dir",
                                                      str(tmp_path)])[0]
    assert ok.recovery == "model" and parse(module.Args, script, module.validate, ["--env-id", env, "--output-dir",
                                                                                   str(tmp_path)])[0].recovery == "none"
    with pytest.raises(ArgumentError, match="not with --no-shield"):
        parse(module.Args, script, module.validate, ["--env-id", env, "--recovery", "model", "--no-shield",
                                                     "--output-dir", str(tmp_path)])
    with pytest.raises(ArgumentError, match=r"--variant plus sets it.*add --recovery none"):  # the variant's default
        parse(module.Args, script, module.validate, ["--env-id", env, "--variant", "plus", "--no-shield",
                                                     "--output-dir", str(tmp_path)])
    assert parse(module.Args, script, module.validate, ["--env-id", env, "--variant", "plus", "--no-shield", "--recovery",
                                                        "none", "--output-dir", str(tmp_path)])[0].recovery == "none"


def test_the_dynamics_model_travels_with_the_pickled_shield():
    import pickle

    from shield import AdaptiveShield

    shield = AdaptiveShield(1, action_dim=1, n_estimators=2, feature_names=["x"])
    assert shield.dynamics_arrays == {} and shield.update_dynamics(None, None, None) == 0.0  # --recovery none
    shield.dynamics = DynamicsModel(1, 1, None, seed=0, capacity=50, steps=5, batch=8)
    obs = np.arange(12, dtype=np.float32).reshape(6, 2, 1)
    shield.update_dynamics(obs, np.zeros((6, 2, 1), np.float32), np.zeros((6, 2), np.float32))
    restored = pickle.loads(pickle.dumps(shield))  # as a checkpoint or shield.pkl holds it
    assert restored.dynamics.seen == 10
    for a, b in zip(jax.tree.leaves(shield.dynamics_arrays), jax.tree.leaves(restored.dynamics_arrays)):
        np.testing.assert_array_equal(a, b)
