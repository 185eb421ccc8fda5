"""BASE3 of the paper for continuous actions (InvertedPendulum, LunarLanderContinuous): Vanilla
Policy Gradient with the failure penalty, as OpenAI Spinning Up's `vpg` (the paper's implementation
of its baselines).

Each epoch: collect --steps-per-epoch env steps with the current policy (the safety wrapper
terminates an episode on a Table 1 violation and replaces its reward by the penalty), compute
GAE-lambda advantages and discounted rewards-to-go, take ONE policy-gradient step on the whole
batch and fit the value baseline with 80 Adam steps. No shield, no auxiliary policy: the same
metrics as PSPO, so a wandb report overlays them by name.

The policy is a diagonal Gaussian with a state-independent log-std (Spinning Up's MLPGaussianActor).
Two action spaces, as in pspo_continuous.py: the buffer stores the action *as sampled* (its log-prob
is what the gradient needs); the env executes it clipped to the action space.

    python baselines/vpg_continuous.py                        # InvertedPendulum, the Table 2 budget
    python baselines/vpg_continuous.py --env-id LunarLanderContinuous-v2
"""

from __future__ import annotations

import os
import sys

# Run as `python baselines/vpg_continuous.py` from the repo root: put the repo root (this file's
# grandparent directory) on sys.path so that the shared `shield` package imports.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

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
    """seed of the networks and the envs"""
    epochs: Annotated[Optional[int], described("INT")] = None
    """training epochs (default: the Table 2 budget, InvertedPendulum 100, LunarLanderContinuous 200)"""
    steps_per_epoch: int = 4000
    """env steps per epoch over all envs: the batch of the one policy-gradient step"""
    num_envs: int = 8
    """parallel envs (SyncVectorEnv); must divide --steps-per-epoch"""
    penalty: Annotated[Optional[float], described("FLOAT")] = None
    """reward that replaces the env's on a violation (default: Table 1)"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.97
    """GAE lambda (the advantages; the value targets are the discounted rewards-to-go)"""
    pi_lr: float = 3e-4
    """policy learning rate (Adam), one step per epoch"""
    vf_lr: float = 1e-3
    """value-function learning rate (Adam)"""
    train_v_iters: int = 80
    """full-batch Adam steps on the value function per epoch"""
    hidden: int = 64
    """width of the two tanh hidden layers of the policy mean and the value function"""
    init_log_std: float = -0.5
    """initial log standard deviation of the Gaussian policy (Spinning Up: -0.5)"""

    # Evaluation and output
    eval_every: int = 10
    """evaluate the policy (its mean action, clipped) every this many epochs and at the end; 0: never"""
    eval_episodes: int = 10
    """episodes per evaluation (and of --evaluate)"""
    output_dir: str = "runs"
    """where the run directory is created"""
    exp_name: str = "vpg_continuous"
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
    require(not spec.discrete, f"{args.env_id} has discrete actions: use baselines/vpg_discrete.py")
    args.epochs = spec.epochs if args.epochs is None else args.epochs
    args.penalty = spec.penalty if args.penalty is None else args.penalty
    for name in ("epochs", "steps_per_epoch", "num_envs", "train_v_iters", "hidden", "eval_episodes"):
        require(getattr(args, name) > 0, f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    require(args.eval_every >= 0, f"--eval-every must be >= 0, got {args.eval_every}")
    require(args.checkpoint_every >= 0, f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    require(args.steps_per_epoch % args.num_envs == 0,
            f"--num-envs ({args.num_envs}) must divide --steps-per-epoch ({args.steps_per_epoch})")
    require(0.0 < args.gamma <= 1.0 and 0.0 <= args.gae_lambda <= 1.0, "--gamma must be in (0, 1], --gae-lambda in [0, 1]")
    for name in ("pi_lr", "vf_lr"):
        require(getattr(args, name) > 0, f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    require(np.isfinite(args.penalty), f"--penalty must be finite, got {args.penalty}")
    require(-10.0 <= args.init_log_std <= 2.0, f"--init-log-std must be in [-10, 2], got {args.init_log_std}")
    if args.evaluate is None:
        check_output_dir(args.output_dir)
    return spec


# ---------------------------------------------------------------------------------------------
# Networks and the pure functions the jitted update is built from
# ---------------------------------------------------------------------------------------------


class MLP(nn.Module):
    """Two tanh hidden layers, orthogonal init (policy-mean head scale 0.01, value head 1.0)."""
    out: int
    hidden: int = 64
    head_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.tanh(nn.Dense(self.hidden, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.head_scale))(x)


class GaussianActor(nn.Module):
    """pi(a|s) = N(mean(s), diag(exp(log_std))^2): the mean from a 64-64 tanh MLP, the log-std a
    learned parameter per action dimension that does not depend on the state. Returns (mean, log_std)."""
    action_dim: int
    hidden: int = 64
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, x):
        mean = MLP(self.action_dim, self.hidden, head_scale=0.01)(x)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))
        return mean, jnp.broadcast_to(log_std, mean.shape)


def gaussian_log_prob(mean, log_std, x):
    """log N(x; mean, diag(exp(log_std)^2)), summed over the action dimensions (last axis)."""
    z = (x - mean) * jnp.exp(-log_std)
    return (-0.5 * z ** 2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)).sum(-1)


def gaussian_entropy(log_std):
    """Differential entropy of the diagonal Gaussian: sum over dims of log_std + (1 + log 2 pi) / 2."""
    return (log_std + 0.5 * (1.0 + jnp.log(2.0 * jnp.pi))).sum(-1)


def gae(rewards, values, next_values, terminated, dones, gamma, lam):
    """Generalised advantage estimation over (T, E) arrays (as pspo_discrete.gae). `next_values[t]`
    is V of the true next state (V(final_obs) when the episode was truncated at t), so a truncated
    episode is bootstrapped; `terminated` cuts the bootstrap; `dones` cuts the recursion. With
    lam = 1, `adv + values` is Spinning Up's discounted reward-to-go, bootstrapped where an episode
    was cut. Returns (advantages, advantages + values)."""
    deltas = rewards + gamma * next_values * (1.0 - terminated) - values

    def back(carry, x):
        delta, done = x
        carry = delta + gamma * lam * (1.0 - done) * carry
        return carry, carry

    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (deltas, dones), reverse=True)
    return adv, adv + values


def vpg_policy_loss(logp, adv):
    """The vanilla policy-gradient surrogate, to minimise: -mean(log pi(a|s) * A). Its gradient is
    the REINFORCE estimator with a baseline (Spinning Up's `loss_pi`)."""
    return -(logp * adv).mean()


def approx_kl(new_logp, old_logp):
    """KL(old || new) estimate (ratio - 1) - log ratio, as PSPO's approx_kl."""
    log_ratio = new_logp - old_logp
    return ((jnp.exp(log_ratio) - 1) - log_ratio).mean()


def main(args: Args, spec, checkpoint: dict | None = None) -> None:
    resolve_env(args.env_id)  # says in one line when a paper id maps to its gymnasium 1.x successor
    if args.evaluate is None:  # --evaluate RUN_DIR writes nothing
        columns = BASE_COLUMNS + ["policy_loss", "value_loss", "entropy", "approx_kl"]
        run_name = f"{spec.gym_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run = Run(args, "baselines/vpg_continuous", run_name, columns, {"gym_id": spec.gym_id}, checkpoint)

    # -- Environment set-up ------------------------------------------------------------------
    E = args.num_envs
    T = args.steps_per_epoch // E
    N = T * E
    envs = make_vector_env(spec.gym_id, E, args.penalty, verbose=False)
    obs_dim = envs.single_observation_space.shape[0]
    action_dim = envs.single_action_space.shape[0]
    low = jnp.asarray(envs.single_action_space.low, jnp.float32)
    high = jnp.asarray(envs.single_action_space.high, jnp.float32)
    eval_envs = make_vector_env(spec.gym_id, args.eval_episodes, args.penalty, verbose=False) if args.eval_every else None

    # -- Networks --------------------------------------------------------------------------------
    actor = GaussianActor(action_dim, args.hidden, args.init_log_std)
    critic = MLP(1, args.hidden, head_scale=1.0)
    key = jax.random.PRNGKey(args.seed)
    key, actor_key, critic_key = jax.random.split(key, 3)
    dummy = jnp.zeros((1, obs_dim))
    # init jitted: one compile, cached on disk, instead of ~40 op-by-op ones (~0.9 s of start-up); same values
    actor_state = TrainState.create(apply_fn=actor.apply, params=jax.jit(actor.init)(actor_key, dummy), tx=optax.adam(args.pi_lr))
    critic_state = TrainState.create(apply_fn=critic.apply, params=jax.jit(critic.init)(critic_key, dummy), tx=optax.adam(args.vf_lr))
    value_fn = lambda params, obs: critic.apply(params, obs)[..., 0]

    def log_prob_entropy(params, obs, actions):
        mean, log_std = actor.apply(params, obs)
        return gaussian_log_prob(mean, log_std, actions), gaussian_entropy(log_std)

    # -- Jitted functions ----------------------------------------------------------------------
    def select_action(actor_params, critic_params, obs, key):
        """One env step for all envs: a ~ pi(.|s) as sampled, the same clipped to the action space
        (what the env executes), the log-prob of the sampled one and V(s)."""
        mean, log_std = actor.apply(actor_params, obs)
        key, sub = jax.random.split(key)
        sampled = mean + jnp.exp(log_std) * jax.random.normal(sub, mean.shape)
        return (sampled, jnp.clip(sampled, low, high), gaussian_log_prob(mean, log_std, sampled),
                value_fn(critic_params, obs), key)

    def advantages(rewards, values, next_values, terminated, dones):
        """GAE-lambda advantages, and the lam = 1 returns (rewards-to-go) as value targets."""
        adv, _ = gae(rewards, values, next_values, terminated, dones, args.gamma, args.gae_lambda)
        _, returns = gae(rewards, values, next_values, terminated, dones, args.gamma, 1.0)
        return adv, returns

    def update(actor_state, critic_state, batch):
        """Spinning Up's vpg update: one policy-gradient step on the whole batch (normalised
        advantages), then `train_v_iters` full-batch Adam steps of the value function."""
        adv = (batch["adv"] - batch["adv"].mean()) / (batch["adv"].std() + 1e-8)

        def pi_loss(params):
            logp, ent = log_prob_entropy(params, batch["obs"], batch["actions"])
            return vpg_policy_loss(logp, adv), ent.mean()

        (pg_loss, entropy), g = jax.value_and_grad(pi_loss, has_aux=True)(actor_state.params)
        actor_state = actor_state.apply_gradients(grads=g)
        new_logp, _ = log_prob_entropy(actor_state.params, batch["obs"], batch["actions"])
        kl = approx_kl(new_logp, batch["logp"])

        def v_step(c_s, _):
            v_loss, gv = jax.value_and_grad(
                lambda p: 0.5 * ((value_fn(p, batch["obs"]) - batch["returns"]) ** 2).mean())(c_s.params)
            return c_s.apply_gradients(grads=gv), v_loss

        critic_state, v_losses = jax.lax.scan(v_step, critic_state, None, length=args.train_v_iters)
        return actor_state, critic_state, (pg_loss, v_losses.mean(), entropy, kl)

    def greedy_action(actor_params, obs):
        """Evaluation: the mean action, clipped to the action space."""
        return jnp.clip(actor.apply(actor_params, obs)[0], low, high)

    def policy_action(actor_params, shield_arrays, obs, key, epsilon, deterministic, shielded):
        """An agent's action drawn from pi (load(...).predict(obs, deterministic=False)). A baseline has no
        shield: `shield_arrays`, `epsilon` and the flags go unused (the PSPO scripts' signature)."""
        mean, log_std = actor.apply(actor_params, obs)
        key, sub = jax.random.split(key)
        return jnp.clip(mean + jnp.exp(log_std) * jax.random.normal(sub, mean.shape), low, high), None, None, None, key

    select_action, advantages, update, greedy_action, value_jit, policy_action = (
        TimedJit(f) for f in (select_action, advantages, update, greedy_action, value_fn, policy_action))
    jitted = (select_action, advantages, update, greedy_action, value_jit)
    compile_seconds = lambda: sum(f.compile_seconds for f in jitted)

    def evaluate(actor_params, seed):
        """The policy alone, its mean action: `eval_episodes` episodes, one per eval env."""
        result = evaluate_episodes(eval_envs, lambda obs: greedy_action(actor_params, obs), seed)
        return float(result["returns"].mean()), float(result["failed"].mean())

    if args.evaluate is not None:  # --evaluate RUN_DIR: the saved actor; nothing is trained
        return load_agent(args, spec, actor_state.params, greedy_action, policy_action)

    # -- Buffers, reused every epoch (static shapes) -------------------------------------------
    buf_obs = np.zeros((T, E, obs_dim), np.float32)
    buf_actions = np.zeros((T, E, action_dim), np.float32)  # as sampled (unclipped), for the log-prob
    buf_logp = np.zeros((T, E), np.float32)
    buf_values = np.zeros((T, E), np.float32)
    buf_rewards = np.zeros((T, E), np.float32)
    buf_terminated = np.zeros((T, E), np.float32)
    buf_dones = np.zeros((T, E), np.float32)
    buf_next_values = np.zeros((T, E), np.float32)

    # -- Resume: the checkpoint holds everything but the envs, which start fresh episodes ------
    first_epoch, reset_seed = 1, args.seed
    counters = {"global_step": 0, "cumulative_episodes": 0, "cumulative_failures": 0}
    if checkpoint is not None:
        saved = checkpoint["state"]
        actor_state, critic_state = actor_state.replace(**saved["actor"]), critic_state.replace(**saved["critic"])
        key, counters = jnp.asarray(saved["key"]), checkpoint["counters"]
        first_epoch = checkpoint["epoch"] + 1
        reset_seed = args.seed + 7919 * first_epoch  # fresh episodes, distinct from the first run's
        print(f"[resume] {run.dir}: continuing at epoch {first_epoch} of {args.epochs}; "
              "the episodes in progress at the checkpoint start again", file=sys.stderr)
    global_step, cum_episodes, cum_failures = (
        counters["global_step"], counters["cumulative_episodes"], counters["cumulative_failures"])
    obs, _ = envs.reset(seed=reset_seed)
    ep_return, ep_length = np.zeros(E), np.zeros(E, np.int64)
    bar = progress(args.epochs, args.quiet, f"VPG {spec.gym_id}")
    bar.update(first_epoch - 1)

    for epoch in range(first_epoch, args.epochs + 1):
        epoch_start, compile_before = time.perf_counter(), compile_seconds()
        good_counters = {"global_step": global_step, "cumulative_episodes": cum_episodes,
                         "cumulative_failures": cum_failures}
        good_state = {"actor": to_host(actor_state), "critic": to_host(critic_state), "key": np.asarray(key)}

        def guard(phase, values=(), trees=()):
            """Stop on a non-finite loss or parameter, checkpointing the state the epoch started from."""
            try:
                check_finite(phase, epoch, values, trees)
            except NonFiniteError:
                run.save_checkpoint(epoch - 1, good_counters, **good_state)
                raise

        ep_returns, ep_lengths, n_failures = [], [], 0

        # -- Data collection ---------------------------------------------------------------------
        for t in range(T):
            sampled, executed, logp, value, key = select_action(actor_state.params, critic_state.params, obs, key)
            next_obs, reward, terminated, truncated, info = envs.step(np.asarray(executed))
            unsafe, has_final = step_outcome(info, E)
            done = terminated | truncated
            buf_obs[t], buf_actions[t], buf_logp[t], buf_values[t] = obs, sampled, logp, value
            buf_rewards[t], buf_terminated[t], buf_dones[t] = reward, terminated, done
            if truncated.any():  # time limit: bootstrap from V(final_obs), never a failure (docs/decisions.md 1.6)
                final = np.stack([info["final_obs"][i] if has_final[i] else next_obs[i] for i in range(E)])
                buf_next_values[t] = np.where(truncated, np.asarray(value_jit(critic_state.params, final)), 0.0)
            else:
                buf_next_values[t] = 0.0
            ep_return += reward
            ep_length += 1
            if done.any():
                ep_returns.extend(ep_return[done])
                ep_lengths.extend(ep_length[done])
                ep_return[done], ep_length[done] = 0.0, 0
            n_failures += int(unsafe.sum())
            obs = next_obs
        global_step += N
        collect_end = time.perf_counter()

        # V of the true next state: the next row's value, or V(final_obs) where an episode ended;
        # the episodes still running at the epoch's end are bootstrapped from V(obs).
        last_values = np.asarray(value_jit(critic_state.params, obs))
        next_values = np.concatenate([buf_values[1:], last_values[None]])
        next_values = np.where(buf_dones > 0, buf_next_values, next_values)
        adv, returns = advantages(jnp.asarray(buf_rewards), jnp.asarray(buf_values), jnp.asarray(next_values),
                                  jnp.asarray(buf_terminated), jnp.asarray(buf_dones))

        # -- Update ------------------------------------------------------------------------------
        flat = lambda x: jnp.asarray(x.reshape(N, *x.shape[2:]))
        batch = {"obs": flat(buf_obs), "actions": flat(buf_actions), "logp": flat(buf_logp), "adv": adv.reshape(N),
                 "returns": returns.reshape(N)}
        actor_state, critic_state, (pg_loss, v_loss, entropy, kl) = update(actor_state, critic_state, batch)
        guard("update (policy or value loss, or parameters)", (pg_loss, v_loss),
              (actor_state.params, critic_state.params))
        jax.block_until_ready(actor_state.params)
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
            "collect_seconds": collect_end - epoch_start, "update_seconds": end - collect_end,
            "compile_seconds": epoch_compile,
            "policy_loss": float(pg_loss), "value_loss": float(v_loss), "entropy": float(entropy),
            "approx_kl": float(kl),
        }
        if args.eval_every and (epoch % args.eval_every == 0 or epoch == args.epochs):
            row["eval_return"], row["eval_failure_rate"] = evaluate(actor_state.params, args.seed + 10_000 + epoch)
        run.log(row)
        bar.set_postfix(ret=f"{np.mean(ep_returns) if ep_returns else float('nan'):.1f}", failures=cum_failures,
                        sps=f"{row['sps']:.0f}")
        bar.update(1)
        run.end_epoch(epoch, {"global_step": global_step, "cumulative_episodes": cum_episodes,
                              "cumulative_failures": cum_failures},
                      actor=to_host(actor_state), critic=to_host(critic_state), key=np.asarray(key))
    bar.close()

    # -- Save the final policy and value function ------------------------------------------------
    with open(run.path("actor.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(actor_state.params))
    with open(run.path("critic.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(critic_state.params))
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
    return load_run(run_dir, Args, "baselines/vpg_continuous", validate, main)


if __name__ == "__main__":
    cli_main(Args, "baselines/vpg_continuous", validate, main)
