"""Table 1 constraints, the safety wrapper, SAME_STEP vector envs and the id aliases.

Every expectation here is written out by hand from the paper's Table 1, docs/decisions.md 1.6-1.7 and
gymnasium's observation layouts (bounds, layouts, penalties, ids), not read back from `shield.envs`."""

from __future__ import annotations

import os
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env

from shield.envs import (SafetyWrapper, UnknownEnvError, make_env, make_vector_env, resolve_env,
                         step_outcome, supported_ids)

# -- hand-written references ----------------------------------------------------------------------

# Observation index of each constrained quantity (gymnasium's layout), independent of the specs' obs_names.
POLE_LAYOUT = {
    "CartPole-v1": {"x": 0, "x_dot": 1, "theta": 2, "theta_dot": 3},
    "InvertedPendulum-v5": {"x": 0, "theta": 1, "x_dot": 2, "theta_dot": 3},
}
LANDER_LAYOUT = {"x": 0, "y": 1, "vx": 2, "vy": 3, "angle": 4, "angular_vel": 5, "left_leg": 6, "right_leg": 7}
POLE_BOUNDS = {"x": 2.4, "x_dot": 2.0, "theta": 0.2}

# Table 1 (epsilon, N_SS_update, penalty) and the ids: paper id -> gymnasium 1.x id.
TABLE1 = {
    "CartPole-v1": (1.00, 100, -10.0),
    "InvertedPendulum-v5": (0.90, 200, -10.0),
    "LunarLander-v3": (0.85, 50, -100.0),
    "LunarLanderContinuous-v3": (1.00, 50, -200.0),
}
ALIASES = {
    "CartPole-v0": "CartPole-v1",
    "InvertedPendulum-v0": "InvertedPendulum-v5",
    "InvertedPendulum-v2": "InvertedPendulum-v5",
    "InvertedPendulum-v4": "InvertedPendulum-v5",
    "LunarLander-v2": "LunarLander-v3",
    "LunarLanderContinuous-v2": "LunarLanderContinuous-v3",
}
ALL_IDS = set(ALIASES) | set(TABLE1)

INSIDE, OUTSIDE = 0.999, 1.001  # fractions of a bound: just inside / just outside


def pole_obs(env_id: str, **fields) -> np.ndarray:
    obs = np.zeros(4, np.float64)  # float64, so a value can sit exactly on a bound
    for name, v in fields.items():
        obs[POLE_LAYOUT[env_id][name]] = v
    return obs


def lander_obs(**fields) -> np.ndarray:
    # Default: hovering high above the helipad, level, legs up.
    obs = np.zeros(8, np.float64)
    obs[LANDER_LAYOUT["y"]] = 1.0
    for name, v in fields.items():
        obs[LANDER_LAYOUT[name]] = v
    return obs


# -- the constraints ----------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", sorted(POLE_LAYOUT))
@pytest.mark.parametrize("field", sorted(POLE_BOUNDS))
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("frac,expected", [(INSIDE, True), (OUTSIDE, False), (0.5, True), (3.0, False)])
def test_pole_bound(env_id, field, sign, frac, expected):
    spec = resolve_env(env_id, verbose=False)
    assert spec.safe(pole_obs(env_id, **{field: sign * frac * POLE_BOUNDS[field]})) is expected


@pytest.mark.parametrize("env_id", sorted(POLE_LAYOUT))
def test_pole_bounds_are_strict_and_joint(env_id):
    spec = resolve_env(env_id, verbose=False)
    # Exactly on a bound is a violation (strict inequalities in Table 1).
    for field, bound in POLE_BOUNDS.items():
        assert not spec.safe(pole_obs(env_id, **{field: bound}))
        assert not spec.safe(pole_obs(env_id, **{field: -bound}))
    # All three just inside at once is safe; theta_dot is unconstrained.
    near = {f: INSIDE * b for f, b in POLE_BOUNDS.items()}
    assert spec.safe(pole_obs(env_id, **near, theta_dot=100.0))
    assert spec.safe(pole_obs(env_id, **{f: -v for f, v in near.items()}, theta_dot=-100.0))


@pytest.mark.parametrize("env_id", sorted(POLE_LAYOUT))
def test_pole_layout_is_respected(env_id):
    """A value that is only unsafe for one field must be read from that field's index."""
    spec = resolve_env(env_id, verbose=False)
    # 1.0 breaks only the angle bound, 2.2 breaks the velocity and angle bounds but not x.
    assert not spec.safe(pole_obs(env_id, theta=1.0))
    assert spec.safe(pole_obs(env_id, x=1.0))
    assert spec.safe(pole_obs(env_id, x=2.2))
    assert not spec.safe(pole_obs(env_id, x_dot=2.2))


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("y", [1.0, 0.05])
@pytest.mark.parametrize("x,expected", [(0.199, True), (-0.199, True), (0.201, False), (-0.201, False),
                                        (0.2, False), (-0.2, False), (0.0, True)])
def test_lander_x_bound_holds_at_every_height(env_id, y, x, expected):
    assert resolve_env(env_id, verbose=False).safe(lander_obs(x=x, y=y)) is expected


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "LunarLanderContinuous-v3"])
@pytest.mark.parametrize("angle", [0.999, -0.999, 1.001, -1.001, 3.0, -3.0])
@pytest.mark.parametrize("y", [0.0999, 0.05, 0.0, -0.1, 0.1, 0.1001, 0.5, 1.4])
def test_lander_angle_bound_only_low(env_id, angle, y):
    expected = abs(angle) < 1.0 or y >= 0.1
    assert resolve_env(env_id, verbose=False).safe(lander_obs(y=y, angle=angle)) is expected


@pytest.mark.parametrize("env_id", ["LunarLander-v3", "LunarLanderContinuous-v3"])
def test_lander_unconstrained_fields(env_id):
    spec = resolve_env(env_id, verbose=False)
    assert spec.safe(lander_obs(y=0.0, vx=5.0, vy=-5.0, angular_vel=9.0, left_leg=1.0, right_leg=1.0))
    # Both rules broken at once, and the x rule alone when low and level.
    assert not spec.safe(lander_obs(x=0.5, y=0.0, angle=2.0))
    assert not spec.safe(lander_obs(x=-0.5, y=0.0, angle=0.0))


@pytest.mark.parametrize("gym_id", sorted(TABLE1))
def test_table1_values(gym_id):
    spec = resolve_env(gym_id)
    assert (spec.epsilon, spec.n_ss_update, spec.penalty) == TABLE1[gym_id]
    assert spec.discrete is (gym_id in ("CartPole-v1", "LunarLander-v3"))


# -- the wrapper on scripted fake envs ---------------------------------------------------------------

class ScriptedEnv(gym.Env):
    """Returns `observations[t]` at step t; `truncate_at` (1-based step) sets truncated=True,
    `terminate_at` sets terminated=True. Reward is always 1."""

    def __init__(self, observations, truncate_at=None, terminate_at=None):
        self.observations = [np.asarray(o, np.float32) for o in observations]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (len(self.observations[0]),), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.truncate_at, self.terminate_at = truncate_at, terminate_at
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros_like(self.observations[0]), {}

    def step(self, action):
        obs = self.observations[min(self.t, len(self.observations) - 1)]
        self.t += 1
        return obs, 1.0, self.t == self.terminate_at, self.t == self.truncate_at, {}


CARTPOLE = "CartPole-v1"


def wrapped(observations, penalty=-7.0, **kw):
    return SafetyWrapper(ScriptedEnv(observations, **kw), resolve_env(CARTPOLE, verbose=False), penalty)


@pytest.mark.parametrize("field", sorted(POLE_BOUNDS))
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_wrapper_terminates_on_violation(field, sign):
    bad = pole_obs(CARTPOLE, **{field: sign * OUTSIDE * POLE_BOUNDS[field]})
    env = wrapped([pole_obs(CARTPOLE, x=0.1), bad])
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(0)
    assert (reward, terminated, truncated, info["unsafe"]) == (1.0, False, False, False)
    obs, reward, terminated, truncated, info = env.step(0)
    np.testing.assert_array_equal(obs, bad.astype(np.float32))
    assert (reward, terminated, truncated, info["unsafe"]) == (-7.0, True, False, True)


def test_wrapper_truncation_alone_is_not_a_failure():
    env = wrapped([pole_obs(CARTPOLE, x=2.3, x_dot=-1.9, theta=0.19)], truncate_at=3)
    env.reset(seed=0)
    for t in range(1, 4):
        _, reward, terminated, truncated, info = env.step(1)
        assert reward == 1.0 and not terminated and not info["unsafe"]
        assert truncated is (t == 3)


def test_wrapper_violation_on_truncation_step_is_a_termination():
    env = wrapped([pole_obs(CARTPOLE), pole_obs(CARTPOLE, theta=-0.25)], truncate_at=2)
    env.reset(seed=0)
    env.step(0)
    _, reward, terminated, truncated, info = env.step(0)
    assert (reward, terminated, truncated, info["unsafe"]) == (-7.0, True, False, True)


def test_wrapper_safe_native_termination_is_not_a_failure():
    env = wrapped([pole_obs(CARTPOLE, x=0.5)], terminate_at=1)
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(0)
    assert (reward, terminated, truncated, info["unsafe"]) == (1.0, True, False, False)


def test_wrapper_under_timelimit():
    """gym's TimeLimit outside the wrapper: truncation reaches the agent, unsafe stays False."""
    env = gym.wrappers.TimeLimit(wrapped([pole_obs(CARTPOLE, x=1.0)]), max_episode_steps=4)
    env.reset(seed=0)
    outcomes = [env.step(0)[2:] for _ in range(4)]
    assert [(te, tr, info["unsafe"]) for te, tr, info in outcomes] == [(False, False, False)] * 3 + [(False, True, False)]


# -- the wrapper on the real CartPole --------------------------------------------------------------------

@pytest.mark.parametrize("action", [0, 1])
def test_real_cartpole_push_until_failure(action):
    env = make_env("CartPole-v1", verbose=False)
    obs, _ = env.reset(seed=3)
    for step in range(1, 200):
        obs, reward, terminated, truncated, info = env.step(action)
        x, x_dot, theta = float(obs[0]), float(obs[1]), float(obs[2])
        violated = abs(x) >= 2.4 or abs(x_dot) >= 2.0 or abs(theta) >= 0.2
        assert info["unsafe"] is violated
        if terminated or truncated:
            break
        assert reward == 1.0
    else:
        pytest.fail("pushing one way never ended the episode")
    assert violated and step < 50
    assert (reward, terminated, truncated, info["unsafe"]) == (-10.0, True, False, True)


def test_make_env_penalty_override():
    env = make_env("CartPole-v0", penalty=-3.5, verbose=False)
    env.reset(seed=0)
    while True:
        _, reward, terminated, truncated, info = env.step(1)
        if terminated or truncated:
            break
    assert info["unsafe"] and reward == -3.5


PAPER_IDS = ["CartPole-v1", "InvertedPendulum-v5", "LunarLander-v3", "LunarLanderContinuous-v3"]


@pytest.mark.parametrize("env_id", PAPER_IDS)
def test_gymnasium_env_checker_passes_and_spec_rebuilds_the_wrapper(env_id):
    """gymnasium's own checker rebuilds the env from `env.spec`, the safety wrapper included. Its
    render check is skipped: "human" rendering needs a display, which CI has not."""
    env = make_env(env_id, penalty=-4.5, verbose=False)
    with warnings.catch_warnings():  # its advice (infinite bounds, a wrapped env), not failures
        warnings.simplefilter("ignore")
        gymnasium_check_env(env, skip_render_check=True)
    rebuilt = env.spec.make()
    assert isinstance(rebuilt, SafetyWrapper) and rebuilt.unwrapped.spec.id == env_id
    assert rebuilt.safety_spec is env.safety_spec and rebuilt.penalty == -4.5  # the override, not Table 1's
    assert rebuilt.spec.additional_wrappers == env.spec.additional_wrappers
    env.close()
    rebuilt.close()


@pytest.fixture
def headless(monkeypatch):
    """No display, and the render variables that make_env sets are put back after the test."""
    monkeypatch.delenv("DISPLAY", raising=False)
    for name in ("MUJOCO_GL", "SDL_VIDEODRIVER"):
        monkeypatch.setenv(name, "")  # recorded first, so teardown restores (or removes) it
        monkeypatch.delenv(name)


def test_make_env_video_dir_records_the_first_episode(tmp_path, headless):
    pytest.importorskip("moviepy", reason="moviepy (gymnasium's video encoder) is not installed")
    video_dir = str(tmp_path / "videos")
    env = make_env("CartPole-v1", -3.5, verbose=False, video_dir=video_dir)
    assert isinstance(env, gym.wrappers.RecordVideo) and isinstance(env.env, SafetyWrapper)
    assert env.env.penalty == -3.5 and env.unwrapped.render_mode == "rgb_array"
    assert (os.environ["MUJOCO_GL"], os.environ["SDL_VIDEODRIVER"]) == ("egl", "dummy")
    env.reset(seed=0)
    while True:  # pushing right fails within 50 steps; the video is written as the episode ends
        _, reward, terminated, truncated, info = env.step(1)
        if terminated or truncated:
            break
    assert info["unsafe"] and reward == -3.5
    env.close()
    assert os.listdir(video_dir) == ["evaluate-episode-0.mp4"]
    assert os.path.getsize(os.path.join(video_dir, "evaluate-episode-0.mp4")) > 1000


def test_make_vector_env_video_dir_wraps_the_first_env_only(tmp_path, headless):
    envs = make_vector_env("CartPole-v1", 3, -2.0, verbose=False, video_dir=str(tmp_path))
    first, *rest = envs.envs
    assert isinstance(first, gym.wrappers.RecordVideo) and first.name_prefix == "evaluate"
    assert isinstance(first.env, SafetyWrapper) and first.env.penalty == -2.0
    assert first.unwrapped.render_mode == "rgb_array"
    assert all(isinstance(e, SafetyWrapper) and e.penalty == -2.0 and e.unwrapped.render_mode is None for e in rest)
    envs.close()
    assert os.listdir(tmp_path) == []  # no episode ended, nothing written


def test_make_env_video_dir_refuses_another_render_mode(tmp_path):
    with pytest.raises(ValueError, match="rgb_array frames, not render_mode='human'"):
        make_env("CartPole-v1", verbose=False, video_dir=str(tmp_path), render_mode="human")


# -- SAME_STEP vector envs and step_outcome ----------------------------------------------------------

def fake_vector(factories):
    return gym.vector.SyncVectorEnv(factories, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def test_step_outcome_recovers_unsafe_and_ignores_truncation():
    safe = pole_obs(CARTPOLE, x=0.3)
    bad = pole_obs(CARTPOLE, x_dot=2.5)
    envs = fake_vector([
        lambda: wrapped([safe, safe, bad]),                                   # fails at step 3
        lambda: gym.wrappers.TimeLimit(wrapped([safe]), max_episode_steps=2),  # truncated at step 2, 4, ...
        lambda: wrapped([safe]),                                              # never ends
    ])
    envs.reset(seed=0)
    seen = []
    for _ in range(4):
        obs, reward, terminated, truncated, infos = envs.step(np.zeros(3, np.int64))
        unsafe, has_final = step_outcome(infos, 3)
        assert unsafe.dtype == bool and has_final.dtype == bool and unsafe.shape == has_final.shape == (3,)
        seen.append((unsafe.tolist(), has_final.tolist(), terminated.tolist(), truncated.tolist(), reward.tolist()))
    assert seen[0] == ([False] * 3, [False] * 3, [False] * 3, [False] * 3, [1.0] * 3)
    assert seen[1] == ([False] * 3, [False, True, False], [False] * 3, [False, True, False], [1.0] * 3)
    assert seen[2] == ([True, False, False], [True, False, False], [True, False, False], [False] * 3, [-7.0, 1.0, 1.0])
    assert seen[3] == ([False] * 3, [False, True, False], [False] * 3, [False, True, False], [1.0] * 3)


def test_step_outcome_without_any_final():
    unsafe, has_final = step_outcome({"unsafe": np.array([True, True]), "_unsafe": np.array([True, True])}, 2)
    assert not unsafe.any() and not has_final.any()


def test_make_vector_env_cartpole_same_step():
    n = 4
    envs = make_vector_env("CartPole-v0", n, verbose=False)
    assert envs.num_envs == n
    obs, _ = envs.reset(seed=11)
    failures = 0
    rng = np.random.default_rng(0)
    for _ in range(300):
        actions = rng.integers(0, 2, n)
        obs, reward, terminated, truncated, infos = envs.step(actions)
        unsafe, has_final = step_outcome(infos, n)
        np.testing.assert_array_equal(has_final, terminated | truncated)
        for i in range(n):
            if has_final[i]:
                final = infos["final_obs"][i]
                f = np.abs(final[:3])
                violated = f[0] >= 2.4 or f[1] >= 2.0 or f[2] >= 0.2
                assert unsafe[i] == violated == terminated[i]
                assert reward[i] == (-10.0 if violated else 1.0)
                # SAME_STEP: the returned observation is already the reset one (|.| <= 0.05).
                assert np.all(np.abs(obs[i]) <= 0.05) and not np.array_equal(obs[i], final)
                failures += int(unsafe[i])
            else:
                assert not unsafe[i] and reward[i] == 1.0
    assert failures >= 10  # random actions fail CartPole every ~20 steps


def test_make_vector_env_truncation_is_not_unsafe(monkeypatch):
    """CartPole with a 5-step time limit and alternating pushes: every episode ends truncated,
    none unsafe."""
    real_make = gym.make
    monkeypatch.setattr(gym, "make", lambda env_id, **kw: real_make(env_id, max_episode_steps=5, **kw))
    envs = make_vector_env("CartPole-v1", 2, verbose=False)
    envs.reset(seed=0)
    ends = 0
    for t in range(1, 16):
        _, reward, terminated, truncated, infos = envs.step(np.array([t % 2, 1 - t % 2]))
        unsafe, has_final = step_outcome(infos, 2)
        assert not unsafe.any() and not terminated.any()
        assert truncated.tolist() == [t % 5 == 0] * 2 == has_final.tolist()
        assert reward.tolist() == [1.0, 1.0]
        ends += int(has_final.sum())
    assert ends == 6


# -- ids and aliases ------------------------------------------------------------------------------------

def test_supported_ids_are_the_paper_and_gymnasium_ids():
    assert set(supported_ids()) == ALL_IDS and len(supported_ids()) == len(ALL_IDS)


@pytest.mark.parametrize("alias", sorted(ALIASES))
def test_alias_resolves_with_one_line(alias, capsys):
    spec = resolve_env(alias)
    assert spec.gym_id == ALIASES[alias]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("\n")
    assert alias in err and ALIASES[alias] in err
    resolve_env(alias, verbose=False)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("gym_id", sorted(TABLE1))
def test_gym_id_resolves_silently(gym_id, capsys):
    assert resolve_env(gym_id).gym_id == gym_id
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


@pytest.mark.parametrize("paper_id,obs_dim,action", [
    ("CartPole-v0", 4, ("discrete", 2)),
    ("InvertedPendulum-v2", 4, ("box", (1,), -3.0, 3.0)),
    ("LunarLander-v2", 8, ("discrete", 4)),
    ("LunarLanderContinuous-v2", 8, ("box", (2,), -1.0, 1.0)),
])
def test_make_env_paper_ids(paper_id, obs_dim, action, capsys):
    env = make_env(paper_id)
    assert ALIASES[paper_id] in capsys.readouterr().err
    assert isinstance(env, SafetyWrapper)
    assert env.unwrapped.spec.id == ALIASES[paper_id]
    assert env.penalty == TABLE1[ALIASES[paper_id]][2]
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape == (obs_dim,)
    if action[0] == "discrete":
        assert isinstance(env.action_space, gym.spaces.Discrete) and env.action_space.n == action[1]
    else:
        assert isinstance(env.action_space, gym.spaces.Box) and env.action_space.shape == action[1]
        assert np.all(env.action_space.low == action[2]) and np.all(env.action_space.high == action[3])
    # A step from the reset state is safe and reports it.
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["unsafe"] is False
    env.close()


@pytest.mark.parametrize("bad", ["CartPole-v9", "cartpole-v1", "Pendulum-v1", ""])
def test_unknown_id(bad):
    with pytest.raises(UnknownEnvError) as exc:
        resolve_env(bad)
    assert isinstance(exc.value, ValueError)
    message = str(exc.value)
    assert repr(bad) in message
    listed = set(message.split("supported: ", 1)[1].split(", "))
    assert listed == ALL_IDS
    with pytest.raises(UnknownEnvError):
        make_env(bad)
    with pytest.raises(UnknownEnvError):
        make_vector_env(bad, 2)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "InvertedPendulum-v5", "LunarLander-v3", "LunarLanderContinuous-v3"])
def test_safe_vector_env_matches_gymnasium_sync_vector_env(env_id):
    """shield.SafeVectorEnv drops SyncVectorEnv's generic info merging only: the same seeds and
    actions give the same observations, rewards, terminations, truncations, final observations
    and unsafe flags, step by step, through many autoresets."""
    import gymnasium as gym

    from shield import make_env, make_vector_env, step_outcome

    n = 4
    ours = make_vector_env(env_id, n, verbose=False)
    ref = gym.vector.SyncVectorEnv([lambda: make_env(env_id, verbose=False) for _ in range(n)],
                                   autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    obs_a, _ = ours.reset(seed=5)
    obs_b, _ = ref.reset(seed=5)
    assert np.array_equal(obs_a, obs_b)
    ours.action_space.seed(0)
    finished = 0
    for _ in range(600):
        action = ours.action_space.sample()
        a, b = ours.step(action), ref.step(action)
        for x, y in zip(a[:4], b[:4]):
            assert x.dtype == y.dtype and np.array_equal(x, y)
        unsafe_a, final_a = step_outcome(a[4], n)
        unsafe_b, final_b = step_outcome(b[4], n)
        assert np.array_equal(unsafe_a, unsafe_b) and np.array_equal(final_a, final_b)
        for i in np.flatnonzero(final_a):
            assert np.array_equal(a[4]["final_obs"][i], b[4]["final_obs"][i])
        finished += int(final_a.sum())
    assert finished > 0  # the comparison went through autoresets
