"""The options beyond the paper (PSPO+) on tiny hand-checkable cases: which (s, a) get multi-step
labels, the binary discrete shield's features and probabilities, which rows enter the PPO loss, the
fallback choice, the diagnostics, and how --variant resolves against explicit flags."""

import numpy as np
import jax.numpy as jnp
import pytest
from sklearn.ensemble import RandomForestClassifier

import pspo_continuous as pc
import pspo_discrete as pd
from shield import AdaptiveShield, all_action_rows, failures_after, multi_step_labels, one_hot_features
from shield.runs import ArgumentError, parse


# -- multi-step labels ------------------------------------------------------------------------------
def test_multi_step_labels_mark_the_h_steps_of_the_failing_episode_only():
    T, E = 8, 3
    failed = np.zeros((T, E), bool)
    dones = np.zeros((T, E), bool)
    failed[5, 0] = dones[5, 0] = True  # env 0: a failure at 5 -> 3, 4, 5 with H = 3
    dones[2, 1] = True                  # env 1: a time-limit end at 2, a failure at 3 -> only 3
    failed[3, 1] = dones[3, 1] = True
    failed[1, 2] = dones[1, 2] = True   # env 2: a failure at 1 reaches back to 0 only
    labels = multi_step_labels(failed, dones, 3)
    expected = np.zeros((T, E), bool)
    expected[3:6, 0] = True
    expected[3, 1] = True
    expected[0:2, 2] = True
    np.testing.assert_array_equal(labels, expected)
    np.testing.assert_array_equal(multi_step_labels(failed, dones, 1), failed)


def _shield(**kw):
    return AdaptiveShield(2, n_actions=2, epsilon=0.5, n_estimators=5, memory_cap=100, seed=0, **kw)


def test_record_steps_holds_back_the_last_h_minus_1_steps_until_their_labels_are_final():
    rng = np.random.default_rng(0)
    T, E, H = 9, 2, 4
    obs = rng.normal(size=(T, E, 2)).astype(np.float32)
    actions = rng.integers(0, 2, size=(T, E))
    failed = np.zeros((T, E), bool)
    failed[6, 0] = True  # reaches back to step 3, across the block boundary at 5
    dones = failed.copy()
    split = _shield(label_horizon=H)
    split.record_steps(obs[:5], actions[:5], failed[:5], dones[:5])
    assert split.n_unsafe == 0 and split.n_safe == 2 * (5 - (H - 1))  # steps 3, 4 wait: 6 will reach them
    split.record_steps(obs[5:], actions[5:], failed[5:], dones[5:])
    assert split.n_unsafe == 3  # steps 3, 4, 5 of env 0; the failure at 6 is among the last H - 1 held back
    more = np.zeros((H - 1, E), bool)
    split.record_steps(np.zeros((H - 1, E, 2), np.float32), np.zeros((H - 1, E), int), more, more)
    # Now every step up to T - 1 is recorded: the unsafe rows are env 0's steps 3..6, labelled action + 1.
    x, y = split.memory()
    unsafe = y > 0
    assert unsafe.sum() == 4
    np.testing.assert_array_equal(np.sort(x[unsafe][:, 0]), np.sort(obs[3:7, 0, 0]))
    np.testing.assert_array_equal(np.sort(y[unsafe]), np.sort(actions[3:7, 0] + 1))
    assert split.n_safe == E * T - 4
    # H = 1 records exactly what `record` does, nothing held back.
    one, direct = _shield(), _shield()
    one.record_steps(obs, actions, failed, dones)
    direct.record(obs.reshape(-1, 2), actions.reshape(-1), failed.reshape(-1))
    for a, b in zip(one.memory(), direct.memory()):
        np.testing.assert_array_equal(a, b)


def test_held_back_steps_are_copies_and_a_resume_ends_their_episodes():
    T, E, H = 6, 1, 3
    obs = np.arange(T * E * 2, dtype=np.float32).reshape(T, E, 2)
    actions = np.zeros((T, E), int)
    none = np.zeros((T, E), bool)
    kept = _shield(label_horizon=H)
    kept.record_steps(obs, actions, none, none)
    obs[:] = -1.0  # the caller reuses its buffer for the next epoch
    failed = np.zeros((1, E), bool)
    failed[0, 0] = True
    kept.record_steps(np.full((1, E, 2), 7.0, np.float32), np.zeros((1, E), int), failed, failed)
    x, y = kept.memory()
    # The failure labels the held-back rows 4, 5 and itself; row 4 is final now and still holds its own values.
    np.testing.assert_array_equal(x[y > 0], [[8.0, 9.0]])
    cut = _shield(label_horizon=H)
    cut.record_steps(np.arange(T * E * 2, dtype=np.float32).reshape(T, E, 2), actions, none, none)
    cut.end_episodes()  # a resumed run starts fresh episodes
    cut.record_steps(np.full((1, E, 2), 7.0, np.float32), np.zeros((1, E), int), failed, failed)
    assert cut.n_unsafe == 0 and cut.n_safe == T - 1  # row 4 recorded safe: the new failure does not reach it
    assert cut.memory()[1].max() == 0


# -- the binary discrete shield -------------------------------------------------------------------------
def test_binary_shield_features_are_observation_and_one_hot_action():
    obs = np.array([[0.5, -1.0], [2.0, 3.0]], np.float32)
    np.testing.assert_array_equal(one_hot_features(obs, np.array([1, 0]), 3),
                                  [[0.5, -1.0, 0, 1, 0], [2.0, 3.0, 1, 0, 0]])
    rows = np.asarray(all_action_rows(jnp.asarray(obs), 2))
    np.testing.assert_array_equal(rows, [[0.5, -1.0, 1, 0], [0.5, -1.0, 0, 1], [2.0, 3.0, 1, 0], [2.0, 3.0, 0, 1]])


def test_binary_shield_probabilities_match_sklearn_on_one_hot_rows():
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(400, 2)).astype(np.float32)
    actions = rng.integers(0, 2, size=400)
    unsafe = (obs[:, 0] > 0.5) & (actions == 1)  # only action 1 is unsafe, only on the right
    shield = _shield(binary_actions=True)
    shield.record(obs, actions, unsafe)
    shield.fit()
    x = np.concatenate([obs, np.eye(2, dtype=np.float32)[actions]], axis=1)
    reference = RandomForestClassifier(n_estimators=5, random_state=0, n_jobs=2).fit(
        *shield.memory()).predict_proba(x)[:, 1]
    np.testing.assert_allclose(shield.unsafe_prob(obs, actions), reference, atol=1e-6)
    # The script's query: P(unsafe) of every action of every state, through the compiled predictor.
    p = np.asarray(pd.forest_predict(shield.arrays, all_action_rows(jnp.asarray(obs), 2), 5)).reshape(400, 2)
    np.testing.assert_allclose(p[np.arange(400), actions], reference, atol=1e-6)
    assert p[obs[:, 0] > 1.0, 1].min() > 0.5 and p[:, 0].max() < 0.5


def test_shield_recall_counts_new_unsafe_rows_the_previous_forest_blocked():
    shield = AdaptiveShield(1, action_dim=1, epsilon=0.5, n_estimators=5, memory_cap=100, seed=0)
    obs = np.linspace(-1, 1, 200, dtype=np.float32)[:, None]
    act = np.zeros((200, 1), np.float32)
    shield.record(obs, act, obs[:, 0] > 0.8)
    shield.fit()
    assert (shield.recall_hits, shield.recall_rows) == (0, 20)  # no forest before the first fit
    new_obs = np.array([[0.95], [0.9], [-0.9]], np.float32)
    expected = int((shield.forest.predict_proba(np.concatenate([new_obs, np.zeros((3, 1))], 1))[:, 1] > 0.5).sum())
    shield.record(new_obs, np.zeros((3, 1), np.float32), np.ones(3, bool))
    shield.fit()
    assert shield.recall_rows == 3 and shield.recall_hits == expected == 2


# -- which rows enter the PPO loss -----------------------------------------------------------------------
def _batch(discrete):
    actions = jnp.array([0, 1, 1, 0]) if discrete else jnp.array([[0.1], [0.2], [0.3], [0.4]])
    proposal = jnp.array([1, 0, 0, 1]) if discrete else jnp.array([[-1.0], [-2.0], [-3.0], [-4.0]])
    return {"obs": jnp.zeros((4, 2)), "actions": actions, "logp": jnp.array([-0.1, -0.2, -0.3, -0.4]),
            "adv": jnp.array([1.0, -1.0, 3.0, 5.0]), "returns": jnp.zeros(4), "substituted": jnp.array([0.0, 1.0, 0.0, 1.0]),
            "proposal": proposal, "values": jnp.array([2.0, 4.0, 6.0, 8.0]), "penalty": jnp.float32(-10.0),
            "std_weight": jnp.float32(0.25)}  # continuous: --penalty-std-weight this epoch


@pytest.mark.parametrize("module,discrete", [(pd, True), (pc, False)])
def test_drop_masks_the_substituted_rows_and_normalises_over_the_rest(module, discrete):
    out = module.substitute_batch(_batch(discrete), "drop")
    np.testing.assert_array_equal(out["mask"], [1, 0, 1, 0])
    kept = np.array([1.0, 3.0])  # rows 0 and 2
    np.testing.assert_allclose(np.asarray(out["adv"])[[0, 2]], (kept - kept.mean()) / kept.std(), atol=1e-6)
    np.testing.assert_array_equal(out["actions"], _batch(discrete)["actions"])


@pytest.mark.parametrize("module,discrete", [(pd, True), (pc, False)])
def test_penalty_trains_the_blocked_proposal_with_penalty_minus_value(module, discrete):
    b = _batch(discrete)
    out = module.substitute_batch(b, "penalty", jnp.array([-5.0, -6.0, -7.0, -8.0]))
    np.testing.assert_array_equal(out["mask"], [1, 1, 1, 1])
    expected_actions = np.asarray(b["actions"]).copy()
    expected_actions[[1, 3]] = np.asarray(b["proposal"])[[1, 3]]
    np.testing.assert_array_equal(out["actions"], expected_actions)
    np.testing.assert_allclose(out["logp"], [-0.1, -6.0, -0.3, -8.0])
    raw = np.array([1.0, -10.0 - 4.0, 3.0, -10.0 - 8.0])
    np.testing.assert_allclose(out["adv"], (raw - raw.mean()) / raw.std(), atol=1e-6)
    if module is pc:  # --penalty-std-weight scales the log-std gradient of the proposal rows only
        np.testing.assert_array_equal(out["log_std_weight"], [1, 0.25, 1, 0.25])
        np.testing.assert_array_equal(module.substitute_batch(b, "drop")["log_std_weight"], [1, 1, 1, 1])


@pytest.mark.parametrize("module,discrete", [(pd, True), (pc, False)])
def test_both_trains_the_executed_substitute_and_appends_its_blocked_proposal(module, discrete):
    b = dict(_batch(discrete), exec_adv=jnp.array([9.0, 7.0, 9.0, -3.0]))  # the executed path's (GAE 'continue')
    out = module.substitute_batch(b, "both", jnp.array([-5.0, -6.0, -7.0, -8.0]))
    np.testing.assert_array_equal(out["mask"], [1, 1, 1, 1, 0, 1, 0, 1])  # 2N rows: a proposal only where substituted
    np.testing.assert_array_equal(out["actions"][:4], b["actions"])  # the executed actions, substitutes too
    np.testing.assert_array_equal(out["actions"][4:], b["proposal"])
    np.testing.assert_allclose(out["logp"], [-0.1, -0.2, -0.3, -0.4, -5.0, -6.0, -7.0, -8.0])
    np.testing.assert_array_equal(out["obs"].shape[0], 8)
    # by hand: executed rows keep adv, substituted ones take exec_adv; proposal rows PENALTY - V(s) (rows 1, 3)
    kept = np.array([1.0, 7.0, 3.0, -3.0, -10.0 - 4.0, -10.0 - 8.0])
    adv = np.asarray(out["adv"])[[0, 1, 2, 3, 5, 7]]
    np.testing.assert_allclose(adv, (kept - kept.mean()) / kept.std(), atol=1e-6)
    if module is pc:  # --penalty-std-weight scales the proposal rows
        np.testing.assert_array_equal(out["log_std_weight"], [1, 1, 1, 1, 1, 0.25, 1, 0.25])


# -- the fallback and the diagnostics ----------------------------------------------------------------
@pytest.mark.parametrize("module", [pd, pc])
def test_first_allowed_executes_the_first_allowed_candidate_and_falls_back_to_the_first(module):
    p = jnp.array([[0.9, 0.6, 0.95], [0.9, 0.2, 0.5], [0.1, 0.9, 0.9]])
    idx, blocked, fallback = module.first_allowed(p, 0.5)
    np.testing.assert_array_equal(idx, [0, 1, 0])  # every candidate blocked: the first (the paper)
    np.testing.assert_array_equal(fallback, [True, False, False])
    np.testing.assert_array_equal(blocked, [[True, True, True], [True, False, False], [False, False, False]])


def test_failures_after_counts_failures_within_the_window_of_the_same_episode():
    T, E = 10, 2
    flags, failed, dones = (np.zeros((T, E), bool) for _ in range(3))
    flags[1, 0] = True
    failed[5, 0] = dones[5, 0] = True   # 4 steps later: counted (window 5)
    flags[0, 1] = True
    dones[2, 1] = True                  # episode ends: the later failure is another episode's
    failed[3, 1] = dones[3, 1] = True
    flags[8, 1] = True                  # carried into the next block
    since = np.full(E, 10**9)
    count, since = failures_after(flags, failed, dones, 5, since)
    assert count == 1
    nxt_failed = np.zeros((3, E), bool)
    nxt_failed[2, 1] = True             # 4 steps after the flag at 8 (steps 9, 10, 11, 12): counted
    count, _ = failures_after(np.zeros((3, E), bool), nxt_failed, nxt_failed, 5, since)
    assert count == 1


# -- --variant ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("module,script,env", [(pd, "pspo_discrete", "LunarLander-v2"),
                                               (pc, "pspo_continuous", "LunarLanderContinuous-v2")])
def test_variant_sets_its_options_and_explicit_flags_override(module, script, env, tmp_path):
    paper = parse(module.Args, script, module.validate, ["--env-id", env, "--output-dir", str(tmp_path)])[0]
    assert (paper.substitute_update, paper.label_horizon, paper.distill_ub_weight) == ("paper", 1, "once")
    assert paper.epsilon == (0.85 if env == "LunarLander-v2" else 1.0)  # Table 1
    assert paper.ent_coef == (0.01 if env == "LunarLander-v2" else 0.0)  # the PPO baselines' bonus, unchanged
    if module is pc:  # every penalty row's gradient reaches the log-std unless asked otherwise
        assert (paper.penalty_std_weight, paper.penalty_std_schedule) == (1.0, "constant")
    plus = parse(module.Args, script, module.validate, ["--env-id", env, "--variant", "plus", "--output-dir", str(tmp_path)])[0]
    for name, value in module.VARIANTS["plus"].items():
        assert getattr(plus, name) == value
    mixed = parse(module.Args, script, module.validate, ["--env-id", env, "--variant", "plus", "--epsilon", "0.6",
                                                         "--label-horizon", "1", "--output-dir", str(tmp_path)])[0]
    assert mixed.epsilon == 0.6 and mixed.label_horizon == 1
    assert mixed.substitute_update == module.VARIANTS["plus"]["substitute_update"]


# -- --shield-init: a shield that starts from an earlier run's memory --------------------------------
def test_inherit_takes_every_row_of_the_earlier_memory_and_the_fit_blocks_at_once():
    earlier = AdaptiveShield(2, n_actions=2, epsilon=0.5, n_estimators=5, memory_cap=100, seed=3, feature_names=["a", "b"])
    obs = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]], np.float32)
    earlier.record(obs, np.array([0, 1, 1, 0]), np.array([False, True, False, True]))  # unsafe: (1, a1), (3, a0)
    shield = AdaptiveShield(2, n_actions=2, epsilon=0.5, n_estimators=5, memory_cap=100, seed=9, feature_names=["a", "b"])
    assert shield.allowed(obs, np.zeros(4, int)).all()  # an empty shield allows everything
    shield.inherit(earlier)
    x, y = shield.memory()
    np.testing.assert_array_equal(x, obs[[0, 2, 1, 3]])  # the safe rows in order, then the unsafe ones
    np.testing.assert_array_equal(y, [0, 0, 2, 1])  # relabeling: label = action + 1
    assert shield.n_unsafe == 2 and shield.has_new_unsafe and shield.seed == 9
    shield.fit()
    assert not shield.allowed(obs[3:], np.array([0]))[0] and not shield.has_new_unsafe
    binary = AdaptiveShield(2, n_actions=2, binary_actions=True, feature_names=["a", "b"])
    with pytest.raises(ValueError, match="features"):
        binary.inherit(earlier)


@pytest.mark.parametrize("script", ["pspo_discrete.py", "pspo_continuous.py"])
def test_shield_init_blocks_from_the_first_step_and_bad_paths_get_one_line(script, tmp_path):
    import csv
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    tiny = ["--epochs", "1", "--steps-per-epoch", "320", "--eval-every", "0", "--quiet", "--epsilon", "0.5"]
    run = lambda out, *flags: subprocess.run([sys.executable, os.path.join(root, script), *tiny, "--output-dir",
                                              str(tmp_path / out), *flags], capture_output=True, text=True, timeout=300)
    assert run("earlier", "--n-ss-update", "3").returncode == 0
    (earlier,) = [str(p) for p in (tmp_path / "earlier").iterdir()]
    # The Table 1 N_ss_update: no refit in this short epoch, so without --shield-init nothing would be
    # blocked (tests/test_shield.py::test_everything_allowed_before_any_unsafe_sample). With
    # --recovery model too, whose model (fitted after the epoch) must travel with the saved shield.
    proc = run("init", "--shield-init", earlier, "--recovery", "model")
    assert proc.returncode == 0, proc.stderr
    (d,) = (tmp_path / "init").iterdir()
    row = list(csv.DictReader(open(d / "metrics.csv")))[0]
    unsafe_before = int(list(csv.DictReader(open(os.path.join(earlier, "metrics.csv"))))[-1]["shield_unsafe_samples"])
    assert row["shield_fits"] == "1" and int(row["blocked_candidates"]) > 0
    assert int(row["shield_unsafe_samples"]) >= unsafe_before > 0
    # this epoch's transitions are in the dynamics model saved with the shield, less the pairs that
    # cross a reset (one per episode that ended before the epoch's last step)
    pairs, episodes = (320 // 16 - 1) * 16, int(row["episodes"])
    assert pairs - episodes <= AdaptiveShield.load(d / "shield.pkl").dynamics.seen <= pairs - episodes + 16
    # bad values: one line (ArgumentError) from validate, before main() makes the run directory
    module, other = (pd, pc) if script == "pspo_discrete.py" else (pc, pd)
    cases = [(module, ["--shield-init", str(tmp_path / "nowhere")], "neither a shield.pkl nor a run directory"),
             (module, ["--shield-init", earlier, "--no-shield"], "not with --no-shield"),
             (other, ["--shield-init", earlier], "holds a")]
    before = sorted(tmp_path.iterdir())
    for mod, flags, message in cases:
        name = "pspo_discrete" if mod is pd else "pspo_continuous"
        with pytest.raises(ArgumentError, match=message) as e:
            parse(mod.Args, name, mod.validate, [*flags, "--output-dir", str(tmp_path / "bad")])
        assert "\n" not in str(e.value)
    assert sorted(tmp_path.iterdir()) == before  # nothing written


# -- GAE ending pi's episode at a substituted step (--substitute-gae terminal) ------------------------
@pytest.mark.parametrize("module", [pd, pc])
def test_end_at_substitutes_carries_the_penalty_back_and_restarts_after(module):
    # One env, three steps of reward 1, V = 0 everywhere, gamma 0.5, lambda 1; step 1 was substituted.
    rewards, zeros = np.ones((3, 1), np.float32), np.zeros((3, 1), np.float32)
    substituted = np.array([[False], [True], [False]])
    r, term, done = module.end_at_substitutes(rewards, zeros, zeros, substituted, -10.0)
    adv, _ = module.gae(jnp.asarray(r), jnp.asarray(zeros), jnp.asarray(zeros), jnp.asarray(term), jnp.asarray(done),
                        0.5, 1.0)
    # by hand: step 2 starts a new episode (1); step 1 ends in the penalty (-10); step 0: 1 + 0.5 * -10
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [-4.0, -10.0, 1.0])
    adv, _ = module.gae(jnp.asarray(rewards), jnp.asarray(zeros), jnp.asarray(zeros), jnp.asarray(zeros),
                        jnp.asarray(zeros), 0.5, 1.0)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [1.75, 1.5, 1.0])  # 'continue': the executed path
    np.testing.assert_array_equal(rewards, 1.0)  # the episode's own rewards are not touched


@pytest.mark.parametrize("module,script", [(pd, "pspo_discrete"), (pc, "pspo_continuous")])
def test_substitute_gae_terminal_is_refused_with_the_paper_substitute_update(module, script, tmp_path):
    with pytest.raises(ArgumentError, match="not paper") as e:
        parse(module.Args, script, module.validate, ["--substitute-gae", "terminal", "--output-dir", str(tmp_path / "a")])
    assert "\n" not in str(e.value) and not (tmp_path / "a").exists()
    ok = parse(module.Args, script, module.validate, ["--variant", "plus", "--output-dir", str(tmp_path / "b")])[0]
    assert (ok.substitute_gae, ok.substitute_update) == ("terminal", {pd: "both", pc: "penalty"}[module])  # plus' own
    with pytest.raises(ArgumentError, match="--substitute-gae continue"):  # plus with the paper's substitute update
        parse(module.Args, script, module.validate, ["--variant", "plus", "--substitute-update", "paper",
                                                     "--output-dir", str(tmp_path / "c")])
    ok = parse(module.Args, script, module.validate, ["--variant", "plus", "--substitute-update", "paper",
                                                      "--substitute-gae", "continue", "--output-dir", str(tmp_path / "d")])[0]
    assert (ok.substitute_gae, ok.substitute_update) == ("continue", "paper")
