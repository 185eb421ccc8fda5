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


def traced_constraint(spec):
    """The Table 1 predicate over a batch of observations (..., D) -> (...) bool, traceable by JAX.
    Raises EnvSpecError, in one line, for a constraint written with `and` / `or` / chained
    comparisons, which Python evaluates on one observation only."""
    def safe(obs):
        verdict = spec.is_safe({name: obs[..., i] for i, name in enumerate(spec.obs_names)})
        return jnp.broadcast_to(jnp.asarray(verdict, bool), obs.shape[:-1])
    try:
        jax.eval_shape(safe, jax.ShapeDtypeStruct((2, len(spec.obs_names)), jnp.float32))
    except Exception as e:
        raise EnvSpecError(f"--recovery model traces the constraint of {spec.gym_id} over batches, which failed "
                           f"({type(e).__name__}): write it with & and | and one comparison per term, or pass "
                           "--recovery none") from None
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


def recover(arrays, obs, candidates, executed, key, spec, policy, n_actions=None, low=None, high=None, check=None):
    """`executed` (E[, A]) with the planner's action in the rows it improves, and the mask of those rows.
    The model checks every env's path (`executed`, then `policy`); every env whose path breaks the
    constraint within HORIZON steps is planned for, and a plan replaces `executed` only where it is
    predicted safe for longer. The planner runs only for the envs whose path breaks (`on_rows`), and not
    before the model's first fit. `check` (E,) bool (--recovery-risk): the model checks only those envs, the
    others' paths count as safe."""
    path = lambda rows: path_safe_steps(arrays, obs[rows], executed[rows], policy, spec, n_actions)
    n_path = (path(jnp.arange(obs.shape[0])) if check is None
              else on_rows(check, path, jnp.full(obs.shape[0], HORIZON, jnp.int32)))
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
