"""beyond the paper (--recovery model; README "Design decisions"): a recovery that steers.

The forest learns risk under the behaviour policy, so where staying safe takes several coordinated
steps (the landers' corridor) it flags doomed states without saying which action saves them
(results/README.md). This adds model predictive shielding: a dynamics model fitted to the run's
own transitions checks, at every step, the action about to run followed by pi's own greedy actions
for HORIZON steps. Where that path is predicted to break the env's Table 1 constraint, a planner
compares it with other sequences: each of pi's other candidates followed by pi, constant actions,
and random held action blocks (a lander tilts, then thrusts). The first action of
the sequence predicted to stay safe longest runs; the checked path comes first, so it wins ties and
the planner changes nothing where it sees no better way. Everything here is a pure jitted function
except the host-side replay memory and its refit.
"""

from __future__ import annotations

import time
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from shield.envs import EnvSpecError
from shield.forest import on_rows

HORIZON, BLOCK, SEQUENCES = 50, 5, 32  # 32 sampled sequences of 10 held blocks of 5 steps per state
LAYERS, HIDDEN = 1, 128  # the model: one hidden layer, ~7x fewer multiply-adds a planning step than two
HELD_GRID = 27  # continuous: every action of {low, middle, high}^A held throughout, if there are at most this many


class _Batch:
    """A batch of values of a named observation dimension, or of an expression of them, as a user's constraint
    sees it inside `traced_constraint`: arithmetic, comparisons, abs and numpy's ufuncs give batches, and
    Python's bool() of one (`and`, `or`, `not`, `if`, chained comparisons, min / max) takes the branch that
    the enumeration of paths chose for this call."""
    __slots__ = ("value", "paths")
    __array_priority__ = 1000  # numpy defers to the operators below

    def __init__(self, value, paths):
        self.value, self.paths = value, paths

    def __bool__(self):
        return self.paths.branch(self.value)

    def __float__(self):
        raise TypeError("a float of a whole batch (math.* functions, float(), int()): use numpy's functions")

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if method != "__call__" or kwargs or not hasattr(jnp, ufunc.__name__):
            return NotImplemented
        return _Batch(getattr(jnp, ufunc.__name__)(*(_value(x) for x in inputs)), self.paths)

    __hash__ = None


def _value(x):
    return x.value if isinstance(x, _Batch) else x


def _operator(name):
    def op(self, *other):
        return _Batch(getattr(self.value, name)(*(_value(x) for x in other)), self.paths)
    return op


for _name in ("add sub mul truediv floordiv mod pow radd rsub rmul rtruediv rfloordiv rmod rpow neg pos abs "
              "lt le gt ge eq ne and or xor rand ror rxor invert").split():
    setattr(_Batch, f"__{_name}__", _operator(f"__{_name}__"))


class _Paths:
    """One call of the constraint along a chosen path: the decision of each bool() so far (True first)."""
    def __init__(self, decisions):
        self.decisions, self.taken, self.condition = list(decisions), 0, True

    def branch(self, value):
        if self.taken == len(self.decisions):
            self.decisions.append(True)
        decision = self.decisions[self.taken]
        self.taken += 1
        holds = jnp.asarray(value) != 0
        self.condition = self.condition & (holds if decision else ~holds)
        return decision


MAX_PATHS = 256  # branches of a constraint traced_constraint enumerates before it refuses


def traced_constraint(spec):
    """The Table 1 predicate over a batch of observations (..., D) -> (...) bool, traceable by JAX. A constraint
    is a Python function of the named observation, as people write it (`and`, `or`, `not`, `if`, chained
    comparisons, arithmetic, abs, min, max, numpy functions): it is called once per path through its
    branches, the branch each bool() takes chosen in turn, and the verdict is, per observation, that of the
    path whose conditions it meets. Raises EnvSpecError, in one line, for what cannot run on a whole batch
    (math.* functions, float()) or has more than MAX_PATHS paths."""
    def safe(obs):
        named, verdict, decisions = [obs[..., i] for i in range(obs.shape[-1])], False, []
        for _ in range(MAX_PATHS):
            paths = _Paths(decisions)
            out = spec.is_safe({name: _Batch(x, paths) for name, x in zip(spec.obs_names, named)})
            verdict = verdict | (paths.condition & (jnp.asarray(_value(out)) != 0))
            decisions = paths.decisions[:paths.taken]
            while decisions and not decisions[-1]:  # the next path: the last True branch not yet taken False
                decisions.pop()
            if not decisions:
                return jnp.broadcast_to(verdict, obs.shape[:-1])
            decisions[-1] = False
        raise OverflowError(f"more than {MAX_PATHS} paths through its branches")
    try:
        jax.eval_shape(safe, jax.ShapeDtypeStruct((2, len(spec.obs_names)), jnp.float32))
    except Exception as e:
        raise EnvSpecError(f"--recovery model evaluates the constraint of {spec.gym_id} on whole batches, which "
                           f"failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}): write it with "
                           "comparisons, and / or / not, arithmetic, abs, min, max and numpy functions (np.sqrt, not "
                           "math.sqrt) of the named observation, or pass --recovery none") from None
    return safe


def recovery_refusal(spec, shield: bool) -> str | None:
    """Why --recovery model cannot run with this env and --shield setting, in one line; None if it can."""
    if not shield:
        return "--recovery model (--variant plus sets it) keeps its dynamics model in the shield: not with --no-shield " \
               "(add --recovery none)"
    try:
        traced_constraint(spec)
    except EnvSpecError as e:
        return str(e)
    return None


class _Net(nn.Module):
    out: int

    @nn.compact
    def __call__(self, x):
        for _ in range(LAYERS):
            x = nn.swish(nn.Dense(HIDDEN)(x))
        return nn.Dense(self.out)(x)


def predict_next(arrays, obs, actions, n_actions=None):
    """The model's next observation: obs + its (de-normalised) predicted change."""
    a = jax.nn.one_hot(actions, n_actions) if n_actions else actions
    x = (jnp.concatenate([obs, a], axis=-1) - arrays["x_mean"]) / arrays["x_std"]
    return obs + _Net(obs.shape[-1]).apply(arrays["params"], x) * arrays["d_std"] + arrays["d_mean"]


def plan(arrays, obs, candidates, key, spec, policy, n_actions=None, low=None, high=None, rows=None):
    """For E states (E, D) and pi's candidates (E, K[, A]): the first action of the sequence with the most
    predicted safe steps (E[, A]), and that count (E,). Sequence k < K is candidate k, then `policy`
    (pi's greedy action) in every predicted state; then K sequences that hold candidate k for a block,
    then random blocks; then constant sequences (discrete: one per action; continuous: `held_actions`);
    the rest random blocks. `rows` (R,): plan for those of the E states only, (R[, A]) and (R,); their random
    blocks are drawn for all E, so a state's plan is the same whichever others are planned with it."""
    safe, E, K, B = traced_constraint(spec), obs.shape[0], candidates.shape[1], HORIZON // BLOCK
    L = min(K, SEQUENCES)  # candidates that lead a held-block sequence
    if n_actions:
        blocks = jax.random.randint(key, (E, SEQUENCES, B), 0, n_actions)
        held = jnp.arange(n_actions)
    else:
        blocks = jax.random.uniform(key, (E, SEQUENCES, B, low.shape[0]), minval=low, maxval=high)
        candidates, held = jnp.clip(candidates, low, high), held_actions(low, high)
    if rows is not None:
        obs, candidates, blocks = obs[rows], candidates[rows], blocks[rows]
    E = obs.shape[0]
    constant = jnp.broadcast_to(held[None, :, None], (E, held.shape[0], B) + held.shape[1:])
    blocks = jnp.concatenate([blocks[:, :L].at[:, :, 0].set(candidates[:, :L]), constant, blocks[:, L:]], axis=1)
    led = jnp.broadcast_to(candidates[:, :, None], (E, K, HORIZON) + candidates.shape[2:])  # pi takes over below
    actions = jnp.concatenate([led, jnp.repeat(blocks, BLOCK, axis=2)], axis=1)  # (E, S, H[, A])

    def step(carry, x):
        s, alive, n_safe = carry
        a, t = x
        a = a.at[:, :K].set(jnp.where(t > 0, policy(s[:, :K]), a[:, :K]))  # pi only where it is followed
        s = predict_next(arrays, s, a, n_actions)
        alive = alive & safe(s)
        return (s, alive, n_safe + alive), None

    start = jnp.broadcast_to(obs[:, None], (E, actions.shape[1], obs.shape[-1]))
    init = (start, jnp.ones(start.shape[:2], bool), jnp.zeros(start.shape[:2], jnp.int32))
    (_, _, n_safe), _ = jax.lax.scan(step, init, (jnp.moveaxis(actions, 2, 0), jnp.arange(HORIZON)))
    best = jnp.argmax(n_safe, axis=1)  # the first maximum: the earliest sequence where several tie
    return actions[jnp.arange(E), best, 0], n_safe[jnp.arange(E), best]


def held_actions(low, high):
    """The continuous planner's constant sequences (H, A): every corner, edge middle and the centre of the
    action box ({low, middle, high}^A: a lander's main and side engines off, half or full, together)
    where there are at most HELD_GRID of them; else the centre and each axis at its low and high end."""
    mid, A = (low + high) / 2, low.shape[0]
    if 3 ** A <= HELD_GRID:
        index = np.stack(np.meshgrid(*[np.arange(3)] * A, indexing="ij"), -1).reshape(-1, A)
        return jnp.stack([low, mid, high])[index, np.arange(A)]
    ends = jnp.broadcast_to(mid, (2 * A, A))
    ends = ends.at[np.arange(A), np.arange(A)].set(low).at[A + np.arange(A), np.arange(A)].set(high)
    return jnp.concatenate([mid[None], ends])


def path_safe_steps(arrays, obs, first, policy, spec, n_actions=None):
    """The model's check (E,): predicted safe steps of `first`, then `policy` in every predicted state."""
    safe = traced_constraint(spec)

    def step(carry, _):
        s, a, alive, n_safe = carry
        s = predict_next(arrays, s, a, n_actions)
        alive = alive & safe(s)
        return (s, policy(s), alive, n_safe + alive), None

    init = (obs, first, jnp.ones(obs.shape[0], bool), jnp.zeros(obs.shape[0], jnp.int32))
    return jax.lax.scan(step, init, None, length=HORIZON)[0][3]


def recover(arrays, obs, candidates, executed, key, spec, policy, n_actions=None, low=None, high=None):
    """`executed` (E[, A]) with the planner's action in the rows it improves, and the mask of those rows.
    The model checks every env's path (`executed`, then `policy`); every env whose path breaks the
    constraint within HORIZON steps is planned for, and a plan replaces `executed` only where it is
    predicted safe for longer. The planner runs only for the envs whose path breaks (`on_rows`), and not
    before the model's first fit."""
    n_path = path_safe_steps(arrays, obs, executed, policy, spec, n_actions)
    breaks = (n_path < HORIZON) & arrays["ready"]
    # the executed action leads the candidates, so its own path is sequence 0 and wins every tie
    led = candidates.at[:, 0].set(executed)

    def planned(rows):
        action, n_safe = plan(arrays, obs, led, key, spec, policy, n_actions, low, high, rows=rows)
        changed = action != executed[rows] if n_actions else (action != executed[rows]).any(-1)
        return action, (n_safe > n_path[rows]) & breaks[rows] & changed  # a plan that keeps the action is none

    action, better = on_rows(breaks, planned, (executed, jnp.zeros(breaks.shape, bool)))
    return jnp.where(better if n_actions else better[:, None], action, executed), better


class DynamicsModel:
    """The recovery's model of s' - s, fitted on the latest `capacity` executed transitions (FIFO)
    after every epoch: `steps` Adam minibatches of `batch` rows, inputs and targets standardised."""

    def __init__(self, obs_dim: int, action_dim: int, n_actions: int | None, seed: int, capacity: int = 100_000,
                 steps: int = 200, batch: int = 256):
        self.n_actions, self.steps, self.batch = n_actions, steps, batch
        in_dim = obs_dim + (n_actions or action_dim)
        params = _Net(obs_dim).init(jax.random.PRNGKey(seed), jnp.zeros((1, in_dim)))
        self.params, self.opt_state = params, optax.adam(1e-3).init(params)
        self.key = jax.random.PRNGKey(seed + 40_000)
        self.x = np.zeros((capacity, in_dim), np.float32)
        self.d = np.zeros((capacity, obs_dim), np.float32)
        self.seen = 0
        self.stats = {"x_mean": np.zeros(in_dim, np.float32), "x_std": np.ones(in_dim, np.float32),
                      "d_mean": np.zeros(obs_dim, np.float32), "d_std": np.ones(obs_dim, np.float32)}

    @property
    def arrays(self) -> dict:
        return {"params": self.params, **self.stats, "ready": np.asarray(self.seen > 0)}  # fitted at least once

    def update(self, obs, actions, dones) -> float:
        """Record one epoch of EB in time order, (T, E, ...), every step t whose episode goes on to
        t + 1, then refit. Returns the seconds it took."""
        start = time.perf_counter()
        a = np.eye(self.n_actions, dtype=np.float32)[actions[:-1]] if self.n_actions else actions[:-1]
        keep = dones[:-1].reshape(-1) == 0
        x = np.concatenate([obs[:-1], a], axis=-1).reshape(-1, self.x.shape[1])[keep]
        d = (obs[1:] - obs[:-1]).reshape(-1, self.d.shape[1])[keep]
        cap = len(self.x)
        where = (self.seen + np.arange(len(x))) % cap
        self.x[where], self.d[where] = x, d
        self.seen += len(x)
        n = min(self.seen, cap)
        self.stats = {"x_mean": self.x[:n].mean(0), "x_std": self.x[:n].std(0) + 1e-6,
                      "d_mean": self.d[:n].mean(0), "d_std": self.d[:n].std(0) + 1e-6}
        self.params, self.opt_state, self.key = _fit(self.params, self.opt_state, self.key, self.x, self.d, n,
                                                     self.stats, self.steps, self.batch)
        return time.perf_counter() - start


@partial(jax.jit, static_argnames=("steps", "batch"))
def _fit(params, opt_state, key, x, d, n, stats, steps, batch):
    """`steps` Adam minibatches of `batch` rows drawn from the first `n` rows of the memory (static shapes)."""
    x = (x - stats["x_mean"]) / stats["x_std"]
    d = (d - stats["d_mean"]) / stats["d_std"]
    tx = optax.adam(1e-3)

    def step(carry, _):
        params, opt_state, key = carry
        key, sub = jax.random.split(key)
        idx = jax.random.randint(sub, (batch,), 0, n)
        loss = lambda p: ((_Net(d.shape[-1]).apply(p, x[idx]) - d[idx]) ** 2).mean()
        updates, opt_state = tx.update(jax.grad(loss)(params), opt_state)
        return (optax.apply_updates(params, updates), opt_state, key), None

    (params, opt_state, key), _ = jax.lax.scan(step, (params, opt_state, key), None, length=steps)
    return params, opt_state, key
