"""BASE2 of the paper (continuous actions only: InvertedPendulum, LunarLanderContinuous): Soft
Actor-Critic with the failure penalty, as OpenAI Spinning Up's `sac` (the paper's implementation of
its baselines), with the entropy temperature tuned automatically (SAC v2).

Twin Q networks with polyak-averaged targets, a tanh-squashed Gaussian policy scaled to the action
space, a preallocated numpy replay buffer. The first --start-steps env steps take uniformly random
actions; from --update-after on, every --update-every env steps run --update-every gradient steps in
one jitted `lax.scan`. An "epoch" is --steps-per-epoch env steps, so the metrics line up with PSPO's
epoch by epoch (Table 2 counts episodes and failures over the same budget).

Truncation (docs/decisions.md 1.6): the critic target bootstraps on a time-limit truncation and not on a
termination (failure or native end): y = r + gamma (1 - terminated) (min Q_targ(s', a') - alpha log pi(a'|s')),
with s' the true next observation (info["final_obs"] where the episode ended, SAME_STEP autoreset).

The networks see actions in the normalised box [-1, 1]^A (the tanh output); the env gets them
affinely mapped to [low, high]. Log-probs and the entropy (target -A) are those of the normalised
action, so the temperature's target means the same thing whatever the env's action range.

    python baselines/sac_continuous.py                         # InvertedPendulum, the Table 2 budget
    python baselines/sac_continuous.py --env-id LunarLanderContinuous-v2
"""

from __future__ import annotations

import os
import sys

# Run as `python baselines/sac_continuous.py` from the repo root: put the repo root (this file's
# grandparent directory) on sys.path so that the shared `shield` package imports.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import json
import time
from dataclasses import dataclass
from typing import Annotated, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from flax.training.train_state import TrainState

from shield import EnvSpecError, evaluate_episodes, make_vector_env, resolve_env, step_outcome
from shield.runs import (BASE_COLUMNS, described, ArgumentError, NonFiniteError, Run, TimedJit, check_finite,
                         check_output_dir, cli_main, load_agent, load_run, progress, require, to_host)


@dataclass
class Args:
    env_id: str = "InvertedPendulum-v2"
    """environment: the paper's ids (InvertedPendulum-v2, LunarLanderContinuous-v2) or their gymnasium 1.x successors"""
    seed: int = 1
    """seed of the networks, the envs, the random actions and the replay sampling"""
    epochs: Annotated[Optional[int], described("INT")] = None
    """training epochs (default: the Table 2 budget, InvertedPendulum 100, LunarLanderContinuous 200)"""
    steps_per_epoch: int = 4000
    """env steps per epoch over all envs"""
    num_envs: int = 1
    """parallel envs (SyncVectorEnv; Spinning Up: 1); must divide --steps-per-epoch and --update-every"""
    penalty: Annotated[Optional[float], described("FLOAT")] = None
    """reward that replaces the env's on a violation (default: Table 1)"""
    gamma: float = 0.99
    """discount factor"""
    polyak: float = 0.995
    """target networks: theta_targ <- polyak theta_targ + (1 - polyak) theta after every gradient step"""
    lr: float = 1e-3
    """learning rate (Adam) of the Q networks, the policy and the temperature"""
    alpha: float = 0.2
    """entropy temperature: the initial value when tuned (Spinning Up's fixed value: 0.2)"""
    autotune: bool = True
    """tune the temperature towards --target-entropy (off: alpha stays fixed, as Spinning Up)"""
    target_entropy: Annotated[Optional[float], described("FLOAT")] = None
    """entropy target of the temperature tuning (default: -action_dim)"""
    batch_size: int = 100
    """minibatch size of each gradient step"""
    start_steps: int = 10_000
    """env steps with uniformly random actions before the policy acts"""
    update_after: int = 1000
    """env steps collected before the first gradient step"""
    update_every: int = 50
    """env steps between update calls; each call runs this many gradient steps (one lax.scan)"""
    replay_size: int = 1_000_000
    """replay buffer capacity (transitions; capped at the total number of env steps)"""
    hidden: int = 256
    """width of the two ReLU hidden layers of the policy and of each Q network"""

    # Evaluation and output
    eval_every: int = 10
    """evaluate the policy (its deterministic action, tanh(mean), scaled) every this many epochs and at the end; 0: never"""
    eval_episodes: int = 10
    """episodes per evaluation (and of --evaluate)"""
    output_dir: str = "runs"
    """where the run directory is created"""
    exp_name: str = "sac_continuous"
    """experiment name, part of the run name"""
    track: bool = False
    """log to wandb (respects WANDB_MODE, e.g. offline)"""
    wandb_project_name: str = "pspo-jax"
    """wandb project"""
    wandb_entity: Annotated[Optional[str], described("ENTITY")] = None
    """wandb entity (team)"""
    quiet: bool = False
    """no progress bar"""
    checkpoint_every: int = 10
    """save a checkpoint every this many epochs (always at the end and on Ctrl-C / SIGTERM); 0: only then"""
    resume: Annotated[Optional[str], described("RUN_DIR")] = None
    """continue the run in this directory from its checkpoint, with its saved arguments (--epochs may extend
    it, --quiet silence it; other flags are refused)"""
    evaluate: Annotated[Optional[str], described("RUN_DIR")] = None
    """evaluate the finished run in this directory instead of training: its saved actor, greedy, for
    --eval-episodes episodes; prints mean return, failure rate and episode length (other flags are refused)"""
    capture_video: bool = False
    """with --evaluate: record the first episode as RUN_DIR/videos/evaluate-episode-0.mp4"""


def validate(args: Args):
    """Resolve the per-environment defaults and check every value before anything is written."""
    try:
        # Quiet here: on bad input the error must be the only line on stderr; main() says the mapping.
        spec = resolve_env(args.env_id, verbose=False)
    except EnvSpecError as e:
        raise ArgumentError(str(e))
    require(not spec.discrete, f"{args.env_id} has discrete actions: SAC is continuous only (BASE2); "
                               "use baselines/vpg_discrete.py or pspo_discrete.py")
    args.epochs = spec.epochs if args.epochs is None else args.epochs
    args.penalty = spec.penalty if args.penalty is None else args.penalty
    for name in ("epochs", "steps_per_epoch", "num_envs", "batch_size", "update_every", "replay_size", "hidden",
                 "eval_episodes"):
        require(getattr(args, name) > 0, f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("start_steps", "update_after", "eval_every", "checkpoint_every"):
        require(getattr(args, name) >= 0, f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    require(args.steps_per_epoch % args.num_envs == 0,
            f"--num-envs ({args.num_envs}) must divide --steps-per-epoch ({args.steps_per_epoch})")
    require(args.update_every % args.num_envs == 0,
            f"--num-envs ({args.num_envs}) must divide --update-every ({args.update_every})")
    require(0.0 < args.gamma <= 1.0, f"--gamma must be in (0, 1], got {args.gamma}")
    require(0.0 <= args.polyak < 1.0, f"--polyak must be in [0, 1), got {args.polyak}")
    require(args.lr > 0, f"--lr must be positive, got {args.lr}")
    require(args.alpha > 0 and np.isfinite(args.alpha), f"--alpha must be positive, got {args.alpha}")
    require(args.target_entropy is None or np.isfinite(args.target_entropy), "--target-entropy must be finite")
    require(np.isfinite(args.penalty), f"--penalty must be finite, got {args.penalty}")
    if args.evaluate is None:
        check_output_dir(args.output_dir)
    return spec


# ---------------------------------------------------------------------------------------------
# Networks and the pure functions the jitted update is built from
# ---------------------------------------------------------------------------------------------

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # Spinning Up's clamp of the policy's log-std


class MLP(nn.Module):
    """Two ReLU hidden layers (Spinning Up's SAC: 256-256 ReLU)."""
    out: int
    hidden: int = 256

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.out)(x)


class SquashedGaussianActor(nn.Module):
    """u ~ N(mu(s), diag(std(s))^2), a = tanh(u) in [-1, 1]^A: a shared trunk, mean and log-std heads."""
    action_dim: int
    hidden: int = 256

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden)(x))
        mu = nn.Dense(self.action_dim)(x)
        log_std = jnp.clip(nn.Dense(self.action_dim)(x), LOG_STD_MIN, LOG_STD_MAX)
        return mu, log_std


class QNetwork(nn.Module):
    """Q(s, a) from the concatenated [observation, normalised action]."""
    hidden: int = 256

    @nn.compact
    def __call__(self, obs, action):
        return MLP(1, self.hidden)(jnp.concatenate([obs, action], axis=-1))[..., 0]


def squashed_sample(mu, log_std, key):
    """A reparameterised sample a = tanh(mu + std * eps) and its log-density in [-1, 1]^A:
    log N(u) - sum log(1 - tanh(u)^2), the correction written stably as 2 (log 2 - u - softplus(-2u))
    (Spinning Up, from the SAC paper's appendix C)."""
    u = mu + jnp.exp(log_std) * jax.random.normal(key, mu.shape)
    logp = (-0.5 * ((u - mu) * jnp.exp(-log_std)) ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)).sum(-1)
    logp -= (2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))).sum(-1)
    return jnp.tanh(u), logp


def critic_target(rewards, terminated, next_q1, next_q2, next_logp, alpha, gamma):
    """The soft Bellman backup y = r + gamma (1 - terminated) (min(Q1_targ, Q2_targ)(s', a') - alpha log pi(a'|s')),
    a' ~ pi(.|s'). `terminated` (failure or native end) cuts the bootstrap; a time-limit truncation
    is not a termination, so it keeps it (s' is then the final observation)."""
    soft_value = jnp.minimum(next_q1, next_q2) - alpha * next_logp
    return rewards + gamma * (1.0 - terminated) * soft_value


def polyak_update(target, online, polyak):
    return jax.tree.map(lambda t, o: polyak * t + (1.0 - polyak) * o, target, online)


def replay_state(rb, ptr, size):
    """The checkpointable replay buffer: its filled rows (all of them once the ring has wrapped),
    the write pointer, the size and the capacity."""
    return {"data": {k: v[:size] for k, v in rb.items()}, "ptr": int(ptr), "size": int(size),
            "capacity": len(rb["rewards"])}


def restore_replay(rb, saved):
    """Fill the empty buffer `rb` from a checkpoint's `replay_state`; returns (ptr, size). Where the
    capacity differs (a resume that changes --epochs moves the cap min(replay_size, epochs * N)),
    the newest transitions that fit are kept, oldest first."""
    capacity, size, data = len(rb["rewards"]), saved["size"], saved["data"]
    if saved["capacity"] == capacity:
        for k, v in rb.items():
            v[:size] = data[k]
        return saved["ptr"], size
    order = (saved["ptr"] + np.arange(size)) % saved["capacity"] if size == saved["capacity"] else np.arange(size)
    order = order[len(order) - min(size, capacity):]
    for k, v in rb.items():
        v[:len(order)] = data[k][order]
    return len(order) % capacity, len(order)


def main(args: Args, spec, checkpoint: dict | None = None) -> None:
    resolve_env(args.env_id)  # says in one line when a paper id maps to its gymnasium 1.x successor

    # -- Environment set-up (before the run directory, so config.json holds the resolved target entropy)
    E = args.num_envs
    T = args.steps_per_epoch // E
    N = T * E
    envs = make_vector_env(spec.gym_id, E, args.penalty, verbose=False)
    obs_dim = envs.single_observation_space.shape[0]
    action_dim = envs.single_action_space.shape[0]
    low = np.asarray(envs.single_action_space.low, np.float32)
    high = np.asarray(envs.single_action_space.high, np.float32)
    to_env = lambda a: low + 0.5 * (np.asarray(a) + 1.0) * (high - low)  # [-1, 1]^A -> [low, high]
    eval_envs = make_vector_env(spec.gym_id, args.eval_episodes, args.penalty, verbose=False) if args.eval_every else None
    args.target_entropy = float(-action_dim if args.target_entropy is None else args.target_entropy)
    target_entropy = args.target_entropy

    if args.evaluate is None:  # --evaluate RUN_DIR writes nothing
        run_name = f"{spec.gym_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        columns = BASE_COLUMNS + ["q_loss", "policy_loss", "alpha", "entropy"]
        run = Run(args, "baselines/sac_continuous", run_name, columns, {"gym_id": spec.gym_id}, checkpoint)

    # -- Networks --------------------------------------------------------------------------------
    actor = SquashedGaussianActor(action_dim, args.hidden)
    qnet = QNetwork(args.hidden)
    key = jax.random.PRNGKey(args.seed)
    key, actor_key, q1_key, q2_key = jax.random.split(key, 4)
    dummy_obs, dummy_act = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
    # init jitted: one compile, cached on disk, instead of ~40 op-by-op ones (~0.9 s of start-up); same values
    q_params = {"q1": jax.jit(qnet.init)(q1_key, dummy_obs, dummy_act), "q2": jax.jit(qnet.init)(q2_key, dummy_obs, dummy_act)}
    actor_state = TrainState.create(apply_fn=actor.apply, params=jax.jit(actor.init)(actor_key, dummy_obs), tx=optax.adam(args.lr))
    q_state = TrainState.create(apply_fn=qnet.apply, params=q_params, tx=optax.adam(args.lr))  # one optimiser, both Qs
    q_target = jax.tree.map(jnp.array, q_params)
    alpha_state = TrainState.create(apply_fn=None, params={"log_alpha": jnp.log(jnp.float32(args.alpha))},
                                  tx=optax.adam(args.lr))

    def q_both(params, obs, act):
        return qnet.apply(params["q1"], obs, act), qnet.apply(params["q2"], obs, act)

    # -- Jitted functions ----------------------------------------------------------------------
    def select_action(actor_params, obs, key):
        """a ~ pi(.|s) in [-1, 1]^A for all envs."""
        key, sub = jax.random.split(key)
        action, _ = squashed_sample(*actor.apply(actor_params, obs), sub)
        return action, key

    def gradient_step(carry, batch):
        """One SAC update, in Spinning Up's order: the Q networks on the soft Bellman backup, the
        policy against the updated (frozen) Qs, the temperature, then the polyak target update."""
        actor_state, q_state, q_target, alpha_state, key = carry
        key, next_key, pi_key = jax.random.split(key, 3)
        alpha = jnp.exp(alpha_state.params["log_alpha"])

        next_action, next_logp = squashed_sample(*actor.apply(actor_state.params, batch["next_obs"]), next_key)
        next_q1, next_q2 = q_both(q_target, batch["next_obs"], next_action)
        y = jax.lax.stop_gradient(critic_target(batch["rewards"], batch["terminated"], next_q1, next_q2, next_logp,
                                                alpha, args.gamma))

        def q_loss_fn(params):
            q1, q2 = q_both(params, batch["obs"], batch["actions"])
            return ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()

        q_loss, gq = jax.value_and_grad(q_loss_fn)(q_state.params)
        q_state = q_state.apply_gradients(grads=gq)

        def pi_loss_fn(params):
            action, logp = squashed_sample(*actor.apply(params, batch["obs"]), pi_key)
            q1, q2 = q_both(q_state.params, batch["obs"], action)
            return (alpha * logp - jnp.minimum(q1, q2)).mean(), logp

        (pi_loss, logp), gp = jax.value_and_grad(pi_loss_fn, has_aux=True)(actor_state.params)
        actor_state = actor_state.apply_gradients(grads=gp)

        if args.autotune:  # SAC v2: minimise -log_alpha * (log pi + target_entropy)
            ga = jax.grad(lambda p: -(p["log_alpha"] * jax.lax.stop_gradient(logp + target_entropy)).mean())(
                alpha_state.params)
            alpha_state = alpha_state.apply_gradients(grads=ga)

        q_target = polyak_update(q_target, q_state.params, args.polyak)
        return (actor_state, q_state, q_target, alpha_state, key), (q_loss, pi_loss, alpha, -logp.mean())

    def update(actor_state, q_state, q_target, alpha_state, batches, key):
        """`update_every` gradient steps, one per leading row of `batches`, in one lax.scan."""
        (actor_state, q_state, q_target, alpha_state, key), metrics = jax.lax.scan(
            gradient_step, (actor_state, q_state, q_target, alpha_state, key), batches)
        return actor_state, q_state, q_target, alpha_state, key, jax.tree.map(jnp.mean, metrics)

    def greedy_action(actor_params, obs):
        """Evaluation: the deterministic action tanh(mean), in [-1, 1]^A."""
        return jnp.tanh(actor.apply(actor_params, obs)[0])

    def policy_action(actor_params, shield_arrays, obs, key, epsilon, deterministic, shielded):
        """An agent's action drawn from pi (load(...).predict(obs, deterministic=False)). A baseline has no
        shield: `shield_arrays`, `epsilon` and the flags go unused (the PSPO scripts' signature)."""
        action, key = select_action(actor_params, obs, key)
        return to_env(action), None, None, None, key

    select_action, update, greedy_action = (TimedJit(f) for f in (select_action, update, greedy_action))
    jitted = (select_action, update, greedy_action)
    compile_seconds = lambda: sum(f.compile_seconds for f in jitted)

    def evaluate(actor_params, seed):
        """The policy alone, deterministic: `eval_episodes` episodes, one per eval env."""
        result = evaluate_episodes(eval_envs, lambda obs: to_env(greedy_action(actor_params, obs)), seed)
        return float(result["returns"].mean()), float(result["failed"].mean())

    if args.evaluate is not None:  # --evaluate RUN_DIR: the saved actor; nothing is trained
        return load_agent(args, spec, actor_state.params, lambda params, obs: to_env(greedy_action(params, obs)),
                          policy_action)

    # -- Replay buffer: preallocated numpy, a ring over `capacity` transitions ---------------------
    capacity = min(args.replay_size, args.epochs * N)
    rb = {"obs": np.zeros((capacity, obs_dim), np.float32), "actions": np.zeros((capacity, action_dim), np.float32),
          "rewards": np.zeros(capacity, np.float32), "next_obs": np.zeros((capacity, obs_dim), np.float32),
          "terminated": np.zeros(capacity, np.float32)}
    rb_ptr = rb_size = 0
    rng = np.random.default_rng(args.seed)  # random actions and replay sampling

    # -- Resume: the checkpoint holds everything but the envs, which start fresh episodes ------
    # (whether start_steps and update_after have passed follows from the restored global_step)
    first_epoch, reset_seed = 1, args.seed
    counters = {"global_step": 0, "cumulative_episodes": 0, "cumulative_failures": 0}
    if checkpoint is not None:
        saved = checkpoint["state"]
        actor_state, q_state = actor_state.replace(**saved["actor"]), q_state.replace(**saved["critic"])
        q_target, alpha_state = jax.tree.map(jnp.asarray, saved["critic_target"]), alpha_state.replace(**saved["alpha"])
        rb_ptr, rb_size = restore_replay(rb, saved["replay"])
        rng.bit_generator.state = saved["rng"]
        key, counters = jnp.asarray(saved["key"]), checkpoint["counters"]
        first_epoch = checkpoint["epoch"] + 1
        reset_seed = args.seed + 7919 * first_epoch  # fresh episodes, distinct from the first run's
        print(f"[resume] {run.dir}: continuing at epoch {first_epoch} of {args.epochs}; "
              "the episodes in progress at the checkpoint start again", file=sys.stderr)
    global_step, cum_episodes, cum_failures = (
        counters["global_step"], counters["cumulative_episodes"], counters["cumulative_failures"])
    obs, _ = envs.reset(seed=reset_seed)
    ep_return, ep_length = np.zeros(E), np.zeros(E, np.int64)
    bar = progress(args.epochs, args.quiet, f"SAC {spec.gym_id}")
    bar.update(first_epoch - 1)

    def learner_state():
        """The checkpointed state but the replay buffer: networks, optimisers, temperature, RNGs."""
        return {"actor": to_host(actor_state), "critic": to_host(q_state), "critic_target": jax.device_get(q_target),
                "alpha": to_host(alpha_state), "rng": rng.bit_generator.state, "key": np.asarray(key)}

    for epoch in range(first_epoch, args.epochs + 1):
        epoch_start, compile_before = time.perf_counter(), compile_seconds()
        good_counters = {"global_step": global_step, "cumulative_episodes": cum_episodes,
                         "cumulative_failures": cum_failures}
        good_state = learner_state()
        # The replay buffer as the epoch started: its size and pointer, and the rows the epoch's N
        # transitions will overwrite (a copy of N rows, not of the whole buffer).
        good_ptr, good_size = rb_ptr, rb_size
        undo_idx = (rb_ptr + np.arange(min(N, capacity))) % capacity
        undo = {k: v[undo_idx].copy() for k, v in rb.items()}

        def guard(phase, values=(), trees=()):
            """Stop on a non-finite loss or parameter, checkpointing the state the epoch started from."""
            try:
                check_finite(phase, epoch, values, trees)
            except NonFiniteError:
                for k, v in rb.items():
                    v[undo_idx] = undo[k]
                run.save_checkpoint(epoch - 1, good_counters, **good_state,
                                    replay=replay_state(rb, good_ptr, good_size))
                raise

        ep_returns, ep_lengths, n_failures, update_seconds, metrics = [], [], 0, 0.0, []

        for t in range(T):
            # -- Act: uniformly random for the first start_steps, then a ~ pi(.|s) ----------------
            if global_step < args.start_steps:
                action = rng.uniform(-1.0, 1.0, (E, action_dim)).astype(np.float32)
            else:
                action, key = select_action(actor_state.params, obs, key)
                action = np.asarray(action)
            next_obs, reward, terminated, truncated, info = envs.step(to_env(action))
            unsafe, has_final = step_outcome(info, E)
            done = terminated | truncated

            # -- Store (s, a, r, s', terminated): s' is the true next observation ----------------
            real_next = next_obs.copy()
            for i in np.flatnonzero(has_final):
                real_next[i] = info["final_obs"][i]
            idx = (rb_ptr + np.arange(E)) % capacity
            rb["obs"][idx], rb["actions"][idx], rb["rewards"][idx] = obs, action, reward
            rb["next_obs"][idx], rb["terminated"][idx] = real_next, terminated  # truncated: not terminated
            rb_ptr, rb_size = (rb_ptr + E) % capacity, min(rb_size + E, capacity)

            ep_return += reward
            ep_length += 1
            if done.any():
                ep_returns.extend(ep_return[done])
                ep_lengths.extend(ep_length[done])
                ep_return[done], ep_length[done] = 0.0, 0
            n_failures += int(unsafe.sum())
            obs = next_obs
            global_step += E

            # -- Update: update_every gradient steps every update_every env steps -----------------
            if global_step >= args.update_after and global_step % args.update_every == 0:
                update_start = time.perf_counter()
                sample = rng.integers(0, rb_size, (args.update_every, args.batch_size))
                batches = {k: jnp.asarray(v[sample]) for k, v in rb.items()}
                actor_state, q_state, q_target, alpha_state, key, m = update(
                    actor_state, q_state, q_target, alpha_state, batches, key)
                jax.block_until_ready(m)
                guard("update (Q, policy or temperature loss, or parameters)", m,
                      (actor_state.params, q_state.params, q_target, alpha_state.params))
                metrics.append(m)
                update_seconds += time.perf_counter() - update_start
        end = time.perf_counter()
        epoch_compile = compile_seconds() - compile_before

        cum_episodes += len(ep_returns)
        cum_failures += n_failures
        row = {
            "epoch": epoch, "global_step": global_step, "episodes": len(ep_returns), "failures": n_failures,
            "cumulative_episodes": cum_episodes, "cumulative_failures": cum_failures,
            "episodic_return": float(np.mean(ep_returns)) if ep_returns else None,
            "episodic_length": float(np.mean(ep_lengths)) if ep_lengths else None,
            "sps": N / max(end - epoch_start - epoch_compile, 1e-9), "wall_time": run.elapsed(),
            "collect_seconds": end - epoch_start - update_seconds, "update_seconds": update_seconds,
            "compile_seconds": epoch_compile,
        }
        if metrics:  # the mean over this epoch's update calls; empty before update_after
            m = np.asarray(metrics).mean(axis=0)
            row.update(q_loss=float(m[0]), policy_loss=float(m[1]), alpha=float(m[2]), entropy=float(m[3]))
        if args.eval_every and (epoch % args.eval_every == 0 or epoch == args.epochs):
            row["eval_return"], row["eval_failure_rate"] = evaluate(actor_state.params, args.seed + 10_000 + epoch)
        run.log(row)
        bar.set_postfix(ret=f"{np.mean(ep_returns) if ep_returns else float('nan'):.1f}", failures=cum_failures,
                        sps=f"{row['sps']:.0f}")
        bar.update(1)
        run.end_epoch(epoch, {"global_step": global_step, "cumulative_episodes": cum_episodes,
                              "cumulative_failures": cum_failures},
                      replay=replay_state(rb, rb_ptr, rb_size), **learner_state())
    bar.close()

    # -- Save the final policy, Q networks, targets and temperature -----------------------------
    with open(run.path("actor.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(actor_state.params))
    with open(run.path("critic.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(q_state.params))
    with open(run.path("critic_target.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(q_target))
    with open(run.path("alpha.json"), "w") as f:
        json.dump({"alpha": float(jnp.exp(alpha_state.params["log_alpha"])), "target_entropy": target_entropy,
                   "action_low": low.tolist(), "action_high": high.tolist()}, f, indent=2)
    run.close()
    envs.close()
    if eval_envs is not None:
        eval_envs.close()
    print(f"{run.dir}: {cum_failures} failed / {cum_episodes} episodes in {run.elapsed():.1f} s",
          file=sys.stderr)


def load(run_dir):
    """A finished run of this script as an agent for your own code: `load(run_dir).predict(obs,
    deterministic=True) -> (action, info)` (shield.runs.Agent; README, "Evaluate and plot what you
    trained"). Raises ArgumentError, in one line, for what --evaluate refuses."""
    return load_run(run_dir, Args, "baselines/sac_continuous", validate, main)


if __name__ == "__main__":
    cli_main(Args, "baselines/sac_continuous", validate, main)
