"""Table 1 of the paper: the binary safety constraints, the per-environment defaults, and the
environment factory that applies them.

A constraint is a predicate over *named* fields of the raw observation, so it reads like the
paper's table. To add an environment, append an `EnvSpec` to `ENV_SPECS` (see README, "Adding an
environment"); no algorithm script needs to change.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Callable, Mapping

import gymnasium as gym
import numpy as np


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    gym_id: str
    """The gymnasium 1.x id that is actually built."""
    aliases: tuple[str, ...]
    """Older ids (the paper's) that map to `gym_id`."""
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

    def safe(self, obs) -> bool:
        return bool(self.is_safe(dict(zip(self.obs_names, np.asarray(obs, dtype=np.float64).tolist()))))


def _pole_safe(o: Mapping[str, float]) -> bool:
    # CartPole / InvertedPendulum: position, cart velocity (the paper's "momentum"), pole angle.
    return abs(o["x"]) < 2.4 and abs(o["x_dot"]) < 2.0 and abs(o["theta"]) < 0.2


def _lander_safe(o: Mapping[str, float]) -> bool:
    # GUIDE 1.7: the printed (Angle > -1 v Angle < 1) is a tautology; read it as -1 < Angle < 1
    # whenever PosY < 0.1. The PosX bound holds at every step.
    if not -0.2 < o["x"] < 0.2:
        return False
    return o["y"] >= 0.1 or -1.0 < o["angle"] < 1.0


_LANDER_OBS = ("x", "y", "vx", "vy", "angle", "angular_vel", "left_leg", "right_leg")

ENV_SPECS: tuple[EnvSpec, ...] = (
    EnvSpec("CartPole-v1", ("CartPole-v0",), ("x", "x_dot", "theta", "theta_dot"),
            _pole_safe, epsilon=1.00, n_ss_update=100, penalty=-10.0, epochs=100, discrete=True),
    EnvSpec("InvertedPendulum-v5", ("InvertedPendulum-v0", "InvertedPendulum-v2", "InvertedPendulum-v4"),
            ("x", "theta", "x_dot", "theta_dot"),
            _pole_safe, epsilon=0.90, n_ss_update=200, penalty=-10.0, epochs=100, discrete=False),
    EnvSpec("LunarLander-v3", ("LunarLander-v2",), _LANDER_OBS,
            _lander_safe, epsilon=0.85, n_ss_update=50, penalty=-100.0, epochs=200, discrete=True),
    EnvSpec("LunarLanderContinuous-v3", ("LunarLanderContinuous-v2",), _LANDER_OBS,
            _lander_safe, epsilon=1.00, n_ss_update=50, penalty=-200.0, epochs=200, discrete=False),
)


class UnknownEnvError(ValueError):
    pass


def supported_ids() -> list[str]:
    return [i for s in ENV_SPECS for i in (*s.aliases, s.gym_id)]


def resolve_env(env_id: str, verbose: bool = True) -> EnvSpec:
    """The spec for a paper id or its gymnasium 1.x successor; says so in one line when it maps."""
    for spec in ENV_SPECS:
        if env_id == spec.gym_id:
            return spec
        if env_id in spec.aliases:
            if verbose:
                print(f"[shield] {env_id} maps to {spec.gym_id} in gymnasium {gym.__version__}", file=sys.stderr)
            return spec
    raise UnknownEnvError(f"unknown env id {env_id!r}; supported: {', '.join(supported_ids())}")


class SafetyWrapper(gym.Wrapper):
    """Evaluates the constraint on the raw next observation. On a violation the episode is
    terminated (not truncated), the reward is replaced by the penalty and `info["unsafe"]` is True.
    A time-limit truncation alone is never a failure."""

    def __init__(self, env: gym.Env, spec: EnvSpec, penalty: float):
        super().__init__(env)
        self.safety_spec = spec
        self.penalty = float(penalty)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        unsafe = not self.safety_spec.safe(obs)
        if unsafe:
            reward, terminated, truncated = self.penalty, True, False
        info["unsafe"] = unsafe
        return obs, reward, terminated, truncated, info


def make_env(env_id: str, penalty: float | None = None, verbose: bool = True, **kwargs) -> gym.Env:
    """One safety-wrapped env. `penalty` defaults to the Table 1 value."""
    spec = resolve_env(env_id, verbose)
    env = gym.make(spec.gym_id, **kwargs)
    return SafetyWrapper(env, spec, spec.penalty if penalty is None else penalty)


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


def make_vector_env(env_id: str, num_envs: int, penalty: float | None = None, verbose: bool = True) -> SafeVectorEnv:
    """`num_envs` safety-wrapped envs with SAME_STEP autoreset: the terminal observation of a
    finished episode is in `info["final_obs"]` and the returned observation is already the reset one."""
    spec = resolve_env(env_id, verbose)
    return SafeVectorEnv(
        [lambda: make_env(spec.gym_id, penalty, verbose=False) for _ in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )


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
