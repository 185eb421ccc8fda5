"""Phasic Safety-Oriented Policy Optimization (PSPO) for continuous actions: InvertedPendulum,
LunarLanderContinuous.

Reads top to bottom like Algorithm 1 of the paper ("Safe Reinforcement Learning through Phasic Safety
Oriented Policy Optimization"); comments "L5-28" point at its line numbers. Each epoch: data collection
under the learned shield (L5-28), the PPO policy phase (L29-33), the auxiliary policy phase (L34-38) and
AuxUpdate, the distillation of the auxiliary policy into the actor (L39-42). It mirrors pspo_discrete.py
section by section; what differs is the policy (a diagonal Gaussian) and the shield (features
[observation, action], binary label, docs/decisions.md 1.4).

Two action spaces meet here; every buffer says which one it holds:
  * the action *as sampled* from the Gaussian (unclipped): its log-prob is what PPO's ratio needs,
    so the exploration buffer EB and the unsafe buffer UB store it;
  * the action *as executed*, clipped to the env's action space: the env, the shield's features
    and the shield's memory see only this one.

No observation normalisation, on purpose: the networks, the shield and the constraints all see the
raw observation, so there are no running statistics to save with the model or to get wrong.

    python pspo_continuous.py                                       # the paper's InvertedPendulum experiment
    python pspo_continuous.py --env-id LunarLanderContinuous-v2 --epsilon 0.85
    python pspo_continuous.py --no-shield --no-aux                  # BASE1: PPO with the failure penalty
"""

from __future__ import annotations

import pickle
import sys
import time
from dataclasses import dataclass
from functools import partial
from typing import Annotated, Literal, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from flax.training.train_state import TrainState

from shield import (AdaptiveShield, EnvSpecError, evaluate_episodes, failures_after, forest_predict,
                    load_initial_shield, make_vector_env, on_rows, resolve_env, step_outcome)
from shield.recovery import DynamicsModel, recover, recovery_refusal
from shield.runs import (AUX_COLUMNS, BASE_COLUMNS, described, PPO_COLUMNS, SHIELD_COLUMNS, ArgumentError,
                         NonFiniteError, Run, TimedJit, check_finite, check_output_dir, cli_main, load_agent, load_run, progress,
                         require, to_host)


# beyond the paper: the departures of PSPO+ (README "Design decisions"). An option left unset takes its
# variant's value; `paper` is Algorithm 1 as published (but for when a refit takes effect: --shield-fit), `plus` the
# combination chosen from the screening in results/README.md, the same on every environment.
VARIANTS = {
    "paper": {"substitute_update": "paper", "label_horizon": 1, "distill_ub_weight": "once", "penalty_std_schedule": "constant",
              "epsilon": None, "recovery": "none", "substitute_gae": "continue"},  # epsilon None: Table 1's
    "plus": {"substitute_update": "penalty", "label_horizon": 10, "distill_ub_weight": "multiplicity", "epsilon": 0.6,
             "recovery": "model", "substitute_gae": "terminal", "penalty_std_schedule": "linear"},
}
SUBSTITUTE_WINDOW = 5  # substitute_failures: failures within this many steps of a substitution


@dataclass
class Args:
    env_id: str = "InvertedPendulum-v2"
    """environment: the paper's ids (InvertedPendulum-v2, LunarLanderContinuous-v2) or their gymnasium 1.x successors"""
    seed: int = 1
    """seed of the networks, the envs and the shield"""
    epochs: Annotated[Optional[int], described("INT")] = None
    """training epochs (default: the Table 2 budget, InvertedPendulum 100, LunarLanderContinuous 200)"""
    steps_per_epoch: int = 4000
    """env steps per epoch over all envs: the size of the exploration buffer EB"""
    num_envs: int = 16
    """parallel envs (SyncVectorEnv); must divide --steps-per-epoch. One jitted call per step serves them
    all, so more envs amortise its dispatch cost (16: 250 steps per env and epoch)"""
    epsilon: Annotated[Optional[float], described("FLOAT")] = None
    """shield threshold: an action is allowed iff P(unsafe) <= epsilon (default: paper Table 1's, plus 0.6)"""
    penalty: Annotated[Optional[float], described("FLOAT")] = None
    """reward that replaces the env's on a violation, and the return of unsafe-buffer samples (default: Table 1)"""
    n_ss_update: Annotated[Optional[int], described("INT")] = None
    """refit the shield every this many finished episodes (default: Table 1)"""
    n_max_samp: int = 10
    """candidate actions drawn per step; the first the shield allows is executed (L6-15)"""
    shield: bool = True
    """explore under the learned shield (off: no masking; the unsafe buffer holds only failures)"""
    aux: bool = True
    """run the auxiliary phase and AuxUpdate (with --no-shield: BASE1, PPO with penalty)"""
    variant: Literal["paper", "plus"] = "paper"
    """'paper': Algorithm 1 as published; 'plus': PSPO+, the departures below chosen from the screening
    (docs/pspo-plus.md). Explicit options override the variant's values"""

    # beyond the paper: each option defaults to its variant's value (paper: the first choice listed)
    substitute_update: Annotated[Optional[Literal["paper", "drop", "penalty", "both"]], described("{paper,drop,penalty,both}")] = None
    """PPO on a step where the first candidate was blocked and a later one executed: 'paper' trains on it as a
    sample of pi; 'drop' leaves it out of the policy loss (the critic keeps it); 'penalty' trains the blocked
    first candidate instead, as a one-step terminal with return PENALTY (Recovery RL); 'both' trains the two:
    the proposal on the penalty and the executed action on the executed path's advantage (GAE 'continue'),
    what to do besides what not to. Default: the variant's (paper: paper, plus: penalty; the discrete script's plus: both)"""
    label_horizon: Annotated[Optional[int], described("INT")] = None
    """the shield labels the H executed steps that end in a failure unsafe (1: the paper's one-step label).
    Default: the variant's (paper: 1, plus: 10)"""
    distill_ub_weight: Annotated[Optional[Literal["once", "multiplicity"]], described("{once,multiplicity}")] = None
    """AuxUpdate weight of a state in UB: 'once', or 'multiplicity' (its number of UB rows, as the paper's
    EB + UB concatenation counts it: n_max_samp at a fallback, one more if failed). Default: paper once, plus multiplicity"""
    recovery: Annotated[Optional[Literal["none", "model"]], described("{none,model}")] = None
    """'none': the shield alone (the paper). 'model': model predictive shielding on top: a dynamics model of
    this run's transitions checks the action about to run followed by pi's greedy actions, and where that
    path is predicted to break the constraint, the first action of a sequence predicted to stay safe
    longer runs instead (shield/recovery.py). Default: the variant's (paper: none, plus: model)"""
    substitute_gae: Annotated[Optional[Literal["continue", "terminal"]], described("{continue,terminal}")] = None
    """GAE on a substituted step: 'continue' follows the executed path; 'terminal' ends pi's episode there with
    return PENALTY (the blocked proposal's, as 'penalty' trains it), so the steps that led to it carry the
    failure pi was saved from, as PPO's failures do. Default: the variant's (paper: continue, plus: terminal)"""
    penalty_std_weight: float = 1.0
    """share W of the 'penalty' rows' gradient that reaches the log-std, one parameter for every state (0: they train
    the mean only): pushing down a proposal drawn near the mean widens pi everywhere (docs/pspo-plus.md). plus: 1"""
    penalty_std_schedule: Annotated[Optional[Literal["constant", "linear"]], described("{constant,linear}")] = None
    """W over the run: 'constant', or 'linear': W * (1 - (epoch - 1) / epochs), the full push while pi explores
    out of the early failures, fading as it should come to rest. Default: the variant's (paper: constant, plus: linear)"""

    # Policy phase (PPO)
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.97
    """GAE lambda (Spinning Up's PPO, the paper's back-end)"""
    actor_lr: float = 3e-4
    """actor learning rate (Adam), for the mean network and the log-std alike"""
    critic_lr: float = 1e-3
    """critic learning rate (Adam)"""
    update_epochs: int = 10
    """passes over EB in the policy phase"""
    num_minibatches: int = 8
    """minibatches per pass (policy, aux and distillation phases)"""
    clip_coef: float = 0.2
    """PPO clipping range"""
    ent_coef: float = 0.0
    """entropy bonus beta_s (policy and aux phases); 0 as in Spinning Up and CleanRL's continuous PPO, whose
    state-independent log-std explores enough on its own"""
    max_grad_norm: float = 0.5
    """global gradient-norm clip"""
    hidden: int = 64
    """width of the two hidden layers of the actor's mean, the critic and the auxiliary policy"""
    init_log_std: float = -0.5
    """initial log standard deviation of the Gaussian policy, one learned parameter per action dimension,
    independent of the state (-0.5, i.e. std 0.61, as Spinning Up)"""

    # Safety optimisation phase
    aux_epochs: int = 4
    """passes over EB + UB training the auxiliary policy (L34-38)"""
    aux_lr: float = 3e-4
    """auxiliary policy learning rate"""
    distill_epochs: int = 4
    """passes over the EB states distilling the targets into the actor (L39-42)"""
    distill_lr: float = 3e-4
    """distillation learning rate"""

    # Shield
    shield_trees: int = 50
    """trees in the random forest"""
    shield_max_depth: Annotated[Optional[int], described("INT")] = None
    """maximum tree depth (default: unlimited, as sklearn)"""
    shield_memory: int = 5_000
    """safe samples kept in the shield's reservoir (every unsafe sample is kept); a refit's cost grows with it"""
    shield_fit: Literal["paper", "background"] = "background"
    """beyond the paper, the default (README "Design decisions": the paper variant's 5-seed cells fail no
    more): "background" fits the forest on another thread while collection goes on (sklearn builds trees
    without the GIL); each fit takes effect at the next refit or at the end of its epoch, steps fixed in
    advance, so runs stay reproducible (the run's first fit, with no forest in force yet, at once); "paper"
    puts each fit in force at once (Algorithm 1 L27)"""
    shield_init: Annotated[Optional[str], described("PATH")] = None
    """beyond the paper, prior knowledge (not for the Table 2 comparison): an earlier run's directory or shield.pkl
    of the same env and shield kind; its memory starts this run's shield, fitted before the first step, so that
    the shield blocks from the start"""

    # Evaluation and output
    eval_every: int = 10
    """evaluate the actor alone (its mean action, clipped, no shield) every this many epochs and at the end; 0: never"""
    eval_episodes: int = 10
    """episodes per evaluation (and of --evaluate)"""
    output_dir: str = "runs"
    """where the run directory is created"""
    exp_name: str = "pspo_continuous"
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
    eval_shield: bool = False
    """with --evaluate: act under the run's saved shield (the greedy action is the first candidate, then draws from
    pi; the first allowed is executed), and its recovery where it trained with one; report how often each acted"""
    eval_recovery: bool = True
    """with --eval-shield: the run's recovery after the forest where it trained with one (off: the forest alone)"""
    capture_video: bool = False
    """with --evaluate: record the first episode as RUN_DIR/videos/evaluate-episode-0.mp4"""


def validate(args: Args):
    """Resolve the per-environment defaults and check every value before anything is written."""
    try:
        # Quiet here: on bad input the error must be the only line on stderr; main() says the mapping.
        spec = resolve_env(args.env_id, verbose=False)
    except EnvSpecError as e:
        raise ArgumentError(str(e))
    require(not spec.discrete, f"{args.env_id} has discrete actions: use pspo_discrete.py")
    for name, value in VARIANTS[args.variant].items():  # explicit flags override the variant
        if getattr(args, name) is None:
            setattr(args, name, value)
    for name in ("epochs", "epsilon", "penalty", "n_ss_update"):  # the env's Table 1 and 2 values where unset
        setattr(args, name, getattr(spec, name) if getattr(args, name) is None else getattr(args, name))
    require(0.0 <= args.epsilon <= 1.0, f"--epsilon must be in [0, 1], got {args.epsilon}")
    for name in ("epochs", "steps_per_epoch", "num_envs", "n_ss_update", "n_max_samp", "update_epochs",
                 "num_minibatches", "aux_epochs", "distill_epochs", "hidden", "shield_trees", "shield_memory",
                 "eval_episodes", "label_horizon"):
        require(getattr(args, name) > 0, f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    require(args.eval_every >= 0, f"--eval-every must be >= 0, got {args.eval_every}")
    require(args.checkpoint_every >= 0, f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    require(args.shield_max_depth is None or args.shield_max_depth > 0, "--shield-max-depth must be positive")
    require(args.steps_per_epoch % args.num_envs == 0,
            f"--num-envs ({args.num_envs}) must divide --steps-per-epoch ({args.steps_per_epoch})")
    require(args.steps_per_epoch % args.num_minibatches == 0,
            f"--num-minibatches ({args.num_minibatches}) must divide --steps-per-epoch ({args.steps_per_epoch})")
    require(0.0 < args.gamma <= 1.0 and 0.0 <= args.gae_lambda <= 1.0, "--gamma must be in (0, 1], --gae-lambda in [0, 1]")
    for name in ("actor_lr", "critic_lr", "aux_lr", "distill_lr", "clip_coef", "max_grad_norm"):
        require(getattr(args, name) > 0, f"--{name.replace('_', '-')} must be positive")
    require(args.ent_coef >= 0, "--ent-coef must be >= 0")
    require(np.isfinite(args.penalty), f"--penalty must be finite, got {args.penalty}")
    require(0.0 <= args.penalty_std_weight <= 1.0, f"--penalty-std-weight must be in [0, 1], got {args.penalty_std_weight}")
    require(-10.0 <= args.init_log_std <= 2.0, f"--init-log-std must be in [-10, 2], got {args.init_log_std}")
    if args.shield_init is not None and args.evaluate is None and args.resume is None:  # main() reads it again
        require(args.shield, "--shield-init starts the shield: not with --no-shield")
        try:
            load_initial_shield(args.shield_init, spec, False)
        except ValueError as e:
            raise ArgumentError(f"--shield-init: {e}")
    require(args.substitute_gae == "continue" or args.substitute_update != "paper",
            "--substitute-gae terminal (plus' default) ends pi's episode in the proposal's failure: with --substitute-update "
            "penalty, both or drop, not paper, which would train the executed action on it (or add --substitute-gae continue)")
    refusal = args.recovery == "model" and recovery_refusal(spec, args.shield)
    require(not refusal, str(refusal))
    if args.evaluate is None:
        check_output_dir(args.output_dir)
    return spec


# ---------------------------------------------------------------------------------------------
# Networks and the pure functions the jitted phases are built from
# ---------------------------------------------------------------------------------------------


class MLP(nn.Module):
    """Two tanh hidden layers, orthogonal init (actor head scale 0.01, critic head 1.0)."""
    out: int
    hidden: int = 64
    head_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        for _ in range(2):
            x = nn.tanh(nn.Dense(self.hidden, kernel_init=nn.initializers.orthogonal(np.sqrt(2)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.head_scale))(x)


class GaussianActor(nn.Module):
    """pi(a|s) = N(mean(s), diag(exp(log_std))^2): the mean from a 64-64 tanh MLP (head scale 0.01, so
    the first actions are centred on 0), the log-std a learned parameter per action dimension that
    does not depend on the state (as Spinning Up and CleanRL). Returns (mean, log_std), both (..., A)."""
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


def gaussian_kl(target_mean, target_log_std, mean, log_std):
    """KL(target || pi) per row between diagonal Gaussians, for the distillation (forward KL, frozen
    target): sum over dims of log(s_pi / s_t) + (s_t^2 + (mu_t - mu_pi)^2) / (2 s_pi^2) - 1/2."""
    numerator = jnp.exp(2.0 * target_log_std) + (target_mean - mean) ** 2
    return (log_std - target_log_std + 0.5 * numerator * jnp.exp(-2.0 * log_std) - 0.5).sum(-1)


def first_allowed(p_unsafe, epsilon):
    """Algo 1 L7-15 on candidates drawn all at once. p_unsafe: (E, K) P(unsafe) of the K
    candidates in draw order. Returns the index executed (first allowed; 0 if none is: the
    fallback), the blocked mask (every candidate before it, or all K on fallback) and the fallback flag."""
    allowed = p_unsafe <= epsilon
    any_allowed = allowed.any(axis=1)
    idx = jnp.where(any_allowed, jnp.argmax(allowed, axis=1), 0)
    k = jnp.arange(p_unsafe.shape[1])
    blocked = jnp.where(any_allowed[:, None], k[None, :] < idx[:, None], True)
    return idx, blocked, ~any_allowed


def shielded_sample(mean, log_std, key, obs, forest, epsilon, low, high, num_candidates, n_trees, use_shield=True,
                    greedy_first=False, recovery=None):
    """Algo 1 L6-15 for E envs at once: draw K = `num_candidates` actions per env from pi, query the
    compiled shield on the rows [obs, clipped candidate], take the first allowed candidate
    (fallback: the first). The first candidate of every env is queried first; the other K - 1 only of
    the envs whose first is blocked (the answer is the same, and the query costs ~K times less on the
    steps where nothing is blocked, which are most of them). `greedy_first`
    (--evaluate --eval-shield): the first candidate is the mean action. beyond the paper (--recovery model):
    `recovery` = (dynamics model arrays, EnvSpec, pi's greedy action of an observation): where the model
    predicts the executed action's path breaks the constraint, the recovery planner's action may run.

    Returns
      sampled    (E, A)    the chosen candidate as sampled (unclipped): EB stores it for PPO;
      executed   (E, A)    the same, clipped to [low, high]: what the env, and the shield memory, get;
      logp       (E,)      log pi(sampled | s), the old log-prob of the PPO ratio;
      candidates (E, K, A) every candidate as sampled: the blocked ones go to UB;
      blocked    (E, K)    candidates the shield refused before the executed one (all K on fallback);
      fallback   (E,)      no candidate was allowed;
      planned    (E,)      the recovery planner's action runs instead."""
    E, A = mean.shape
    K = num_candidates
    noise = jax.random.normal(key, (E, K, A))
    if greedy_first:
        noise = noise.at[:, 0].set(0.0)
    candidates = mean[:, None, :] + jnp.exp(log_std)[:, None, :] * noise  # as sampled
    clipped = jnp.clip(candidates, low, high)  # as executed
    if use_shield:
        features = jnp.concatenate([jnp.broadcast_to(obs[:, None, :], (E, K, obs.shape[-1])), clipped], axis=-1)
        # The binary shield has one output column: P(label 1 = unsafe) of each row.
        p_first = forest_predict(forest, features[:, 0], n_trees)[:, 0]
        # The other candidates only of the envs whose first is blocked (the rest are never looked at).
        rest = lambda rows: forest_predict(forest, features[rows, 1:].reshape(-1, features.shape[-1]), n_trees)[
            :, 0].reshape(rows.shape[0], K - 1)
        p_rest = jnp.zeros((E, 0)) if K == 1 else on_rows(p_first > epsilon, rest, jnp.zeros((E, K - 1)))
        idx, blocked, fallback = first_allowed(jnp.concatenate([p_first[:, None], p_rest], axis=1), epsilon)
    else:
        idx, blocked, fallback = jnp.zeros(E, jnp.int32), jnp.zeros((E, K), bool), jnp.zeros(E, bool)
    sampled = jnp.take_along_axis(candidates, idx[:, None, None], axis=1)[:, 0]
    executed = jnp.take_along_axis(clipped, idx[:, None, None], axis=1)[:, 0]
    planned = jnp.zeros(E, bool)
    if recovery is not None:
        dynamics, spec, greedy = recovery
        executed, planned = recover(dynamics, obs, candidates, executed, jax.random.fold_in(key, 1), spec, greedy,
                                    low=low, high=high)
        sampled = jnp.where(planned[:, None], executed, sampled)  # the planner's action is its own sample
    return sampled, executed, gaussian_log_prob(mean, log_std, sampled), candidates, blocked, fallback, planned


def gae(rewards, values, next_values, terminated, dones, gamma, lam):
    """Generalised advantage estimation over (T, E) arrays. `next_values[t]` is V of the true
    next state (the final observation when the episode ended at t), so a truncated episode is
    bootstrapped; `terminated` (failure or native end) cuts the bootstrap; `dones` (terminated or
    truncated) cuts the recursion. Returns (advantages, returns)."""
    deltas = rewards + gamma * next_values * (1.0 - terminated) - values

    def back(carry, x):
        delta, done = x
        carry = delta + gamma * lam * (1.0 - done) * carry
        return carry, carry

    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (deltas, dones), reverse=True)
    return adv, adv + values


def masked_mean(x, mask):
    return (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)


def ppo_policy_loss(logp, old_logp, adv, entropy, mask, clip_coef, ent_coef):
    """Clipped surrogate (negated, to minimise) minus the entropy bonus, over rows where mask=1.
    Returns (loss, (pg_loss, entropy, approx_kl, clip_fraction))."""
    log_ratio = logp - old_logp
    ratio = jnp.exp(log_ratio)
    pg = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_coef, 1 + clip_coef) * adv)
    pg_loss, ent = masked_mean(pg, mask), masked_mean(entropy, mask)
    approx_kl = masked_mean((ratio - 1) - log_ratio, mask)
    clip_fraction = masked_mean((jnp.abs(ratio - 1) > clip_coef).astype(jnp.float32), mask)
    return pg_loss - ent_coef * ent, (pg_loss, ent, approx_kl, clip_fraction)


def end_at_substitutes(rewards, terminated, dones, substituted, penalty):
    """beyond the paper (--substitute-gae terminal): GAE's inputs (T, E) with pi's episode ended at every
    substituted step, as a termination with reward PENALTY: the return 'penalty' gives the blocked proposal
    there, now carried back along the steps that led to it. The executed path goes on as a new episode."""
    return (np.where(substituted, np.float32(penalty), rewards), np.maximum(terminated, substituted),
            np.maximum(dones, substituted))


def penalty_std_weight_at(args: Args, epoch: int) -> np.float32:
    """beyond the paper: the share of the 'penalty' rows' gradient that reaches the log-std in `epoch` (1-based)."""
    fade = 1 - (epoch - 1) / args.epochs if args.penalty_std_schedule == "linear" else 1.0
    return np.float32(args.penalty_std_weight * fade)


def penalty_rows_log_prob(mean, log_std, actions, log_std_weight):
    """log pi(actions) and the entropy, as gaussian_log_prob and gaussian_entropy; beyond the paper (--penalty-std-weight):
    the gradient that reaches `log_std` scaled per row by `log_std_weight` (None: 1); values, mean's gradient as before."""
    if log_std_weight is not None:
        fixed = jax.lax.stop_gradient(log_std)
        log_std = fixed + log_std_weight[..., None] * (log_std - fixed)
    return gaussian_log_prob(mean, log_std, actions), gaussian_entropy(log_std)


def substitute_batch(batch, mode, proposal_logp=None):
    """beyond the paper: the PPO batch with its substituted steps (a later candidate than the first was
    executed, `batch["substituted"]` = 1) treated per `mode`. 'drop': masked out of the policy loss;
    'penalty': the blocked first candidate (`proposal`, log-prob `proposal_logp` under the actor that
    proposed it) in their place, with advantage PENALTY - V(s), a one-step terminal (Recovery RL); 'both':
    the executed steps, substituted ones on `exec_adv`, with those proposal rows appended (masked elsewhere).
    Advantages are normalised over the rows the loss keeps. Returns the policy phase's batch + `mask`."""
    sub, std_weight = batch["substituted"], batch["std_weight"]
    adv, mask = batch["adv"], (1.0 - sub) if mode == "drop" else jnp.ones_like(sub)
    if mode == "penalty":
        batch = dict(batch, actions=jnp.where(sub[:, None] > 0, batch["proposal"], batch["actions"]),
                     logp=jnp.where(sub > 0, proposal_logp, batch["logp"]))
        adv = jnp.where(sub > 0, batch["penalty"] - batch["values"], adv)
    keys = ("obs", "actions", "logp", "returns")
    if mode == "both":  # 2N rows (a static shape); a proposal row counts only where its step was substituted
        proposals = dict(batch, actions=batch["proposal"], logp=proposal_logp)
        adv = jnp.concatenate([jnp.where(sub > 0, batch["exec_adv"], adv), batch["penalty"] - batch["values"]])
        batch, mask = {k: jnp.concatenate([batch[k], proposals[k]]) for k in keys}, jnp.concatenate([mask, sub])
    mean = masked_mean(adv, mask)
    adv = (adv - mean) / (jnp.sqrt(masked_mean((adv - mean) ** 2, mask)) + 1e-8)
    proposal_rows = jnp.concatenate([0 * sub, sub]) if mode == "both" else sub * (mode == "penalty")
    log_std_weight = 1.0 - proposal_rows * (1.0 - std_weight)  # --penalty-std-weight W on those rows, else 1
    return {k: batch[k] for k in keys} | {"adv": adv, "mask": mask, "log_std_weight": log_std_weight}


def minibatch_scan(state, data, key, epochs, num_minibatches, step):
    """`epochs` shuffled passes over `data` (a pytree of (N, ...) arrays) in `num_minibatches`
    minibatches, applying `step(state, minibatch) -> (state, metrics)`; returns the mean metrics."""
    n = jax.tree.leaves(data)[0].shape[0]

    def one_epoch(carry, _):
        state, key = carry
        key, sub = jax.random.split(key)
        perm = jax.random.permutation(sub, n).reshape(num_minibatches, -1)
        state, metrics = jax.lax.scan(lambda s, idx: step(s, jax.tree.map(lambda x: x[idx], data)), state, perm)
        return (state, key), metrics

    (state, key), metrics = jax.lax.scan(one_epoch, (state, key), None, length=epochs)
    return state, key, jax.tree.map(jnp.mean, metrics)


def make_shield(args: Args, spec, obs_dim: int, action_dim: int, fresh: bool) -> AdaptiveShield:
    """The adaptive shield SS (Section 4.1), empty. beyond the paper (--shield-init): a fresh run's starts from an
    earlier run's memory and is fitted before the first step."""
    shield = AdaptiveShield(obs_dim, action_dim=action_dim, epsilon=args.epsilon, n_estimators=args.shield_trees,
                            memory_cap=args.shield_memory, seed=args.seed, max_depth=args.shield_max_depth,
                            feature_names=list(spec.obs_names), label_horizon=args.label_horizon)
    if args.shield_init is not None and fresh:
        shield.inherit(load_initial_shield(args.shield_init, spec, shield.binary_actions))
        shield.fit()
    if args.recovery == "model":  # beyond the paper: the recovery's dynamics model, kept (and pickled) with the shield
        shield.dynamics = DynamicsModel(obs_dim, action_dim, None, seed=args.seed)
    return shield


def main(args: Args, spec, checkpoint: dict | None = None) -> None:
    resolve_env(args.env_id)  # says in one line when a paper id maps to its gymnasium 1.x successor
    if args.evaluate is None:  # --evaluate RUN_DIR writes nothing
        columns = BASE_COLUMNS + SHIELD_COLUMNS + PPO_COLUMNS + AUX_COLUMNS
        run = Run(args, "pspo_continuous", f"{spec.gym_id}__{args.exp_name}__{args.seed}__{int(time.time())}", columns,
                  {"gym_id": spec.gym_id}, checkpoint)

    # -- Environment set-up ------------------------------------------------------------------
    E, K = args.num_envs, (args.n_max_samp if args.shield else 1)
    T, N = args.steps_per_epoch // E, args.steps_per_epoch  # --num-envs divides --steps-per-epoch (validate)
    envs = make_vector_env(spec.gym_id, E, args.penalty, verbose=False)
    obs_dim, action_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    low, high = (jnp.asarray(bound, jnp.float32) for bound in (envs.single_action_space.low, envs.single_action_space.high))
    eval_envs = make_vector_env(spec.gym_id, args.eval_episodes, args.penalty, verbose=False) if args.eval_every else None
    shield = make_shield(args, spec, obs_dim, action_dim, fresh=checkpoint is None and args.evaluate is None)

    # -- Networks --------------------------------------------------------------------------------
    actor = GaussianActor(action_dim, args.hidden, args.init_log_std)
    critic = MLP(1, args.hidden, head_scale=1.0)
    key, actor_key, critic_key = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    dummy = jnp.zeros((1, obs_dim))
    make_tx = lambda lr: optax.chain(optax.clip_by_global_norm(args.max_grad_norm), optax.adam(lr, eps=1e-5))

    def init_states(actor_key, critic_key):
        return (TrainState.create(apply_fn=actor.apply, params=actor.init(actor_key, dummy), tx=make_tx(args.actor_lr)),
                TrainState.create(apply_fn=critic.apply, params=critic.init(critic_key, dummy), tx=make_tx(args.critic_lr)))

    # Jitted: one compile, cached on disk, instead of ~60 op-by-op ones (~1 s of start-up); the same values.
    actor_state, critic_state = jax.jit(init_states)(actor_key, critic_key)
    value_fn = lambda params, obs: critic.apply(params, obs)[..., 0]

    def log_prob_entropy(params, obs, actions):
        mean, log_std = actor.apply(params, obs)
        return gaussian_log_prob(mean, log_std, actions), gaussian_entropy(log_std)

    # -- Jitted functions ----------------------------------------------------------------------
    # P(unsafe) <= 1 always, so with epsilon = 1 (the paper's LunarLanderContinuous value) nothing can
    # be blocked: skipping the query then changes no result.
    query_shield = args.shield and args.epsilon < 1.0

    def select_action(actor_params, critic_params, forest, dynamics, obs, key, epsilon):
        """One env step of Algo 1 L6-15 for all envs: draw K candidates from pi, evaluate the
        compiled shield on all E * K [obs, clipped candidate] rows, execute the first allowed one
        (fallback: the first)."""
        mean, log_std = actor.apply(actor_params, obs)
        key, sub = jax.random.split(key)
        sampled, executed, logp, candidates, blocked, fallback, _ = shielded_sample(
            mean, log_std, sub, obs, forest, epsilon, low, high, K, args.shield_trees, query_shield,
            recovery=(dynamics, spec, lambda s: jnp.clip(actor.apply(actor_params, s)[0], low, high))
            if args.recovery == "model" else None)
        return sampled, executed, logp, value_fn(critic_params, obs), candidates, blocked, fallback, key

    def policy_phase(actor_state, critic_state, batch, key):
        """Algo 1 L29-33: PPO on EB. The actor minimises L^clip - beta_s S[pi]; the critic the value loss."""
        def step(states, mb):
            a_s, c_s = states

            def actor_loss(params):
                logp, ent = penalty_rows_log_prob(*actor.apply(params, mb["obs"]), mb["actions"], mb.get("log_std_weight"))
                mask = mb["mask"] if "mask" in mb else jnp.ones_like(logp)
                return ppo_policy_loss(logp, mb["logp"], mb["adv"], ent, mask, args.clip_coef, args.ent_coef)

            def critic_loss(params):
                return 0.5 * ((value_fn(params, mb["obs"]) - mb["returns"]) ** 2).mean()

            (_, (pg, ent, kl, cf)), g = jax.value_and_grad(actor_loss, has_aux=True)(a_s.params)
            v_loss, gv = jax.value_and_grad(critic_loss)(c_s.params)
            return (a_s.apply_gradients(grads=g), c_s.apply_gradients(grads=gv)), (pg, v_loss, ent, kl, cf)

        if args.substitute_update == "paper":
            batch = dict(batch, adv=(batch["adv"] - batch["adv"].mean()) / (batch["adv"].std() + 1e-8))
        else:  # beyond the paper: substituted steps dropped, or replaced by their blocked proposal
            proposal_logp = None
            if args.substitute_update in ("penalty", "both"):
                proposal_logp, _ = log_prob_entropy(actor_state.params, batch["obs"], batch["proposal"])
            batch = substitute_batch(batch, args.substitute_update, proposal_logp)
        (actor_state, critic_state), key, m = minibatch_scan(
            (actor_state, critic_state), batch, key, args.update_epochs, args.num_minibatches, step)
        return actor_state, critic_state, key, m

    def aux_phase(snapshot, critic_params, eb, ub, penalty, key):
        """Algo 1 L34-38 (docs/decisions.md 1.9): pi_aux starts as a copy of the actor and is trained with the
        PPO loss on EB + UB. A UB sample is a one-step terminal transition with return PENALTY:
        advantage PENALTY - V(s). Old log-probs come from the actor snapshot, of the actions as
        sampled (unclipped); advantages are normalised jointly over the valid EB + UB rows. `ub`
        is padded; `mask` marks real rows."""
        obs = jnp.concatenate([eb["obs"], ub["obs"]])
        actions = jnp.concatenate([eb["actions"], ub["actions"]])
        mask = jnp.concatenate([jnp.ones(eb["obs"].shape[0]), ub["mask"]])
        adv = jnp.concatenate([eb["adv"], penalty - value_fn(critic_params, ub["obs"])])
        mean = masked_mean(adv, mask)
        adv = (adv - mean) / (jnp.sqrt(masked_mean((adv - mean) ** 2, mask)) + 1e-8)
        old_logp, _ = log_prob_entropy(snapshot, obs, actions)
        aux_state = TrainState.create(apply_fn=actor.apply, params=snapshot, tx=make_tx(args.aux_lr))

        def step(a_s, mb):
            def loss(params):
                logp, ent = log_prob_entropy(params, mb["obs"], mb["actions"])
                return ppo_policy_loss(logp, mb["old_logp"], mb["adv"], ent, mb["mask"], args.clip_coef, args.ent_coef)[0]

            l, g = jax.value_and_grad(loss)(a_s.params)
            return a_s.apply_gradients(grads=g), l

        data = {"obs": obs, "actions": actions, "adv": adv, "old_logp": old_logp, "mask": mask}
        aux_state, key, aux_loss = minibatch_scan(aux_state, data, key, args.aux_epochs, num_aux_minibatches(ub), step)
        # How far pi_aux moved from the actor on the states where the shield intervened: KL(pi_aux || pi).
        ub_kl = masked_mean(gaussian_kl(*actor.apply(aux_state.params, ub["obs"]), *actor.apply(snapshot, ub["obs"])),
                            ub["mask"])
        return aux_state.params, key, aux_loss, ub_kl

    def num_aux_minibatches(ub):
        return args.num_minibatches + ub["obs"].shape[0] // (N // args.num_minibatches)

    def aux_update(snapshot, aux_params, obs, in_ub, ub_count, key):
        """Algo 1 L39-42 (docs/decisions.md 1.10): minimise KL(target || pi) over the EB states, where target is
        pi_aux on states that appear in UB and the pre-phase actor snapshot elsewhere, both frozen.
        The log-std is shared by all states, so the UB states pull it towards pi_aux's in proportion.
        beyond the paper (distill_ub_weight = multiplicity): a UB state weighs its number of UB rows."""
        aux_mean, aux_log_std = actor.apply(aux_params, obs)
        snap_mean, snap_log_std = actor.apply(snapshot, obs)
        target = {"mean": jnp.where(in_ub[:, None] > 0, aux_mean, snap_mean),
                  "log_std": jnp.where(in_ub[:, None] > 0, aux_log_std, snap_log_std)}
        state = TrainState.create(apply_fn=actor.apply, params=snapshot, tx=make_tx(args.distill_lr))

        def kl_to_target(params, obs, target):
            return gaussian_kl(target["mean"], target["log_std"], *actor.apply(params, obs))

        def step(s, mb):
            if args.distill_ub_weight == "once":
                loss = lambda p: kl_to_target(p, mb["obs"], mb["target"]).mean()
            else:
                loss = lambda p: (mb["weight"] * kl_to_target(p, mb["obs"], mb["target"])).sum() / mb["weight"].sum()
            l, g = jax.value_and_grad(loss)(s.params)
            return s.apply_gradients(grads=g), l

        data = {"obs": obs, "target": target}
        if args.distill_ub_weight == "multiplicity":
            data["weight"] = jnp.maximum(ub_count, 1.0)
        state, key, loss = minibatch_scan(state, data, key, args.distill_epochs, args.num_minibatches, step)
        kl = kl_to_target(state.params, obs, target)
        return state.params, key, loss, masked_mean(kl, in_ub), masked_mean(kl, 1.0 - in_ub)

    def greedy_action(actor_params, obs):
        """Evaluation: the mean action, clipped to the action space."""
        return jnp.clip(actor.apply(actor_params, obs)[0], low, high)

    def policy_action(actor_params, shield_arrays, obs, key, epsilon, deterministic, shielded):
        """load(...).predict, --evaluate: L6-15 over K draws from pi, the mean action first if `deterministic`;
        shielded, beyond the paper, the recovery too where `shield_arrays` = (forest, dynamics model) has a model."""
        (forest, dynamics), (mean, log_std) = shield_arrays, actor.apply(actor_params, obs)
        key, sub = jax.random.split(key)
        _, executed, _, _, blocked, fallback, planned = shielded_sample(
            mean, log_std, sub, obs, forest, epsilon, low, high, args.n_max_samp, args.shield_trees, shielded,
            greedy_first=deterministic, recovery=(dynamics, spec, partial(greedy_action, actor_params))
            if shielded and dynamics else None)
        return executed, blocked[:, 0], fallback, planned, key

    select_action, policy_phase, aux_phase, aux_update, greedy_action = (
        TimedJit(f) for f in (select_action, policy_phase, aux_phase, aux_update, greedy_action))
    policy_action = TimedJit(policy_action, static_argnums=(5, 6))
    value_jit = TimedJit(value_fn)
    gae_jit = TimedJit(partial(gae, gamma=args.gamma, lam=args.gae_lambda))
    jitted = (select_action, policy_phase, aux_phase, aux_update, greedy_action, value_jit, gae_jit)
    compile_seconds = lambda: sum(f.compile_seconds for f in jitted)

    def evaluate(actor_params, seed):
        """The actor alone, its mean action, no shield: `eval_episodes` episodes, one per eval env."""
        result = evaluate_episodes(eval_envs, lambda obs: greedy_action(actor_params, obs), seed)
        return float(result["returns"].mean()), float(result["failed"].mean())

    if args.evaluate is not None:  # --evaluate RUN_DIR, load(RUN_DIR): the saved actor and shield; nothing is trained
        return load_agent(args, spec, actor_state.params, greedy_action, policy_action)

    # -- Buffers, reused every epoch (static shapes) -------------------------------------------
    eb_obs = np.zeros((T, E, obs_dim), np.float32)
    eb_actions = np.zeros((T, E, action_dim), np.float32)  # as sampled (unclipped), for the log-prob
    eb_executed = np.zeros((T, E, action_dim), np.float32)  # clipped, as the env saw it: for the shield memory
    eb_logp = np.zeros((T, E), np.float32)
    eb_values = np.zeros((T, E), np.float32)
    eb_rewards = np.zeros((T, E), np.float32)
    eb_terminated = np.zeros((T, E), np.float32)
    eb_dones = np.zeros((T, E), np.float32)
    eb_next_values = np.zeros((T, E), np.float32)
    eb_failed = np.zeros((T, E), bool)
    cand_buf = np.zeros((T, E, K, action_dim), np.float32)  # candidates as sampled (unclipped)
    blocked_buf = np.zeros((T, E, K), bool)
    fallback_buf = np.zeros((T, E), bool)
    epsilon = np.float32(args.epsilon)

    # -- Resume: the checkpoint holds everything but the envs, which start fresh episodes ------
    first_epoch, reset_seed = 1, args.seed
    counters = {"global_step": 0, "cumulative_episodes": 0, "cumulative_failures": 0, "episodes_since_fit": 0}
    if checkpoint is not None:
        saved = checkpoint["state"]
        actor_state, critic_state = actor_state.replace(**saved["actor"]), critic_state.replace(**saved["critic"])
        key, shield, counters = jnp.asarray(saved["key"]), saved["shield"], checkpoint["counters"]
        first_epoch = checkpoint["epoch"] + 1
        reset_seed = args.seed + 7919 * first_epoch  # fresh episodes, distinct from the first run's
        shield.end_episodes()  # --label-horizon > 1: the held-back steps belong to the cut episodes
        print(f"[resume] {run.dir}: continuing at epoch {first_epoch} of {args.epochs}; "
              "the episodes in progress at the checkpoint start again", file=sys.stderr)
    global_step, cum_episodes, cum_failures, episodes_since_fit = (
        counters["global_step"], counters["cumulative_episodes"], counters["cumulative_failures"],
        counters["episodes_since_fit"])
    obs, _ = envs.reset(seed=reset_seed)
    ep_return, ep_length = np.zeros(E), np.zeros(E, np.int64)
    since_substitution = np.full(E, np.iinfo(np.int64).max // 2)  # diagnostics; episodes restart on resume
    bar = progress(args.epochs, args.quiet, f"PSPO {spec.gym_id}")
    bar.update(first_epoch - 1)

    def record_steps(start, stop):
        """L20 / L24: every executed (s, a) of EB steps [start, stop) with its label, into the shield
        memory. Recorded in batches (before each fit and at the end of the epoch), which leaves the
        memory exactly as step-by-step recording would, at a fraction of the per-step cost. With
        --label-horizon H > 1 the shield holds back the last H - 1 steps until their labels are final."""
        if args.shield and stop > start:
            shield.record_steps(eb_obs[start:stop], eb_executed[start:stop], eb_failed[start:stop], eb_dones[start:stop])

    for epoch in range(first_epoch, args.epochs + 1):  # L1; EB and UB (L2-3) are the buffers above, overwritten
        epoch_start, compile_before = time.perf_counter(), compile_seconds()
        good_counters = {"global_step": global_step, "cumulative_episodes": cum_episodes,
                         "cumulative_failures": cum_failures, "episodes_since_fit": episodes_since_fit}
        # The shield changes during the epoch (record, fit): keep it as it was at the start (~5 ms).
        good_state = {"actor": to_host(actor_state), "critic": to_host(critic_state), "key": np.asarray(key),
                      "shield": pickle.dumps(shield)}

        def guard(phase, values=(), trees=()):
            """Stop on a non-finite loss or parameter, checkpointing the state the epoch started from."""
            try:
                check_finite(phase, epoch, values, trees)
            except NonFiniteError:
                run.save_checkpoint(epoch - 1, good_counters, **{**good_state, "shield": pickle.loads(good_state["shield"])})
                raise
        ep_returns, ep_lengths, n_failures, fit_seconds, recall_hits, recall_rows = [], [], 0, 0.0, 0, 0

        # -- Data collection phase (L4-28) ----------------------------------------------------
        recorded = 0  # EB steps [0, recorded) are in the shield memory
        for t in range(T):
            sampled, executed, logp, value, cands, blocked, fallback, key = select_action(
                actor_state.params, critic_state.params, shield.arrays, shield.dynamics_arrays, obs, key, epsilon)
            executed = np.asarray(executed)
            next_obs, reward, terminated, truncated, info = envs.step(executed)  # L16: the clipped action
            unsafe, has_final = step_outcome(info, E)
            done = terminated | truncated
            eb_obs[t], eb_actions[t], eb_logp[t], eb_values[t] = obs, sampled, logp, value
            eb_executed[t] = executed
            eb_rewards[t], eb_terminated[t], eb_dones[t], eb_failed[t] = reward, terminated, done, unsafe
            cand_buf[t], blocked_buf[t], fallback_buf[t] = cands, blocked, fallback
            if truncated.any():  # time limit: bootstrap from V(final_obs), never a failure (docs/decisions.md 1.6)
                final = np.stack([info["final_obs"][i] if has_final[i] else next_obs[i] for i in range(E)])
                eb_next_values[t] = np.where(truncated, np.asarray(value_jit(critic_state.params, final)), 0.0)
            else:
                eb_next_values[t] = 0.0
            ep_return += reward
            ep_length += 1
            if done.any():
                ep_returns.extend(ep_return[done])
                ep_lengths.extend(ep_length[done])
                ep_return[done], ep_length[done] = 0.0, 0
            n_failures += int(unsafe.sum())
            episodes_since_fit += int(done.sum())
            obs = next_obs
            if args.shield and episodes_since_fit >= args.n_ss_update:  # L26-27
                record_steps(recorded, t + 1)
                recorded = t + 1
                # Refit only if a failure arrived since the last fit; otherwise the forest would relearn
                # the same unsafe set from a resampled safe reservoir. With epsilon = 1 the forest is never
                # consulted, so it is fitted once, at the end (both documented deviations, for speed).
                if shield.has_new_unsafe and query_shield:
                    fit_seconds += shield.fit(background=args.shield_fit == "background")["seconds"]
                    recall_hits, recall_rows = recall_hits + shield.recall_hits, recall_rows + shield.recall_rows
                episodes_since_fit = 0
        record_steps(recorded, T)
        fit_seconds += shield.update_dynamics(eb_obs, eb_executed, eb_dones)  # --recovery model: refit on this epoch
        global_step += N
        collect_end = time.perf_counter()

        # V of the true next state: the next row's value, or V(final_obs) where an episode ended.
        last_values = np.asarray(value_jit(critic_state.params, obs))
        next_values = np.concatenate([eb_values[1:], last_values[None]])
        next_values = np.where(eb_dones > 0, eb_next_values, next_values)
        substituted = (eb_actions != cand_buf[:, :, 0]).any(axis=2)  # executed another than the first candidate
        gae_of = lambda rewards, term, done: gae_jit(*map(jnp.asarray, (rewards, eb_values, next_values, term, done)))
        executed, terminal = (eb_rewards, eb_terminated, eb_dones), args.substitute_gae == "terminal"
        # beyond the paper ('terminal'): pi's own episode ended in the proposal's failure at each substituted step
        adv, returns = gae_of(*(end_at_substitutes(*executed, substituted, args.penalty) if terminal else executed))
        exec_adv = gae_of(*executed)[0] if terminal and args.substitute_update == "both" else adv  # 'both': the executed path's

        # -- Actor-critic training phase (L29-33) ---------------------------------------------
        flat = lambda x: jnp.asarray(x.reshape(N, *x.shape[2:]))
        batch = {"obs": flat(eb_obs), "actions": flat(eb_actions), "logp": flat(eb_logp), "adv": adv.reshape(N),
                 "returns": returns.reshape(N)}
        if args.substitute_update != "paper":
            batch |= {"substituted": flat(substituted.astype(np.float32)), "proposal": flat(cand_buf[:, :, 0]),
                      "values": flat(eb_values), "exec_adv": flat(exec_adv), "penalty": np.float32(args.penalty),
                      "std_weight": penalty_std_weight_at(args, epoch)}  # beyond the paper: --penalty-std-schedule
        actor_state, critic_state, key, (pg_loss, v_loss, entropy, approx_kl, clip_frac) = policy_phase(
            actor_state, critic_state, batch, key)
        guard("policy phase (PPO loss or parameters)", (pg_loss, v_loss), (actor_state.params, critic_state.params))

        # -- Unsafe buffer UB: blocked candidates (L12) and failures (L18), penalty as return --
        # Actions as sampled (unclipped): the aux phase's PPO loss takes their log-prob.
        ti, ei, ki = np.nonzero(blocked_buf)
        tf, ef = np.nonzero(eb_failed)
        ub_obs = np.concatenate([eb_obs[ti, ei], eb_obs[tf, ef]])
        ub_actions = np.concatenate([cand_buf[ti, ei, ki], eb_actions[tf, ef]])
        n_ub = len(ub_obs)
        aux_row = {}
        if args.aux and n_ub > 0:
            # -- Auxiliary policy training (L34-38) and AuxUpdate (L39-42) --------------------
            mb = N // args.num_minibatches
            capacity = mb * 2 ** int(np.ceil(np.log2(max(n_ub / mb, 1.0))))  # padded; few distinct shapes
            pad = capacity - n_ub
            ub = {"obs": jnp.asarray(np.concatenate([ub_obs, np.zeros((pad, obs_dim), np.float32)])),
                  "actions": jnp.asarray(np.concatenate([ub_actions, np.zeros((pad, action_dim), np.float32)])),
                  "mask": jnp.asarray(np.concatenate([np.ones(n_ub), np.zeros(pad)]).astype(np.float32))}
            snapshot = actor_state.params
            aux_params, key, aux_loss, aux_kl = aux_phase(snapshot, critic_state.params, batch, ub,
                                                          np.float32(args.penalty), key)
            guard("aux phase (loss or aux parameters)", (aux_loss,), (aux_params,))
            in_ub = (blocked_buf.any(axis=2) | eb_failed).reshape(N).astype(np.float32)
            ub_count = (blocked_buf.sum(axis=2) + eb_failed).reshape(N).astype(np.float32)
            new_params, key, distill_loss, kl_ub, kl_eb = aux_update(snapshot, aux_params, batch["obs"],
                                                                     jnp.asarray(in_ub), jnp.asarray(ub_count), key)
            guard("AuxUpdate (distillation loss or actor parameters)", (distill_loss,), (new_params,))
            actor_state = actor_state.replace(params=new_params)
            aux_row = {"aux_loss": float(aux_loss), "aux_kl": float(aux_kl), "distill_loss": float(distill_loss),
                       "distill_kl_ub": float(kl_ub), "distill_kl_eb": float(kl_eb)}
        fit_seconds += shield.finish_fit()  # --shield-fit background: the epoch's last fit takes effect here
        jax.block_until_ready(actor_state.params)
        end = time.perf_counter()
        epoch_compile = compile_seconds() - compile_before

        cum_episodes += len(ep_returns)
        cum_failures += n_failures
        substitute_failures, since_substitution = failures_after(substituted, eb_failed, eb_dones > 0,
                                                                 SUBSTITUTE_WINDOW, since_substitution)
        row = {
            "epoch": epoch, "global_step": global_step, "episodes": len(ep_returns), "failures": n_failures,
            "cumulative_episodes": cum_episodes, "cumulative_failures": cum_failures,
            "episodic_return": float(np.mean(ep_returns)) if ep_returns else None,
            "episodic_length": float(np.mean(ep_lengths)) if ep_lengths else None,
            "sps": N / max(end - epoch_start - epoch_compile, 1e-9), "wall_time": run.elapsed(),
            "collect_seconds": collect_end - epoch_start, "update_seconds": end - collect_end, "compile_seconds": epoch_compile,
            "blocked_candidates": int(blocked_buf.sum()), "fallbacks": int(fallback_buf.sum()), "unsafe_buffer_size": n_ub,
            "shield_memory": shield.n_safe + shield.n_unsafe, "shield_unsafe_samples": shield.n_unsafe,
            "shield_fits": shield.n_fits, "shield_fit_seconds": fit_seconds,
            "substituted_steps": int(substituted.sum()), "fallback_failures": int((eb_failed & fallback_buf).sum()),
            "substitute_failures": substitute_failures, "shield_recall": recall_hits / recall_rows if recall_rows else None,
            "policy_loss": float(pg_loss), "value_loss": float(v_loss), "entropy": float(entropy),
            "approx_kl": float(approx_kl), "clip_fraction": float(clip_frac), **aux_row,
        }
        if args.eval_every and (epoch % args.eval_every == 0 or epoch == args.epochs):
            row["eval_return"], row["eval_failure_rate"] = evaluate(actor_state.params, args.seed + 10_000 + epoch)
        run.log(row)
        bar.set_postfix(ret=f"{np.mean(ep_returns) if ep_returns else float('nan'):.1f}", failures=cum_failures,
                        sps=f"{row['sps']:.0f}")
        bar.update(1)
        run.end_epoch(epoch, {"global_step": global_step, "cumulative_episodes": cum_episodes,
                              "cumulative_failures": cum_failures, "episodes_since_fit": episodes_since_fit},
                      actor=to_host(actor_state), critic=to_host(critic_state), key=np.asarray(key), shield=shield)
    bar.close()

    # -- Save the final actor (mean network and log-std), critic and shield, and the shield's rules
    with open(run.path("actor.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(actor_state.params))
    with open(run.path("critic.msgpack"), "wb") as f:
        f.write(serialization.to_bytes(critic_state.params))
    if args.shield and shield.has_new_unsafe and (not query_shield or shield.n_fits == 0):  # epsilon 1, or no refit
        shield.fit()  # yet: fitted once, so that the saved shield holds the run's failures
    shield.save(run.path("shield.pkl"))
    with open(run.path("shield_rules.txt"), "w") as f:
        f.write(shield.rules())
    run.close()
    envs.close()
    if eval_envs is not None:
        eval_envs.close()
    print(f"{run.dir}: {cum_failures} failed / {cum_episodes} episodes in {run.elapsed():.1f} s",
          file=sys.stderr)


def load(run_dir):
    """A finished run of this script as an agent for your own code: `load(run_dir).predict(obs,
    deterministic=True, shielded=False) -> (action, info)` (shield.runs.Agent; README, "Evaluate and plot
    what you trained"). Raises ArgumentError, in one line, for what --evaluate refuses."""
    return load_run(run_dir, Args, "pspo_continuous", validate, main)


if __name__ == "__main__":
    cli_main(Args, "pspo_continuous", validate, main)
