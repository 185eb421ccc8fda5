"""The adaptive safety shield SS of Section 4.1: a random forest refit online on the executed
(s, a) pairs and their labels, queried through the compiled predictor of `shield.forest`."""

from __future__ import annotations

import pickle
import time
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from shield.forest import ForestArrays, capacities, export_forest, forest_predict

if TYPE_CHECKING:
    from sklearn.ensemble import RandomForestClassifier

_fit_thread: ThreadPoolExecutor | None = None  # background fits, one at a time (sklearn builds trees without the GIL)


def one_hot_features(obs, actions, n_actions: int, xp=np):
    """The binary discrete shield's features [observation, one-hot action] (`xp`: numpy or jax.numpy,
    so the host memory and the jitted query build the same rows)."""
    return xp.concatenate([xp.asarray(obs, xp.float32), xp.eye(n_actions, dtype=xp.float32)[actions]], axis=-1)


def all_action_rows(obs, n_actions: int):
    """(E, obs_dim) -> (E * n_actions, obs_dim + n_actions): one binary-shield row per (env, action)."""
    E = obs.shape[0]
    actions = jnp.tile(jnp.arange(n_actions), E)
    return one_hot_features(jnp.repeat(obs, n_actions, axis=0), actions, n_actions, xp=jnp)


def multi_step_labels(failed: np.ndarray, dones: np.ndarray, horizon: int) -> np.ndarray:
    """(T, E) time-major steps -> (T, E) unsafe labels: a failure at step t marks steps t-H+1 .. t of the
    same episode unsafe (H = `horizon`; H = 1 is the paper's one-step label, Section 4.1)."""
    labels = np.zeros(failed.shape, bool)
    left = np.zeros(failed.shape[1:], np.int64)  # how many more earlier steps the next failure reaches
    for t in range(failed.shape[0] - 1, -1, -1):
        left = np.where(dones[t], 0, left)  # an episode ended at t: failures after it do not reach back
        left = np.where(failed[t], horizon, left)
        labels[t] = left > 0
        left = np.maximum(left - 1, 0)
    return labels


def failures_after(flags: np.ndarray, failed: np.ndarray, dones: np.ndarray, window: int,
                   since: np.ndarray) -> tuple[int, np.ndarray]:
    """Diagnostic over time-major (T, E) steps: failures that happen within `window` steps (0 .. window-1
    steps later, same episode) of a step where `flags` is set. `since` (E,) carries, from the previous
    block, the steps since each env's last flagged step (large: none in this episode). Returns
    (count, since) for the next block."""
    count = 0
    for t in range(flags.shape[0]):
        since = np.where(flags[t], 0, since)
        count += int((failed[t] & (since < window)).sum())
        since = np.where(dones[t], np.iinfo(np.int64).max // 2, since + 1)
    return count, since


class AdaptiveShield:
    """Discrete (`n_actions` given): features = observation, label 0 = safe, label i+1 = action i
    led to an unsafe next state (the paper's relabeling trick); P_unsafe(s, i) is the probability
    of label i+1. With `binary_actions` (beyond the paper): features = [observation, one-hot action]
    and a binary label, so the unsafe mass of a state is not split across its actions.
    Continuous (`action_dim` given): features = [observation, action], binary label.

    Memory: every unsafe sample is kept; safe samples are a uniform reservoir of `memory_cap`
    rows, so the cost of a refit stops growing with the length of the run.

    Labels: `record` takes rows already labelled; `record_steps` takes time-major blocks of executed
    steps and labels them, with `label_horizon` H > 1 (beyond the paper) the H steps that end in a
    failure, holding back the last H - 1 steps until the next block can no longer change them."""

    def __init__(self, obs_dim: int, n_actions: int | None = None, action_dim: int | None = None,
                 epsilon: float = 0.9, n_estimators: int = 50, memory_cap: int = 5_000, seed: int = 0,
                 max_depth: int | None = None, n_jobs: int = 2, feature_names: list[str] | None = None,
                 binary_actions: bool = False, label_horizon: int = 1):
        if (n_actions is None) == (action_dim is None):
            raise ValueError("give exactly one of n_actions (discrete) or action_dim (continuous)")
        if binary_actions and n_actions is None:
            raise ValueError("binary_actions is for discrete actions (n_actions)")
        if label_horizon < 1:
            raise ValueError("label_horizon must be >= 1")
        self.binary_actions = binary_actions
        self.label_horizon = label_horizon
        self._pending = None  # the last H - 1 steps of record_steps, labels not final yet
        self.dynamics = None  # beyond the paper (--recovery model): a shield.recovery.DynamicsModel
        self.recall_hits, self.recall_rows = 0, 0  # at the last fit: new unsafe rows the old forest blocked
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.action_dim = action_dim
        self.discrete = n_actions is not None
        self.epsilon = float(epsilon)
        self.n_estimators = n_estimators
        self.memory_cap = memory_cap
        self.seed = seed
        self.max_depth = max_depth
        self.n_jobs = n_jobs
        self.n_features = obs_dim + (action_dim if not self.discrete else n_actions if binary_actions else 0)
        names = list(feature_names) if feature_names else [f"obs[{i}]" for i in range(obs_dim)]
        if not self.discrete and len(names) == obs_dim:
            names += [f"action[{i}]" for i in range(action_dim)]
        if binary_actions and len(names) == obs_dim:
            names += [f"action=={i}" for i in range(n_actions)]
        self.feature_names = names
        # Output columns of the compiled predictor: one per action (label i+1), or the unsafe label.
        self.relabel = self.discrete and not binary_actions
        self.label_columns = list(range(1, n_actions + 1)) if self.relabel else [1]
        self._rng = np.random.default_rng(seed)
        self._safe_x = np.zeros((memory_cap, self.n_features), np.float32)
        self._safe_seen = 0  # safe samples offered to the reservoir so far
        self._unsafe_x = np.zeros((64, self.n_features), np.float32)
        self._unsafe_y = np.zeros(64, np.int64)
        self._n_unsafe = 0
        self.n_fits = 0
        self.unsafe_at_fit = 0  # unsafe samples in the memory at the last fit
        self.forest: RandomForestClassifier | None = None
        self._inflight: Future | None = None  # a background fit, not in force until finish_fit
        # Start the padded node capacity at 1024 per tree: the first refits then fit without
        # growing it, which would recompile the scripts' jitted action selection each time.
        self.arrays: ForestArrays = export_forest(None, self.label_columns, n_estimators, node_capacity=1024)
        self._predict = jax.jit(partial(forest_predict, n_trees=n_estimators))

    # -- memory ---------------------------------------------------------------------------------
    def features(self, obs, actions) -> np.ndarray:
        obs = np.asarray(obs, np.float32).reshape(-1, self.obs_dim)
        if self.relabel:
            return obs
        if self.discrete:
            return one_hot_features(obs, np.asarray(actions, np.int64).reshape(-1), self.n_actions)
        return np.concatenate([obs, np.asarray(actions, np.float32).reshape(-1, self.action_dim)], axis=1)

    def record(self, obs, actions, unsafe) -> None:
        """Add a batch of executed (s, a) with their labels (Algo 1 lines 20 and 24)."""
        x = self.features(obs, actions)
        unsafe = np.asarray(unsafe, bool).reshape(-1)
        labels = np.zeros(len(x), np.int64)
        labels[unsafe] = np.asarray(actions).reshape(-1)[unsafe].astype(np.int64) + 1 if self.relabel else 1
        self._add_rows(x, labels)

    def _add_rows(self, x, labels) -> None:
        """Feature rows with their labels (0 safe) into the memory: every unsafe row, the safe ones
        through the reservoir."""
        unsafe = labels > 0
        if unsafe.any():
            xu, yu = x[unsafe], labels[unsafe]
            need = self._n_unsafe + len(xu)
            if need > len(self._unsafe_x):
                size = max(need, 2 * len(self._unsafe_x))
                self._unsafe_x = np.resize(self._unsafe_x, (size, self.n_features))
                self._unsafe_y = np.resize(self._unsafe_y, size)
            self._unsafe_x[self._n_unsafe:need] = xu
            self._unsafe_y[self._n_unsafe:need] = yu
            self._n_unsafe = need
        xs = x[~unsafe]
        if len(xs):
            # Reservoir sampling (Algorithm R): the i-th safe sample (1-based) is kept with
            # probability cap / i, replacing a uniformly chosen slot.
            i = self._safe_seen + 1 + np.arange(len(xs))
            slot = np.where(i <= self.memory_cap, i - 1, self._rng.integers(0, i))
            keep = slot < self.memory_cap
            self._safe_x[slot[keep]] = xs[keep]
            self._safe_seen += len(xs)

    def inherit(self, other: "AdaptiveShield") -> None:
        """beyond the paper (--shield-init): take an earlier run's memory as if this run had recorded it, so
        that the next fit (the scripts fit at once) blocks from the first step; this shield's reservoir
        size, seed, trees and epsilon stay its own. `other` must be a shield of the same features."""
        if (other.feature_names, other.relabel) != (self.feature_names, self.relabel):
            raise ValueError(f"its features {other.feature_names} ({'relabeled' if other.relabel else 'binary'} labels) "
                             f"are not this shield's {self.feature_names} ({'relabeled' if self.relabel else 'binary'})")
        self._add_rows(*other.memory())

    def record_steps(self, obs, actions, failed, dones) -> None:
        """Add a time-major block of executed steps, (T, E, ...) arrays, in the order they happened.
        H = 1: each step labelled by its own next state (Algo 1 lines 20 / 24), exactly `record`.
        H > 1: labelled by `multi_step_labels`; the last H - 1 steps wait for the next block."""
        failed, dones = np.asarray(failed, bool), np.asarray(dones, bool)
        if self.label_horizon == 1:
            self.record(obs, actions, failed)
            return
        # Copies: the held-back steps must not be views of the caller's buffers, which it overwrites.
        block = {"obs": np.array(obs, np.float32), "actions": np.array(actions), "failed": failed.copy(),
                 "dones": dones.copy()}
        if self._pending is not None:
            block = {k: np.concatenate([self._pending[k], v]) for k, v in block.items()}
        labels = multi_step_labels(block["failed"], block["dones"], self.label_horizon)
        cut = max(len(labels) - (self.label_horizon - 1), 0)
        if cut:
            self.record(block["obs"][:cut], block["actions"][:cut], labels[:cut])
        self._pending = {k: v[cut:] for k, v in block.items()}

    def end_episodes(self) -> None:
        """The episodes in progress were cut (a resumed run starts fresh ones): a later failure must not
        label the held-back steps of the old episodes."""
        if self._pending is not None and len(self._pending["dones"]):
            self._pending["dones"][-1] = True

    @property
    def n_safe(self) -> int:
        return min(self._safe_seen, self.memory_cap)

    @property
    def n_unsafe(self) -> int:
        return self._n_unsafe

    @property
    def dynamics_arrays(self) -> dict:
        return {} if self.dynamics is None else self.dynamics.arrays

    def update_dynamics(self, obs, actions, dones) -> float:
        """--recovery model: the epoch's transitions into the dynamics model, which is refitted; its seconds."""
        return 0.0 if self.dynamics is None else self.dynamics.update(obs, actions, dones)

    @property
    def has_new_unsafe(self) -> bool:
        """Whether a failure was recorded since the last fit: only then can a refit learn something."""
        return self._n_unsafe > self.unsafe_at_fit

    def memory(self) -> tuple[np.ndarray, np.ndarray]:
        """(features, labels) the next fit will use."""
        x = np.concatenate([self._safe_x[: self.n_safe], self._unsafe_x[: self._n_unsafe]])
        y = np.concatenate([np.zeros(self.n_safe, np.int64), self._unsafe_y[: self._n_unsafe]])
        return x, y

    # -- fitting ----------------------------------------------------------------------------------
    def fit(self, background: bool = False) -> dict:
        """Refit the forest on the memory (Algo 1 line 27) and re-export the compiled predictor.
        With no unsafe sample yet there is nothing to learn: everything stays allowed.
        beyond the paper: `background` fits on another thread and returns at once; the new forest
        takes effect at the next `fit` or `finish_fit`, a step the caller fixes in advance, so a
        run stays reproducible. The forest is the one a plain fit of the same memory gives. While
        no forest is in force (the run's first fit), a fit is in force at once even in the
        background mode: there is no forest to use meanwhile, and the first memory is small."""
        # sklearn (~0.8 s to import) is loaded at the first fit, not at start-up, and outside the fit's clock
        from sklearn.ensemble import RandomForestClassifier

        start = time.perf_counter()
        self.finish_fit()  # a fit still in flight takes effect now, before the next one is started
        background = background and self.forest is not None
        fitted = False
        if self._n_unsafe > 0:
            self._recall()
            x, y = self.memory()  # fresh arrays: recording goes on while a background fit reads them
            # A background fit leaves one core to the loop; n_jobs never changes the forest.
            n_jobs = max(1, self.n_jobs - 1) if background else self.n_jobs
            forest = RandomForestClassifier(n_estimators=self.n_estimators, max_depth=self.max_depth,
                                            random_state=self.seed + self.n_fits, n_jobs=n_jobs)
            self.n_fits += 1
            self.unsafe_at_fit = self._n_unsafe
            if background:
                global _fit_thread
                _fit_thread = _fit_thread or ThreadPoolExecutor(1, thread_name_prefix="shield-fit")
                self._inflight = _fit_thread.submit(self._fit_export, forest, x, y)
            else:
                self.forest, self.arrays = self._fit_export(forest, x, y)
            fitted = True
        node_cap, depth_cap = capacities(self.arrays, self.n_estimators)
        return {"fitted": fitted, "samples": self.n_safe + self._n_unsafe, "unsafe_samples": self._n_unsafe,
                "safe_seen": self._safe_seen, "seconds": time.perf_counter() - start,
                "node_capacity": node_cap, "depth_capacity": depth_cap}

    def _fit_export(self, forest, x, y) -> tuple:
        forest.fit(x, y)
        node_cap, depth_cap = capacities(self.arrays, self.n_estimators)  # unchanged until the forest is installed
        return forest, export_forest(forest, self.label_columns, self.n_estimators, node_cap, depth_cap)

    def finish_fit(self) -> float:
        """Put a background fit in force, waiting for it if needed; returns the seconds waited."""
        if self._inflight is None:
            return 0.0
        start = time.perf_counter()
        self.forest, self.arrays = self._inflight.result()
        self._inflight = None
        return time.perf_counter() - start

    def _recall(self) -> None:
        """Diagnostic: of the unsafe rows recorded since the last fit, how many the current forest
        already blocks (P > epsilon). sklearn's own predict_proba: the query shape varies, and a
        compiled call would recompile."""
        x_new = self._unsafe_x[self.unsafe_at_fit:self._n_unsafe]
        y_new = self._unsafe_y[self.unsafe_at_fit:self._n_unsafe]
        self.recall_rows, self.recall_hits = len(x_new), 0
        if self.forest is None or not len(x_new):
            return
        proba = self.forest.predict_proba(x_new)
        # Each row's label -> its predict_proba column (sklearn keeps only the labels it has seen).
        col = np.searchsorted(self.forest.classes_, y_new).clip(max=len(self.forest.classes_) - 1)
        seen = self.forest.classes_[col] == y_new
        self.recall_hits = int((seen & (proba[np.arange(len(y_new)), col] > self.epsilon)).sum())

    # -- queries ----------------------------------------------------------------------------------
    def unsafe_prob(self, obs, actions) -> np.ndarray:
        """P(unsafe) for each (s, a) row through the compiled predictor."""
        obs = np.asarray(obs, np.float32).reshape(-1, self.obs_dim)
        if self.relabel:
            probs = np.asarray(self._predict(self.arrays, jnp.asarray(obs)))
            return probs[np.arange(len(obs)), np.asarray(actions, np.int64).reshape(-1)]
        return np.asarray(self._predict(self.arrays, jnp.asarray(self.features(obs, actions))))[:, 0]

    def allowed(self, obs, actions) -> np.ndarray:
        """Algo 1 line 8: allowed iff P_unsafe(s, a) <= epsilon."""
        return self.unsafe_prob(obs, actions) <= self.epsilon

    # -- explainability -------------------------------------------------------------------------
    def rules(self, max_rules: int | None = 200) -> str:
        """The fitted trees as IF ... THEN rules over the named features: one rule per leaf whose
        majority label is unsafe, with its P(unsafe) and the number of training rows it covers."""
        if self.forest is None:
            return "# no forest fitted yet (no unsafe sample seen): every action is allowed\n"
        classes = [int(c) for c in self.forest.classes_]
        what = {c: (f"action {c - 1} is unsafe" if self.relabel else "unsafe") for c in classes if c}
        out = [f"# {len(self.forest.estimators_)} trees, epsilon = {self.epsilon}; "
               f"fitted on {self.n_safe} safe + {self._n_unsafe} unsafe samples",
               "# an action is blocked when the mean P(unsafe) over the trees exceeds epsilon"]
        count = 0
        for t, est in enumerate(self.forest.estimators_):
            tree = est.tree_
            out.append(f"\n## tree {t}")
            stack = [(0, {})]  # node, {feature: (lower, upper)} bounds on the path to it
            while stack:
                node, bounds = stack.pop()
                if tree.children_left[node] < 0:
                    v = tree.value[node, 0] / tree.value[node, 0].sum()
                    label = classes[int(np.argmax(v))]
                    if label != 0:
                        cond = " AND ".join(self._interval(f, lo, hi) for f, (lo, hi) in sorted(bounds.items())) or "always"
                        out.append(f"IF {cond} THEN {what[label]} (p={v.max():.2f}, "
                                   f"n={int(tree.n_node_samples[node])})")
                        count += 1
                        if max_rules is not None and count >= max_rules:
                            out.append(f"# ... stopped after {max_rules} rules")
                            return "\n".join(out) + "\n"
                    continue
                f, thr = int(tree.feature[node]), float(tree.threshold[node])
                lo, hi = bounds.get(f, (-np.inf, np.inf))
                stack.append((tree.children_right[node], {**bounds, f: (max(lo, thr), hi)}))
                stack.append((tree.children_left[node], {**bounds, f: (lo, min(hi, thr))}))
        return "\n".join(out) + "\n"

    def _interval(self, feature: int, lo: float, hi: float) -> str:
        name = self.feature_names[feature]
        if lo == -np.inf:
            return f"{name} <= {hi:.4g}"
        if hi == np.inf:
            return f"{name} > {lo:.4g}"
        return f"{lo:.4g} < {name} <= {hi:.4g}"

    # -- persistence ------------------------------------------------------------------------------
    # Picklable (checkpoints pickle it whole): the compiled predictor and the exported arrays are
    # rebuilt from the forest, with the same capacities so the scripts do not recompile.
    def __getstate__(self):
        if self._inflight is not None:
            raise RuntimeError("a background fit is in flight: finish_fit() before saving the shield")
        state = {k: v for k, v in self.__dict__.items() if k not in ("_predict", "arrays", "_inflight")}
        state["capacities"] = capacities(self.arrays, self.n_estimators)
        return state

    def __setstate__(self, state):
        node_cap, depth_cap = state.pop("capacities", (64, 8))
        # Shields pickled before the binary discrete shield and multi-step labels existed.
        state = {"binary_actions": False, "label_horizon": 1, "_pending": None, "recall_hits": 0, "recall_rows": 0,
                 "_inflight": None, "dynamics": None,
                 "relabel": state.get("discrete", False) and not state.get("binary_actions", False), **state}
        self.__dict__.update(state)
        self._predict = jax.jit(partial(forest_predict, n_trees=self.n_estimators))
        self.arrays = export_forest(self.forest, self.label_columns, self.n_estimators, node_cap, depth_cap)

    def save(self, path) -> None:
        with open(path, "wb") as f:
            pickle.dump(self, f)

    @classmethod
    def load(cls, path) -> "AdaptiveShield":
        with open(path, "rb") as f:
            shield = pickle.load(f)
        if not isinstance(shield, cls):
            raise TypeError(f"{path} does not hold an AdaptiveShield")
        return shield


def load_initial_shield(path: str, spec, binary_actions: bool = False) -> AdaptiveShield:
    """beyond the paper (--shield-init PATH, a run directory or its shield.pkl): an earlier run's saved
    shield, refused in one line (ValueError) where it cannot start a shield of `spec`'s env (an EnvSpec)."""
    import os

    import gymnasium as gym

    file = os.path.join(path, "shield.pkl") if os.path.isdir(path) else path
    if not os.path.isfile(file):
        raise ValueError(f"{path!r} is neither a shield.pkl nor a run directory holding one")
    try:
        other = AdaptiveShield.load(file)
    except Exception as e:  # any unpickling failure means the same thing to the user
        raise ValueError(f"cannot read {file!r}: {type(e).__name__}: {e}") from None
    env = gym.make(spec.gym_id)
    space = env.action_space
    env.close()
    actions = int(space.n) if spec.discrete else int(space.shape[0])
    kind = ("relabeled discrete" if not binary_actions else "binary discrete") if spec.discrete else "continuous"
    other_kind = ("relabeled discrete" if other.relabel else "binary discrete") if other.discrete else "continuous"
    other_actions = other.n_actions if other.discrete else other.action_dim
    if (other_kind, other.feature_names[:other.obs_dim], other_actions) != (kind, list(spec.obs_names), actions):
        raise ValueError(f"{file!r} holds a {other_kind} shield over {other.feature_names}, not a {kind} shield of "
                         f"{spec.gym_id} ({list(spec.obs_names)}, {actions} actions)")
    if other.n_unsafe == 0:
        raise ValueError(f"{file!r} holds no failure: it would block nothing")
    return other
