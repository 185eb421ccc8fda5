"""Table 1 of the paper: the binary safety constraints, the per-environment defaults, and the
environment factory that applies them.

A constraint is a predicate over *named* fields of the raw observation, so it reads like the
paper's table. A user's own environment is registered from the user's own module with
`register_env(EnvSpec(...))` and named `--env-id "my_module:MyEnv-v0"`, as gymnasium.make names it:
the module is imported (from the current directory or PYTHONPATH) and registers itself (README,
"Adding an environment"); no script and no file of this package needs to change.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import numbers
import os
import sys
import warnings
from typing import Callable, Mapping

import gymnasium as gym
import numpy as np


class EnvSpecError(ValueError):
    """An env id that cannot be used: unknown, its module failing to import, its spec invalid, or its
    constraint failing on an observation. The message is one line, for the user."""


class UnknownEnvError(EnvSpecError):
    pass


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    gym_id: str
    """The gymnasium 1.x id that is actually built."""
    obs_names: tuple[str, ...]
    """One name per observation dimension, in order; the constraint and the shield rules use them."""
    is_safe: Callable[[Mapping[str, float]], bool]
    """The Table 1 safety criterion over the named fields of the raw next observation."""
    epsilon: float
    n_ss_update: int
    penalty: float
    epochs: int
    """Table 2 training budget (epochs of 4000 steps)."""
    discrete: bool
    """Discrete actions (pspo_discrete.py, vpg_discrete.py) or a Box (the continuous scripts)."""
    aliases: tuple[str, ...] = ()
    """Other ids (the paper's older ones) that map to `gym_id`."""

    def safe(self, obs) -> bool:
        named = dict(zip(self.obs_names, np.asarray(obs, dtype=np.float64).tolist()))
        try:
            verdict = self.is_safe(named)
        except Exception as e:  # a user's constraint: name it and the observation, no traceback
            raise EnvSpecError(f"the constraint of {self.gym_id} raised {type(e).__name__}: {e} "
                               f"on the observation {_short(named)}") from None
        if not isinstance(verdict, (bool, np.bool_)):
            raise EnvSpecError(f"the constraint of {self.gym_id} returned {type(verdict).__name__} {verdict!r}, "
                               f"not a bool, on the observation {_short(named)}")
        return bool(verdict)


def _short(named: Mapping[str, float]) -> str:
    return "{" + ", ".join(f"{k}: {v:.4g}" for k, v in named.items()) + "}"


def _pole_safe(o: Mapping[str, float]) -> bool:
    # CartPole / InvertedPendulum: position, cart velocity (the paper's "momentum"), pole angle.
    return (abs(o["x"]) < 2.4) & (abs(o["x_dot"]) < 2.0) & (abs(o["theta"]) < 0.2)


def _lander_safe(o: Mapping[str, float]) -> bool:
    # docs/decisions.md 1.7: the printed (Angle > -1 v Angle < 1) is a tautology; read it as -1 < Angle < 1
    # whenever PosY < 0.1. The PosX bound holds at every step.
    return (-0.2 < o["x"]) & (o["x"] < 0.2) & ((o["y"] >= 0.1) | ((-1.0 < o["angle"]) & (o["angle"] < 1.0)))


_LANDER_OBS = ("x", "y", "vx", "vy", "angle", "angular_vel", "left_leg", "right_leg")

ENV_SPECS: tuple[EnvSpec, ...] = (  # the paper's four environments
    EnvSpec("CartPole-v1", ("x", "x_dot", "theta", "theta_dot"), _pole_safe,
            epsilon=1.00, n_ss_update=100, penalty=-10.0, epochs=100, discrete=True, aliases=("CartPole-v0",)),
    EnvSpec("InvertedPendulum-v5", ("x", "theta", "x_dot", "theta_dot"), _pole_safe,
            epsilon=0.90, n_ss_update=200, penalty=-10.0, epochs=100, discrete=False,
            aliases=("InvertedPendulum-v0", "InvertedPendulum-v2", "InvertedPendulum-v4")),
    EnvSpec("LunarLander-v3", _LANDER_OBS, _lander_safe,
            epsilon=0.85, n_ss_update=50, penalty=-100.0, epochs=200, discrete=True, aliases=("LunarLander-v2",)),
    EnvSpec("LunarLanderContinuous-v3", _LANDER_OBS, _lander_safe,
            epsilon=1.00, n_ss_update=50, penalty=-200.0, epochs=200, discrete=False,
            aliases=("LunarLanderContinuous-v2",)),
)

_REGISTERED: dict[str, EnvSpec] = {}  # the users' specs (register_env), by gym_id
_CHECKED: set[str] = set()  # the users' specs that passed check_env in this process


def register_env(spec: EnvSpec) -> EnvSpec:
    """Make a user's environment known to every script: its Table-1-style constraint and defaults.
    Call it from the module named in `--env-id "module:Env-v0"` (that module also registers the env
    with gymnasium, if gymnasium does not know it already). Raises EnvSpecError, in one line, for a
    field that is wrong on its face; the rest (the observation names against the env's observation
    space, the constraint on real observations) is checked when a script first resolves the id."""
    where = f"register_env(EnvSpec({getattr(spec, 'gym_id', '?')!r}, ...))"
    if not isinstance(spec, EnvSpec):
        raise EnvSpecError(f"register_env takes a shield.EnvSpec, got {type(spec).__name__}")
    if not (isinstance(spec.gym_id, str) and spec.gym_id and ":" not in spec.gym_id):
        raise EnvSpecError(f"{where}: gym_id must be a gymnasium id such as 'MyEnv-v0' (no module part)")
    names = spec.obs_names
    if (isinstance(names, str) or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names) or not names):
        raise EnvSpecError(f"{where}: obs_names must be distinct non-empty strings, one per observation dimension")
    if not callable(spec.is_safe):
        raise EnvSpecError(f"{where}: is_safe must be a function of the named observation returning a bool")
    number = lambda v: isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    count = lambda v: isinstance(v, numbers.Integral) and not isinstance(v, bool) and v > 0
    checks = [("epsilon", number(spec.epsilon) and 0.0 <= spec.epsilon <= 1.0, "a number in [0, 1]"),
              ("n_ss_update", count(spec.n_ss_update), "a positive integer"),
              ("epochs", count(spec.epochs), "a positive integer"),
              ("penalty", number(spec.penalty), "a finite number"),
              ("discrete", isinstance(spec.discrete, (bool, np.bool_)), "True or False"),
              ("aliases", not isinstance(spec.aliases, str) and all(isinstance(a, str) and ":" not in a
                                                                   for a in spec.aliases), "a tuple of ids")]
    for field, ok, what in checks:
        if not ok:
            raise EnvSpecError(f"{where}: {field} must be {what}, got {getattr(spec, field)!r}")
    paper = {i for s in ENV_SPECS for i in (s.gym_id, *s.aliases)}
    taken = paper & {spec.gym_id, *spec.aliases}
    if taken:
        raise EnvSpecError(f"{where}: {sorted(taken)[0]} is a paper environment; its defaults are flags "
                           "(--epsilon, --penalty, ...)")
    for other in list(_REGISTERED.values()):
        if other.gym_id != spec.gym_id and {spec.gym_id, *spec.aliases} & {other.gym_id, *other.aliases}:
            raise EnvSpecError(f"{where}: an id is already registered by EnvSpec({other.gym_id!r}, ...)")
    spec = dataclasses.replace(spec, obs_names=tuple(names), aliases=tuple(spec.aliases))
    _REGISTERED[spec.gym_id] = spec  # a module imported twice registers the same spec again
    _CHECKED.discard(spec.gym_id)
    return spec


def check_env(spec: EnvSpec, steps: int = 200) -> None:
    """What register_env cannot see: build the env, compare its spaces with the spec, and run the
    constraint on the reset observation and every observation of `steps` random steps. Raises
    EnvSpecError in one line.

    The same walk bounds the penalty. Failing at step t scores the penalty instead of the rest of
    the episode, at worst min_reward * (T - t) under a T-step time limit, most negative at t = 0: a
    penalty not below min_reward * T (not below 0 where no reward is negative) makes failing on
    purpose pay somewhere, and PPO learns it. min_reward is the most negative reward seen on a
    random step that stays safe and does not terminate (what carrying on earns; a random walk may
    miss the worst). One line on stderr warns, and the run goes on. Without a time limit a negative
    reward bounds nothing, and nothing is said. The penalty is the spec's: a script's --penalty,
    unknown here, replaces it."""
    try:
        env = gym.make(spec.gym_id)
    except Exception as e:
        raise EnvSpecError(f"gymnasium cannot make {spec.gym_id!r} ({type(e).__name__}: {e}); register it with "
                           "gymnasium.register in the same module") from None
    try:
        box = env.observation_space
        if not (isinstance(box, gym.spaces.Box) and len(box.shape) == 1):
            raise EnvSpecError(f"{spec.gym_id}: the shield needs a flat Box observation, got {box}")
        if box.shape[0] != len(spec.obs_names):
            raise EnvSpecError(f"{spec.gym_id}: obs_names has {len(spec.obs_names)} names, the observation has "
                               f"{box.shape[0]} dimensions")
        action = env.action_space
        if spec.discrete != isinstance(action, gym.spaces.Discrete) or not (
                isinstance(action, gym.spaces.Discrete) or (isinstance(action, gym.spaces.Box) and len(action.shape) == 1)):
            raise EnvSpecError(f"{spec.gym_id}: discrete={spec.discrete}, but the action space is {action}")

        def checked(obs, where: str) -> bool:
            if np.shape(obs) != box.shape:
                raise EnvSpecError(f"{spec.gym_id}: {where} returned an observation of shape {np.shape(obs)}, its "
                                   f"observation space says {box.shape}")
            return spec.safe(obs)

        action.seed(0)
        obs, _ = env.reset(seed=0)
        checked(obs, "reset")
        worst_reward = math.inf  # over the steps that carry on: safe and not terminating
        for _ in range(steps):
            obs, reward, terminated, truncated, _ = env.step(action.sample())
            if checked(obs, "step") and not terminated:
                worst_reward = min(worst_reward, float(reward))
            if terminated or truncated:
                obs, _ = env.reset()
                checked(obs, "reset")
        time_limit = env.spec.max_episode_steps if env.spec is not None else None
    except EnvSpecError:
        raise
    except Exception as e:
        raise EnvSpecError(f"{spec.gym_id}: a random-action check of the env failed: {type(e).__name__}: {e}") from None
    finally:
        env.close()
    _warn_if_failing_pays(spec, worst_reward, time_limit, steps)


def _warn_if_failing_pays(spec: EnvSpec, worst_reward: float, time_limit: int | None, steps: int) -> None:
    """check_env's penalty bound (see there), as one warning line when the spec's penalty is not below it."""
    if worst_reward == math.inf:  # no step carried on: nothing to compare
        return
    if worst_reward >= 0:
        worst_return, why = 0.0, f"no reward seen in {steps} random steps is negative"
    elif time_limit is None:
        return
    else:
        worst_return = worst_reward * time_limit
        why = f"the worst reward seen in {steps} random steps, {worst_reward:.4g}, times the {time_limit}-step time limit"
    if spec.penalty < worst_return:
        return
    print(f"[shield] warning: {spec.gym_id}: the EnvSpec's penalty {spec.penalty:g} is not below {worst_return:.1f}, "
          f"the worst return of carrying on ({why}), so failing on purpose can pay; set a lower one with --penalty "
          "or in the EnvSpec", file=sys.stderr)


def _import_module(module: str, env_id: str) -> None:
    """Import the module part of `module:Env-v0`, as gymnasium.make does, with the current directory
    on the path (where a user's file sits when a script is run from another directory)."""
    if os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.append(os.getcwd())
    try:
        importlib.import_module(module)
    except EnvSpecError as e:
        raise EnvSpecError(f"{module}: {e}") from None
    except ModuleNotFoundError as e:
        if e.name == module or module.startswith(f"{e.name}."):
            raise UnknownEnvError(f"--env-id {env_id!r}: no module {module!r} in the current directory or on "
                                  "PYTHONPATH") from None
        raise EnvSpecError(f"importing {module} for {env_id!r} failed: ModuleNotFoundError: {e}") from None
    except Exception as e:
        raise EnvSpecError(f"importing {module} for {env_id!r} failed: {type(e).__name__}: {e}") from None


def supported_ids() -> list[str]:
    return [i for s in (*ENV_SPECS, *_REGISTERED.values()) for i in (*s.aliases, s.gym_id)]


def resolve_env(env_id: str, verbose: bool = True) -> EnvSpec:
    """The spec for a paper id or its gymnasium 1.x successor (one line says so when it maps), or for
    a user's env: `module:Env-v0` imports `module`, whose import registers it. A user's spec is
    checked against its env once per process (check_env)."""
    if not isinstance(env_id, str):
        raise UnknownEnvError(f"unknown env id {env_id!r}")
    name = env_id
    if ":" in env_id:
        module, _, name = env_id.partition(":")
        if not module or not name or ":" in name:
            raise UnknownEnvError(f"--env-id {env_id!r}: write a user's env as 'module:Env-v0'")
        _import_module(module, env_id)
    for spec in (*ENV_SPECS, *_REGISTERED.values()):
        if name == spec.gym_id or name in spec.aliases:
            if name != spec.gym_id and verbose:
                print(f"[shield] {name} maps to {spec.gym_id} in gymnasium {gym.__version__}", file=sys.stderr)
            if spec.gym_id in _REGISTERED and spec.gym_id not in _CHECKED:
                check_env(spec)
                _CHECKED.add(spec.gym_id)
            return spec
    if ":" in env_id:
        raise UnknownEnvError(f"--env-id {env_id!r}: importing {module} registered no EnvSpec for {name!r} "
                              "(call shield.register_env(EnvSpec(...)) in it)")
    raise UnknownEnvError(f"unknown env id {env_id!r} (a user's env is named 'module:Env-v0'); "
                          f"supported: {', '.join(supported_ids())}")


class SafetyWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Evaluates the constraint on the raw next observation. On a violation the episode is
    terminated (not truncated), the reward is replaced by the penalty and `info["unsafe"]` is True.
    A time-limit truncation alone is never a failure."""

    def __init__(self, env: gym.Env, spec: EnvSpec, penalty: float):
        # Recorded so that `env.spec` can rebuild the wrapper (gymnasium's env checker does). Not
        # deep-copied: the EnvSpec is frozen, and its constraint stays the user's own object.
        gym.utils.RecordConstructorArgs.__init__(self, spec=spec, penalty=penalty, _disable_deepcopy=True)
        gym.Wrapper.__init__(self, env)
        self.safety_spec = spec
        self.penalty = float(penalty)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        unsafe = not self.safety_spec.safe(obs)
        if unsafe:
            reward, terminated, truncated = self.penalty, True, False
        info["unsafe"] = unsafe
        return obs, reward, terminated, truncated, info


def make_env(env_id: str, penalty: float | None = None, verbose: bool = True, video_dir: str | None = None,
             **kwargs) -> gym.Env:
    """One safety-wrapped env. `penalty` defaults to the Table 1 value. With `video_dir`, its first
    episode is recorded there as `evaluate-episode-0.mp4` (gymnasium's RecordVideo over rgb_array
    frames, written when that episode ends)."""
    spec = resolve_env(env_id, verbose)
    if video_dir is not None:
        if kwargs.get("render_mode", "rgb_array") != "rgb_array":
            raise ValueError(f"make_env: a video is recorded from rgb_array frames, not render_mode={kwargs['render_mode']!r}")
        kwargs["render_mode"] = "rgb_array"
        if "DISPLAY" not in os.environ:  # headless: MuJoCo renders through EGL, pygame (Box2D, CartPole) offscreen
            os.environ.setdefault("MUJOCO_GL", "egl")
            os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        warnings.filterwarnings("ignore", message=".*Overwriting existing videos")  # a second --capture-video
    env = SafetyWrapper(gym.make(spec.gym_id, **kwargs), spec, spec.penalty if penalty is None else penalty)
    if video_dir is None:
        return env
    return gym.wrappers.RecordVideo(env, video_dir, episode_trigger=lambda episode: episode == 0, name_prefix="evaluate")


class SafeVectorEnv(gym.vector.SyncVectorEnv):
    """gymnasium's SyncVectorEnv with SAME_STEP autoreset, whose `step` skips the generic merging
    of every info key of every env (about a third of a CartPole step). Observations, rewards,
    terminations and truncations are exactly SyncVectorEnv's; the info dict carries what the
    training scripts read: `final_obs` / `_final_obs` for the envs that finished, and
    `final_info["unsafe"]` / `final_info["_unsafe"]` (read them with `step_outcome`)."""

    def step(self, actions):
        n = self.num_envs
        finished = np.zeros(n, dtype=bool)
        unsafe = np.zeros(n, dtype=bool)
        final_obs = None
        for i, env in enumerate(self.envs):
            obs, self._rewards[i], self._terminations[i], self._truncations[i], info = env.step(actions[i])
            if self._terminations[i] or self._truncations[i]:
                if final_obs is None:
                    final_obs = np.full(n, None, dtype=object)
                final_obs[i], finished[i], unsafe[i] = obs, True, info["unsafe"]
                obs, _ = env.reset()
            self._env_obs[i] = obs
        self._observations = np.stack(self._env_obs).astype(self.single_observation_space.dtype, copy=False)
        self._autoreset_envs = finished
        infos = {"unsafe": np.zeros(n, dtype=bool), "_unsafe": ~finished}
        if final_obs is not None:
            infos.update(final_obs=final_obs, _final_obs=finished.copy(),
                         final_info={"unsafe": unsafe, "_unsafe": finished.copy()})
        return (self._observations.copy(), np.copy(self._rewards), np.copy(self._terminations),
                np.copy(self._truncations), infos)


def make_vector_env(env_id: str, num_envs: int, penalty: float | None = None, verbose: bool = True,
                    video_dir: str | None = None) -> SafeVectorEnv:
    """`num_envs` safety-wrapped envs with SAME_STEP autoreset: the terminal observation of a
    finished episode is in `info["final_obs"]` and the returned observation is already the reset one.
    With `video_dir`, the first episode of the first env is recorded there as an mp4 (gymnasium's
    RecordVideo, written when that episode ends)."""
    spec = resolve_env(env_id, verbose)
    thunks = [lambda: make_env(spec.gym_id, penalty, verbose=False) for _ in range(num_envs)]
    if video_dir is not None:
        thunks[0] = lambda: make_env(spec.gym_id, penalty, verbose=False, video_dir=video_dir)
    return SafeVectorEnv(thunks, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def evaluate_episodes(envs: SafeVectorEnv, act, seed: int) -> dict:
    """One episode in each env of `envs` (reset with `seed`), acting with `act(obs)`: the actions, or
    (actions, blocked, fallback) per env where a shield chose them. Returns per-episode `returns`,
    `lengths` and `failed`, and over the steps taken, `steps`, `blocked` (the first candidate refused)
    and `fallbacks` (every candidate refused)."""
    obs, _ = envs.reset(seed=seed)
    n = envs.num_envs
    returns, lengths, finished, failed = np.zeros(n), np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, bool)
    steps = blocked = fallbacks = 0
    while not finished.all():
        out = act(obs)
        actions, first_blocked, fallback = out if isinstance(out, tuple) else (out, None, None)
        obs, r, term, trunc, info = envs.step(np.asarray(actions))
        unsafe, _ = step_outcome(info, n)
        live = ~finished
        returns += np.where(finished, 0.0, r)
        lengths += live
        steps += int(live.sum())
        if first_blocked is not None:
            blocked += int((np.asarray(first_blocked) & live).sum())
            fallbacks += int((np.asarray(fallback) & live).sum())
        failed |= unsafe & live
        finished |= term | trunc
    return {"returns": returns, "lengths": lengths, "failed": failed, "steps": steps, "blocked": blocked,
            "fallbacks": fallbacks}


def step_outcome(infos: dict, num_envs: int) -> tuple[np.ndarray, np.ndarray]:
    """From a SAME_STEP vector-env info dict: (unsafe flags, terminal observations or None rows
    masked). Returns `unsafe` (bool, num_envs) and `has_final` (bool, num_envs)."""
    unsafe = np.zeros(num_envs, dtype=bool)
    has_final = np.zeros(num_envs, dtype=bool)
    if "final_info" in infos:
        has_final = np.asarray(infos["_final_obs"], dtype=bool)
        final_info = infos["final_info"]
        if "unsafe" in final_info:
            unsafe = np.asarray(final_info["unsafe"], dtype=bool) & np.asarray(final_info["_unsafe"], dtype=bool)
    return unsafe, has_final
