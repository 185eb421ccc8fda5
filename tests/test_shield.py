"""The adaptive shield: the compiled predictor against sklearn's own predict_proba, the memory
(reservoir + every unsafe sample), determinism, rules, persistence and the epsilon test."""

from __future__ import annotations

import re
from functools import partial

import jax
import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from shield.adaptive import AdaptiveShield
from shield.forest import capacities, export_forest, forest_predict

TOL = 1e-6


def reference_probs(forest, x, label_columns) -> np.ndarray:
    """sklearn's predict_proba, with one column per wanted label (0 where never seen)."""
    proba = forest.predict_proba(x)
    classes = [int(c) for c in forest.classes_]
    out = np.zeros((len(x), len(label_columns)))
    for j, label in enumerate(label_columns):
        if label in classes:
            out[:, j] = proba[:, classes.index(label)]
    return out


def discrete_data(rng, n, obs_dim=3):
    """n_actions = 4, but only actions 1 and 3 are ever unsafe (labels 2 and 4)."""
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    actions = rng.integers(0, 4, n)
    unsafe = ((actions == 1) & (obs[:, 0] > 0.3)) | ((actions == 3) & (obs[:, 1] < -0.5))
    unsafe ^= rng.random(n) < 0.03  # label noise, but never for actions 0 and 2
    unsafe &= (actions == 1) | (actions == 3)
    return obs, actions, unsafe


def continuous_data(rng, n, obs_dim=4, action_dim=2):
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n, action_dim)).astype(np.float32)
    unsafe = (obs[:, 0] + actions[:, 0] > 0.8) | (rng.random(n) < 0.05)
    return obs, actions, unsafe


@pytest.fixture(scope="module")
def discrete_shield():
    rng = np.random.default_rng(1)
    shield = AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=12, memory_cap=5000, seed=3, n_jobs=1)
    for _ in range(4):
        shield.record(*discrete_data(rng, 500))
    info = shield.fit()
    assert info["fitted"] and shield.forest is not None
    assert sorted(int(c) for c in shield.forest.classes_) == [0, 2, 4]
    return shield


@pytest.fixture(scope="module")
def continuous_shield():
    rng = np.random.default_rng(2)
    shield = AdaptiveShield(obs_dim=4, action_dim=2, n_estimators=10, memory_cap=5000, seed=5, n_jobs=1)
    shield.record(*continuous_data(rng, 2000))
    assert shield.fit()["fitted"]
    assert sorted(int(c) for c in shield.forest.classes_) == [0, 1]
    return shield


# -- compiled predictor == sklearn --------------------------------------------------------------------

@pytest.mark.parametrize("rows", [1, 7, 64, 300])
def test_discrete_unsafe_prob_matches_sklearn(discrete_shield, rows):
    rng = np.random.default_rng(100 + rows)
    obs = rng.normal(size=(rows, 3)).astype(np.float32) * 1.5
    ref = reference_probs(discrete_shield.forest, obs, [1, 2, 3, 4])
    assert np.all(ref[:, [0, 2]] == 0)  # actions 0 and 2 were never unsafe
    if rows >= 64:
        assert ref[:, 1].max() > 0 and ref[:, 3].max() > 0
    for a in range(4):
        got = discrete_shield.unsafe_prob(obs, np.full(rows, a))
        assert got.shape == (rows,)
        np.testing.assert_allclose(got, ref[:, a], rtol=0, atol=TOL)
    # A different action per row picks that row's column.
    actions = rng.integers(0, 4, rows)
    np.testing.assert_allclose(discrete_shield.unsafe_prob(obs, actions), ref[np.arange(rows), actions], rtol=0, atol=TOL)
    # The whole matrix from forest_predict on the exported arrays.
    full = np.asarray(forest_predict(discrete_shield.arrays, obs, n_trees=discrete_shield.n_estimators))
    np.testing.assert_allclose(full, ref, rtol=0, atol=TOL)


def test_discrete_single_unbatched_row(discrete_shield):
    obs = np.array([0.9, -0.9, 0.1], np.float32)
    ref = reference_probs(discrete_shield.forest, obs[None], [1, 2, 3, 4])[0]
    for a in range(4):
        got = discrete_shield.unsafe_prob(obs, a)
        assert got.shape == (1,)
        assert abs(float(got[0]) - ref[a]) <= TOL
    assert ref[1] > 0 and ref[3] > 0 and ref[0] == ref[2] == 0  # both learned rules fire here


@pytest.mark.parametrize("rows", [1, 7, 64, 300])
def test_continuous_unsafe_prob_matches_sklearn(continuous_shield, rows):
    rng = np.random.default_rng(200 + rows)
    obs = rng.normal(size=(rows, 4)).astype(np.float32)
    actions = rng.uniform(-1, 1, (rows, 2)).astype(np.float32)
    ref = reference_probs(continuous_shield.forest, np.concatenate([obs, actions], axis=1), [1])[:, 0]
    got = continuous_shield.unsafe_prob(obs, actions)
    assert got.shape == (rows,)
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    if rows >= 64:
        assert 0 < ref.mean() < 1


def test_continuous_features_are_obs_then_action(continuous_shield):
    obs = np.array([[0.7, 0, 0, 0]] * 2, np.float32)
    actions = np.array([[0.9, 0.0], [-0.9, 0.0]], np.float32)
    p = continuous_shield.unsafe_prob(obs, actions)
    assert p[0] > 0.5 > p[1]  # obs[0] + action[0] > 0.8 is the unsafe region


def _external_forest(seed, n=1500, n_features=5, classes=(0, 1, 2), n_estimators=8, max_depth=None):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, n_features))  # float64: sklearn casts to float32 like the predictor
    y = rng.choice(classes, n, p=[0.6] + [0.4 / (len(classes) - 1)] * (len(classes) - 1))
    y[x[:, 0] > 1.0] = classes[-1]
    forest = RandomForestClassifier(n_estimators=n_estimators, random_state=seed, max_depth=max_depth, n_jobs=1)
    return forest.fit(x, y), rng


@pytest.mark.parametrize("rows", [1, 7, 64, 300])
def test_export_forest_matches_sklearn_with_unseen_labels(rows):
    # Labels 0, 1, 3 seen; columns ask for 1, 2 (never seen), 3 and 5 (never seen).
    forest, rng = _external_forest(7, classes=(0, 1, 3))
    cols = [1, 2, 3, 5]
    arrays = export_forest(forest, cols, n_trees=8)
    x = rng.normal(size=(rows, 5)) * 1.3
    got = np.asarray(forest_predict(arrays, x, n_trees=8))
    ref = reference_probs(forest, x, cols)
    assert got.shape == (rows, 4)
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    assert np.all(got[:, [1, 3]] == 0)
    # Fully grown trees on noisy labels are deeper than the minimum depth capacity of 8.
    assert max(e.tree_.max_depth for e in forest.estimators_) > 8


def test_export_forest_exact_at_thresholds():
    """Rows sitting exactly on (the float32 neighbours of) every split threshold."""
    forest, rng = _external_forest(9, n_estimators=5)
    arrays = export_forest(forest, [1, 2], n_trees=5)
    rows = []
    for est in forest.estimators_:
        tree = est.tree_
        for node in np.flatnonzero(tree.children_left >= 0)[:40]:
            t32 = np.float32(tree.threshold[node])
            for v in (np.nextafter(t32, np.float32(-np.inf)), t32, np.nextafter(t32, np.float32(np.inf))):
                row = rng.normal(size=5).astype(np.float32)
                row[tree.feature[node]] = v
                rows.append(row)
    x = np.stack(rows)
    np.testing.assert_allclose(np.asarray(forest_predict(arrays, x, n_trees=5)),
                               reference_probs(forest, x, [1, 2]), rtol=0, atol=TOL)


def test_larger_capacity_gives_the_same_answer():
    forest, rng = _external_forest(11)
    x = rng.normal(size=(64, 5))
    tight = export_forest(forest, [1, 2], n_trees=8)
    node_cap, depth_cap = capacities(tight, 8)
    need_nodes = max(e.tree_.node_count for e in forest.estimators_)
    need_depth = max(e.tree_.max_depth for e in forest.estimators_)
    assert need_nodes <= node_cap < 2 * need_nodes and need_depth <= depth_cap < need_depth + 8
    wide = export_forest(forest, [1, 2], n_trees=8, node_capacity=4 * node_cap, depth_capacity=depth_cap + 24)
    assert capacities(wide, 8) == (4 * node_cap, depth_cap + 24)
    a = np.asarray(forest_predict(tight, x, n_trees=8))
    b = np.asarray(forest_predict(wide, x, n_trees=8))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a, reference_probs(forest, x, [1, 2]), rtol=0, atol=TOL)


def _lane_depths(forest, x) -> np.ndarray:
    """Depth of the leaf each (row, tree) lane ends in, from sklearn's own decision paths."""
    return np.concatenate([np.asarray(e.decision_path(x).sum(axis=1)).ravel() - 1 for e in forest.estimators_])


@pytest.mark.parametrize("noisy_share", [0.02, 1.0])
def test_deep_forest_staged_walk_matches_sklearn(noisy_share):
    """forest_predict gathers the lanes still walking into a smaller array in forests 32+ deep.
    A small noisy region makes trees deep while most rows end shallow (the gathered path); labels
    noisy everywhere leave too many lanes walking to gather (the path that walks them all)."""
    rng = np.random.default_rng(21)
    x = rng.uniform(-1, 1, size=(6000, 3)).astype(np.float32)
    noisy = np.abs(x[:, 1]) < noisy_share
    y = np.where(noisy, rng.integers(0, 2, len(x)), (x[:, 0] > 0).astype(int))
    forest = RandomForestClassifier(n_estimators=6, random_state=0, n_jobs=1).fit(x, y)
    arrays = export_forest(forest, [1], n_trees=6)
    _, depth_cap = capacities(arrays, 6)
    assert depth_cap >= 32
    rows = rng.uniform(-1, 1, size=(400, 3)).astype(np.float32)
    deep_share = (_lane_depths(forest, rows) > 16).mean()
    assert (deep_share < 1 / 8) if noisy_share < 1 else (deep_share > 1 / 8)
    got = np.asarray(jax.jit(partial(forest_predict, n_trees=6))(arrays, rows))
    np.testing.assert_allclose(got, reference_probs(forest, rows, [1]), rtol=0, atol=TOL)


def test_refits_keep_capacity_non_decreasing():
    rng = np.random.default_rng(4)
    shield = AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=6, memory_cap=3000, seed=0, n_jobs=1)
    caps = []
    x_test = rng.normal(size=(50, 3)).astype(np.float32)
    # Deep trees first, then much shallower ones: the capacity must not shrink.
    for depth in (None, None, 3, 2, None):
        shield.max_depth = depth
        shield.record(*discrete_data(rng, 600))
        info = shield.fit()
        caps.append((info["node_capacity"], info["depth_capacity"]))
        assert caps[-1] == capacities(shield.arrays, 6)
        trees = [e.tree_ for e in shield.forest.estimators_]
        assert caps[-1][0] >= max(t.node_count for t in trees) and caps[-1][1] >= max(t.max_depth for t in trees)
        full = np.asarray(forest_predict(shield.arrays, x_test, n_trees=6))
        np.testing.assert_allclose(full, reference_probs(shield.forest, x_test, [1, 2, 3, 4]), rtol=0, atol=TOL)
    assert all(b[0] >= a[0] and b[1] >= a[1] for a, b in zip(caps, caps[1:]))
    assert caps[2] == caps[1]  # the depth-3 forest fits in the old arrays unchanged
    # ... and a fresh export of the last shallow forest would have been smaller.
    shallow = _fitted(seed=0, n_estimators=6, max_depth=2)
    fresh = capacities(export_forest(shallow.forest, shallow.label_columns, 6), 6)
    assert fresh[0] < caps[1][0] and fresh[1] < caps[1][1]
    assert shield.n_fits == 5


# -- nothing learned yet ------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_everything_allowed_before_any_unsafe_sample(kind):
    rng = np.random.default_rng(0)
    if kind == "discrete":
        shield = AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=5, epsilon=0.0, n_jobs=1)
        obs, actions = rng.normal(size=(40, 3)), rng.integers(0, 4, 40)
    else:
        shield = AdaptiveShield(obs_dim=4, action_dim=2, n_estimators=5, epsilon=0.0, n_jobs=1)
        obs, actions = rng.normal(size=(40, 4)), rng.uniform(-1, 1, (40, 2))

    def check():
        assert shield.forest is None
        p = shield.unsafe_prob(obs, actions)
        assert p.shape == (40,) and np.all(p == 0)
        assert shield.allowed(obs, actions).all()  # 0 <= epsilon = 0
        assert "no forest" in shield.rules()

    check()
    assert shield.fit()["fitted"] is False  # nothing recorded
    check()
    shield.record(obs, actions, np.zeros(40, bool))
    info = shield.fit()
    assert info["fitted"] is False and info["samples"] == 40 and info["unsafe_samples"] == 0
    assert shield.n_fits == 0
    check()


# -- the memory ---------------------------------------------------------------------------------------

def test_memory_below_capacity_keeps_everything_in_order():
    shield = AdaptiveShield(obs_dim=2, n_actions=3, memory_cap=1000, n_jobs=1)
    obs = np.stack([np.arange(600), np.arange(600) * 2], axis=1).astype(np.float32)
    actions = np.arange(600) % 3
    unsafe = np.arange(600) % 50 == 7
    shield.record(obs[:250], actions[:250], unsafe[:250])
    shield.record(obs[250:], actions[250:], unsafe[250:])
    x, y = shield.memory()
    np.testing.assert_array_equal(x, np.concatenate([obs[~unsafe], obs[unsafe]]))
    np.testing.assert_array_equal(y, np.concatenate([np.zeros((~unsafe).sum()), actions[unsafe] + 1]))
    assert shield.n_safe == 588 and shield.n_unsafe == 12


def _fill_reservoir(seed, kind="discrete"):
    """50k safe rows and 300 unsafe ones in 100 batches; feature 0 is the row's global index."""
    rng = np.random.default_rng(1234)  # the data; `seed` drives only the shield
    if kind == "discrete":
        shield = AdaptiveShield(obs_dim=2, n_actions=3, memory_cap=1000, seed=seed, n_jobs=1)
    else:
        shield = AdaptiveShield(obs_dim=2, action_dim=1, memory_cap=1000, seed=seed, n_jobs=1)
    n_batches, per_batch, unsafe_per_batch = 100, 503, 3
    index = np.arange(n_batches * per_batch)
    obs = np.stack([index, rng.normal(size=len(index))], axis=1).astype(np.float32)
    if kind == "discrete":
        actions = rng.integers(0, 3, len(index))
    else:
        actions = rng.uniform(-1, 1, (len(index), 1)).astype(np.float32)
    unsafe = np.zeros(len(index), bool)
    for b in range(n_batches):
        unsafe[b * per_batch + rng.choice(per_batch, unsafe_per_batch, replace=False)] = True
    for b in range(n_batches):
        sl = slice(b * per_batch, (b + 1) * per_batch)
        shield.record(obs[sl], actions[sl], unsafe[sl])
    return shield, obs, actions, unsafe


def _rows(x, y):
    return {(tuple(r), int(l)) for r, l in zip(x.tolist(), y.tolist())}


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_reservoir_keeps_every_unsafe_row_and_a_uniform_safe_sample(kind):
    shield, obs, actions, unsafe = _fill_reservoir(seed=0, kind=kind)
    assert unsafe.sum() == 300 and (~unsafe).sum() == 50_000
    assert shield.n_safe == 1000 and shield.n_unsafe == 300
    x, y = shield.memory()
    assert x.shape == (1300, shield.n_features) and y.shape == (1300,)
    feats = obs if kind == "discrete" else np.concatenate([obs, actions], axis=1)
    expected_unsafe_label = actions[unsafe] + 1 if kind == "discrete" else np.ones(300, np.int64)
    # Every unsafe row, exactly, with its label.
    assert _rows(x[y > 0], y[y > 0]) == _rows(feats[unsafe], expected_unsafe_label)
    assert (y > 0).sum() == 300
    # The safe part: 1000 distinct rows, each a recorded safe row, label 0.
    kept = x[y == 0]
    assert len(kept) == 1000
    idx = kept[:, 0].astype(np.int64)
    assert len(set(idx.tolist())) == 1000
    assert not unsafe[idx].any()
    np.testing.assert_array_equal(kept, feats[idx])
    # Uniform over time: the kept rows' position among the 50k safe rows.
    position = np.cumsum(~unsafe)[idx] - 1
    assert abs(position.mean() - 25_000) < 2_000  # sd of the mean ~ 456
    counts = np.bincount(position // 5_000, minlength=10)
    assert counts.min() >= 60 and counts.max() <= 140, counts  # expected 100 per tenth, sd ~ 9.5


def test_reservoir_is_deterministic_per_seed():
    a = _fill_reservoir(seed=0)[0].memory()
    b = _fill_reservoir(seed=0)[0].memory()
    c = _fill_reservoir(seed=1)[0].memory()
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


# -- determinism, rules, persistence ---------------------------------------------------------------------

def _fitted(seed, data_seed=8, n_estimators=8, **kw):
    rng = np.random.default_rng(data_seed)
    shield = AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=n_estimators, seed=seed, n_jobs=1, **kw)
    shield.record(*discrete_data(rng, 1500))
    shield.fit()
    return shield


def test_same_seed_same_forest():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 3)).astype(np.float32)
    actions = rng.integers(0, 4, 200)
    a, b, c = _fitted(seed=4), _fitted(seed=4), _fitted(seed=5)
    np.testing.assert_array_equal(a.unsafe_prob(obs, actions), b.unsafe_prob(obs, actions))
    np.testing.assert_array_equal(a.forest.predict_proba(obs), b.forest.predict_proba(obs))
    assert not np.array_equal(a.forest.predict_proba(obs), c.forest.predict_proba(obs))


def _unsafe_leaves(forest):
    """Leaves whose majority label is not 0, counted independently of rules()."""
    n = 0
    for est in forest.estimators_:
        tree = est.tree_
        leaves = tree.children_left < 0
        n += int((np.argmax(tree.value[leaves, 0], axis=1) != 0).sum())
    return n


def test_rules_discrete_use_feature_names():
    shield = _fitted(seed=0, feature_names=["cart_pos", "cart_vel", "pole_ang"])
    text = shield.rules(max_rules=None)
    assert "unsafe" in text
    assert "cart_pos" in text and "cart_vel" in text  # the features the labels depend on
    assert "obs[" not in text
    assert "action 1 is unsafe" in text and "action 3 is unsafe" in text
    assert "action 0 is unsafe" not in text and "action 2 is unsafe" not in text
    assert text.count("\nIF ") == _unsafe_leaves(shield.forest)
    # Each tree's root split is printed with its feature name.
    for est in shield.forest.estimators_:
        assert shield.feature_names[est.tree_.feature[0]] in text
    limited = shield.rules(max_rules=3)
    assert limited.count("\nIF ") == 3


def test_rules_continuous_names_the_actions():
    rng = np.random.default_rng(3)
    shield = AdaptiveShield(obs_dim=4, action_dim=2, n_estimators=5, seed=0, n_jobs=1,
                            feature_names=["a", "b", "c", "d"])
    assert shield.feature_names == ["a", "b", "c", "d", "action[0]", "action[1]"]
    shield.record(*continuous_data(rng, 1000))
    shield.fit()
    text = shield.rules(max_rules=None)
    assert "THEN unsafe" in text and "action[0]" in text
    assert re.search(r"(IF | AND )(a (<=|>) |\S+ < a <= )", text)
    assert text.count("\nIF ") == _unsafe_leaves(shield.forest)


@pytest.mark.parametrize("fit", [True, False])
def test_save_load_round_trip(tmp_path, fit):
    rng = np.random.default_rng(6)
    # memory_cap below the data, so the refit after loading depends on the reservoir's RNG state.
    if fit:
        shield = _fitted(seed=2, memory_cap=800)
    else:
        shield = AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=8, memory_cap=800, n_jobs=1)
    path = tmp_path / "shield.pkl"
    shield.save(path)
    loaded = AdaptiveShield.load(path)
    obs = rng.normal(size=(128, 3)).astype(np.float32)
    for a in range(4):
        np.testing.assert_array_equal(loaded.unsafe_prob(obs, np.full(128, a)), shield.unsafe_prob(obs, np.full(128, a)))
    for got, want in zip(loaded.memory(), shield.memory()):
        np.testing.assert_array_equal(got, want)
    assert (loaded.epsilon, loaded.n_fits, loaded.rules()) == (shield.epsilon, shield.n_fits, shield.rules())
    # The reservoir's RNG state survives too: the same new data gives the same refit.
    more = discrete_data(np.random.default_rng(77), 4000)
    for s in (shield, loaded):
        s.record(*more)
        s.fit()
    np.testing.assert_array_equal(loaded.memory()[0], shield.memory()[0])
    np.testing.assert_array_equal(loaded.unsafe_prob(obs, np.full(128, 1)), shield.unsafe_prob(obs, np.full(128, 1)))


# -- the epsilon test ---------------------------------------------------------------------------------

def test_allowed_is_p_at_most_epsilon():
    # 4 fully grown trees on noisy labels: every leaf is pure, so P is a multiple of 1/4, exact in
    # float32, and many query rows land on exactly 1/4, 1/2 or 3/4.
    shield = _fitted(seed=1, n_estimators=4)
    rng = np.random.default_rng(9)
    obs = rng.normal(size=(2000, 3)).astype(np.float32)
    actions = np.where(rng.random(2000) < 0.5, 1, 3)
    ref = reference_probs(shield.forest, obs, [1, 2, 3, 4])[np.arange(2000), actions]
    for eps in (0.25, 0.5, 0.75):
        assert (ref == eps).sum() >= 5  # the boundary is exercised
        shield.epsilon = eps
        np.testing.assert_array_equal(shield.allowed(obs, actions), ref <= eps)
    shield.epsilon = 0.0
    np.testing.assert_array_equal(shield.allowed(obs, actions), ref == 0)
    shield.epsilon = 1.0
    assert shield.allowed(obs, actions).all()  # epsilon = 1 never blocks (docs/decisions.md 1.1)


def test_memory_with_unsafe_samples_only():
    """One class only, the other way round: a forest that never saw a safe sample predicts
    P(unsafe) = 1 for the labels it saw and 0 for the others (discrete), 1 everywhere (continuous)."""
    rng = np.random.default_rng(7)
    obs = rng.random((20, 3))
    discrete = AdaptiveShield(3, n_actions=2, n_estimators=5, seed=0, n_jobs=1)
    discrete.record(obs, np.ones(20, int), np.ones(20, bool))
    assert discrete.fit()["fitted"] and list(discrete.forest.classes_) == [2]
    np.testing.assert_array_equal(discrete.unsafe_prob(obs[:3], [0, 1, 1]), [0.0, 1.0, 1.0])
    continuous = AdaptiveShield(3, action_dim=1, n_estimators=5, seed=0, n_jobs=1)
    continuous.record(obs, np.zeros((20, 1)), np.ones(20, bool))
    continuous.fit()
    np.testing.assert_array_equal(continuous.unsafe_prob(obs[:2], np.zeros((2, 1))), [1.0, 1.0])


# -- background fits (--shield-fit background) -------------------------------------------------------

def test_background_fit_is_the_plain_fit_in_force_only_after_finish_fit():
    rng = np.random.default_rng(11)
    data = [discrete_data(rng, 1500) for _ in range(3)]
    obs = rng.normal(size=(256, 3)).astype(np.float32)
    # n_jobs=2: the background fit runs on one thread fewer, the plain one on two; the forests are the same.
    plain, bg = (AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=8, memory_cap=1000, seed=9, n_jobs=2)
                 for _ in range(2))
    # With no forest in force yet, the first fit is in force at once: nothing else could block meanwhile.
    plain.record(*data[0])
    bg.record(*data[0])
    plain.fit()
    assert bg.fit(background=True)["fitted"] and bg.finish_fit() == 0.0
    np.testing.assert_array_equal(bg.unsafe_prob(obs, np.full(256, 1)), plain.unsafe_prob(obs, np.full(256, 1)))
    answers = []
    for chunk in data[1:]:  # two refits each, the second on a memory the first fit did not see
        before = bg.unsafe_prob(obs, np.full(256, 1))
        plain.record(*chunk)
        bg.record(*chunk)
        plain.fit()
        assert bg.fit(background=True)["fitted"]
        # Recording goes on while the fit runs: it must not reach the forest being fitted.
        bg.record(*discrete_data(np.random.default_rng(5), 300))
        plain.record(*discrete_data(np.random.default_rng(5), 300))
        np.testing.assert_array_equal(bg.unsafe_prob(obs, np.full(256, 1)), before)  # not in force yet
        with pytest.raises(RuntimeError, match="in flight"):
            bg.save("/dev/null")
        assert bg.finish_fit() >= 0.0
        answers.append(plain.unsafe_prob(obs, np.full(256, 1)))
        for a in range(4):
            np.testing.assert_array_equal(bg.unsafe_prob(obs, np.full(256, a)), plain.unsafe_prob(obs, np.full(256, a)))
        np.testing.assert_array_equal(bg.forest.predict_proba(obs), plain.forest.predict_proba(obs))
    assert not np.array_equal(answers[0], answers[1])  # the third fit changed something
    assert bg.finish_fit() == 0.0 and bg.n_fits == plain.n_fits == 3


def test_a_new_fit_puts_the_one_in_flight_in_force_first():
    rng = np.random.default_rng(12)
    obs = rng.normal(size=(256, 3)).astype(np.float32)
    chained = AdaptiveShield(obs_dim=3, n_actions=4, n_estimators=8, seed=1, n_jobs=1)
    chained.record(*discrete_data(rng, 1500))
    chained.fit(background=True)  # the first: in force at once
    first_forest = chained.forest
    assert first_forest is not None and chained._inflight is None
    chained.record(*discrete_data(rng, 1500))
    chained.fit(background=True)
    assert chained.forest is first_forest  # the second is in flight
    recall_forest = chained._inflight.result()[0]  # the forest the next fit's recall must use
    chained.record(*discrete_data(rng, 1500))
    chained.fit(background=True)  # waits for the first and puts it in force before starting
    assert chained.forest is recall_forest
    chained.finish_fit()
    assert chained.forest is not recall_forest and chained.n_fits == 3
    want = reference_probs(chained.forest, obs, chained.label_columns)
    np.testing.assert_allclose(chained.unsafe_prob(obs, np.full(256, 3)), want[:, 3], atol=TOL)
