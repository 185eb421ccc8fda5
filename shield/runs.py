"""Run bookkeeping shared by every training script: argument errors, the run directory,
`config.json`, `metrics.csv` (docs/decisions.md 6), wandb and the progress bar. Knows nothing of the algorithms."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import importlib.metadata
import io
import json
import math
import os
import pickle
import platform
import signal
import sys
import tempfile
import time

import tyro

# The metric vocabulary: every script writes these columns, with these names, to metrics.csv and
# wandb, so a report can overlay PSPO and the baselines by name. Scripts append their own.
BASE_COLUMNS = [
    "epoch", "global_step", "episodes", "failures", "cumulative_episodes", "cumulative_failures",
    "episodic_return", "episodic_length", "sps", "wall_time", "collect_seconds", "update_seconds",
    "compile_seconds", "eval_return", "eval_failure_rate",
]
# Columns that depend on the machine's speed; the determinism tests compare everything else.
TIMING_COLUMNS = {"sps", "wall_time", "collect_seconds", "update_seconds", "compile_seconds", "shield_fit_seconds"}

PACKAGES = ["jax", "jaxlib", "flax", "optax", "gymnasium", "numpy", "scikit-learn", "tyro", "wandb", "mujoco", "box2d"]


class ArgumentError(ValueError):
    """Bad input, said in one line: the scripts print it and exit 2; `load()` raises it."""


def described(metavar: str):
    """For an Args field whose None default its docstring explains ("default: Table 1"), where tyro would add
    "(default: None)" after it in --help and read `{None}|INT`: `epochs: Annotated[Optional[int], described("INT")]`."""
    return tyro.conf.arg(help_behavior_hint="", metavar=metavar)


def fail(message: str, code: int = 2):
    """Bad input: one clear line on stderr and a non-zero exit, no traceback."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(code)


def require(condition: bool, message: str) -> None:
    if not condition:
        raise ArgumentError(message)


def package_versions() -> dict:
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return versions


# The instruction-set extensions XLA's CPU compiler targets when it builds for the host: with another set it
# emits other kernels (AVX-512 against AVX2 vectors), and the floats of a run can differ from the first epoch.
VECTOR_EXTENSIONS = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512dq", "avx512bw", "avx512vl",
                     "avx512_vnni", "avx512_bf16", "avx512_fp16", "amx_tile", "asimd", "sve", "sve2")


def cpu_identity() -> dict:
    """What decides whether two machines give bit-identical runs, besides the core count (usable_cpus):
    `cpu` the model name, `cpu_id` its family / model / stepping (two "AMD EPYC" differ there), and
    `cpu_vector` the vector extensions XLA compiles for (/proc/cpuinfo on Linux; docs/usage.md, "Reproducibility")."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f.read().split("\n\n")[0].splitlines():  # the first CPU
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    cpu_id = " ".join(f"{name} {fields[key]}" for name, key in (("family", "cpu family"), ("model", "model"),
                                                                 ("stepping", "stepping"), ("part", "CPU part"))
                      if key in fields)
    flags = set((fields.get("flags") or fields.get("Features") or "").split())
    return {"cpu": fields.get("model name") or platform.processor() or platform.machine(), "cpu_id": cpu_id,
            "cpu_vector": " ".join(x for x in VECTOR_EXTENSIONS if x in flags)}


def usable_cpus() -> int:
    """The cores this process may run on: XLA splits its work by them, so they enter the results too."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _creatable_dir(path: str) -> bool:
    """Whether `path` is a writable directory or could be created as one. Its nearest existing
    ancestor must take a new directory: tried for real, because permission bits do not stop root
    (on /proc, say)."""
    probe = os.path.abspath(path)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    if not (os.path.isdir(probe) and os.access(probe, os.W_OK)):
        return False
    try:
        made = tempfile.mkdtemp(prefix=".pspo_write_probe_", dir=probe)
    except OSError:
        return False
    with contextlib.suppress(OSError):  # writable all the same (e.g. an append-only directory)
        os.rmdir(made)
    return True


def check_output_dir(output_dir: str, flag: str = "--output-dir") -> None:
    """Fail before anything is written if the output directory cannot be created or written."""
    require(_creatable_dir(output_dir), f"{flag} {output_dir!r} is not writable")


def check_output_file(path: str, flag: str = "--out") -> None:
    """Fail before any work if the file could not be written when the work is done."""
    require(not os.path.isdir(path) and _creatable_dir(os.path.dirname(os.path.abspath(path))),
            f"{flag} {path!r} cannot be written")


def _unique_dir(path: str) -> str:
    """Create `path`, or `path_2`, `path_3`, ... when runs started in the same second collide."""
    candidate, n = path, 1
    while True:
        try:
            os.makedirs(candidate, exist_ok=False)
            return candidate
        except FileExistsError:
            n += 1
            candidate = f"{path}_{n}"


def _atomic_write(path: str, data: bytes) -> None:
    """Write to a temporary file, then rename: a crash or a full disk never leaves half a file."""
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# -- Checkpoints ------------------------------------------------------------------------------
CHECKPOINT_VERSION = 1
CHECKPOINT_NAME = "checkpoint.pkl"


def save_checkpoint(run_dir: str, payload: dict) -> None:
    """Atomically write everything needed to continue a run (`--resume RUN_DIR`)."""
    _atomic_write(os.path.join(run_dir, CHECKPOINT_NAME),
                  pickle.dumps({"version": CHECKPOINT_VERSION, **payload}, protocol=pickle.HIGHEST_PROTOCOL))


def load_checkpoint(run_dir: str, script: str) -> dict:
    """The checkpoint of `run_dir`, refused with one clear message (ArgumentError) when it is
    missing, unreadable, from another script or from an incompatible version."""
    path = os.path.join(run_dir, CHECKPOINT_NAME)
    require(os.path.isdir(run_dir), f"--resume {run_dir!r} is not a directory")
    require(os.path.isfile(path), f"--resume {run_dir!r} has no {CHECKPOINT_NAME} (not a run directory, "
                                  "or interrupted before its first checkpoint)")
    require(os.path.isfile(os.path.join(run_dir, "metrics.csv")) and os.path.isfile(os.path.join(run_dir, "config.json")),
            f"--resume {run_dir!r} lacks metrics.csv or config.json")
    try:
        with open(path, "rb") as f:
            payload = pickle.load(f)
    except Exception as e:  # any unpickling failure means the same thing to the user
        raise ArgumentError(f"cannot read the checkpoint in {run_dir!r}: {type(e).__name__}: {e}")
    require(isinstance(payload, dict) and "script" in payload, f"{path!r} is not a PSPO-JAX checkpoint")
    require(payload["script"] == script, f"{path!r} was written by {payload['script']}, not {script}")
    require(payload.get("version") == CHECKPOINT_VERSION,
            f"{path!r} has checkpoint version {payload.get('version')}, this code reads version {CHECKPOINT_VERSION}")
    require(os.access(run_dir, os.W_OK), f"--resume {run_dir!r} is not writable")
    return payload


class StopRequested(Exception):
    pass


class NonFiniteError(Exception):
    pass


def check_finite(phase: str, epoch: int, values=(), trees=()) -> None:
    """Raise NonFiniteError naming the phase and epoch if a loss or a parameter is not finite."""
    import jax
    import numpy as np

    ok = all(np.isfinite(float(v)) for v in values) and all(
        bool(np.isfinite(np.asarray(x)).all()) for t in trees for x in jax.tree.leaves(t))
    if not ok:
        raise NonFiniteError(f"non-finite {phase} at epoch {epoch}")


def to_host(train_state) -> dict:
    """The checkpointable part of a flax TrainState (its apply_fn and tx are rebuilt by the script)."""
    import jax

    return jax.device_get({"params": train_state.params, "opt_state": train_state.opt_state, "step": train_state.step})


# -- A finished run as an agent: load(run_dir).predict(obs), and --evaluate RUN_DIR ---------------
EVALUATE_FLAGS = ("evaluate", "eval_episodes", "eval_shield", "eval_recovery", "capture_video", "quiet")
EVAL_SEED_OFFSET, SHIELD_KEY_OFFSET = 20_000, 30_000  # --evaluate's episodes, and its candidate draws


def load_finished_run(run_dir: str, script: str, flag: str = "--evaluate") -> dict:
    """The config.json of a run that `script` finished (its actor.msgpack is written at the end),
    refused with one clear message (ArgumentError) otherwise."""
    require(os.path.isdir(run_dir), f"{flag} {run_dir!r} is not a directory")
    path = os.path.join(run_dir, "config.json")
    require(os.path.isfile(path), f"{flag} {run_dir!r} has no config.json: not a run directory")
    try:
        with open(path) as f:
            config = json.load(f)
        written_by = config.get("script") or os.path.splitext(os.path.basename(config["command"][0]))[0]
    except Exception as e:
        raise ArgumentError(f"cannot read {path!r}: {type(e).__name__}: {e}")
    require(os.path.basename(written_by) == os.path.basename(script),
            f"{flag} {run_dir!r} is a run of {written_by}.py, not of {script}.py")
    if not os.path.isfile(os.path.join(run_dir, "actor.msgpack")):
        require(not os.path.isfile(os.path.join(run_dir, CHECKPOINT_NAME)),
                f"{flag} {run_dir!r} is not finished (no actor.msgpack yet; --resume it to finish it)")
        raise ArgumentError(f"{flag} {run_dir!r} keeps no saved actor (no actor.msgpack, no checkpoint: the "
                            "committed results/ runs hold only metrics.csv and config.json)")
    return config


class Agent:
    """A finished run's actor (and its saved shield), for a user's own code: `load(run_dir)` of the
    script that trained it returns one (README, "Evaluate and plot what you trained").

    `predict(obs, deterministic=True, shielded=False, recovery=True) -> (action, info)` takes one observation
    or a batch: the greedy action (or one drawn from pi), or, `shielded`, the first candidate that the
    run's shield allows (the greedy action first, then K - 1 draws from pi, as --eval-shield), and where the
    run trained with --recovery model (PSPO+), its recovery on top, as in training (`recovery=False`: the
    forest alone); `info` says then whether the first candidate was `blocked`, whether every one was
    (`fallback`), and whether the recovery's planned action replaced the shield's (`recovered`).
    Draws come from the agent's own key, PRNGKey(seed + 30000) at load, split once per call that
    draws, so a loop of the same calls on the same seeds takes the same actions every time."""

    def __init__(self, run_dir: str, args, spec, params, greedy_action, policy_action):
        import jax

        self.run_dir, self.config, self.spec, self.params = run_dir, dataclasses.asdict(args), spec, params
        self.eval_seed = args.seed + EVAL_SEED_OFFSET
        """the reset seed of --evaluate's first episode (episode i: eval_seed + i)"""
        self._greedy, self._act = greedy_action, policy_action
        self._key = jax.random.PRNGKey(args.seed + SHIELD_KEY_OFFSET)
        self.has_shield = hasattr(args, "shield")  # a PSPO script's run (a baseline has none)
        self.shield = None  # AdaptiveShield: read from shield.pkl at the first shielded action

    def make_env(self, **kwargs):
        """The run's env as it trained: its gymnasium id, its constraint and its penalty (shield.make_env)."""
        from shield.envs import make_env

        return make_env(self.spec.gym_id, self.config["penalty"], verbose=False, **kwargs)

    def check_shield(self, flag: str = "predict(shielded=True)") -> None:
        """Read the run's shield once; refuse, in one line (ArgumentError), a shielded action it cannot give."""
        from shield.adaptive import AdaptiveShield

        require(self.has_shield, f"{flag}: {self.run_dir!r} is a run of a baseline, which has no shield")
        if self.shield is None:
            path = os.path.join(self.run_dir, "shield.pkl")
            require(os.path.isfile(path), f"{flag}: {self.run_dir!r} has no shield.pkl")
            try:
                self.shield = AdaptiveShield.load(path)
            except Exception as e:  # any unpickling failure means the same thing to the user
                raise ArgumentError(f"{flag}: cannot read {path!r}: {type(e).__name__}: {e}")
        if self.shield.n_fits == 0:
            why = ("it was trained with --no-shield" if not self.config.get("shield", True) else
                   "no failure was seen in training" if self.shield.n_unsafe == 0 else
                   f"its {self.shield.n_unsafe} unsafe samples came before the first refit (fewer than --n-ss-update "
                   f"{self.config['n_ss_update']} episodes ended after them), and this code's runs fit it at the end")
            raise ArgumentError(f"{flag}: the shield of {self.run_dir!r} was never fitted: {why}")

    def predict(self, obs, deterministic: bool = True, shielded: bool = False, recovery: bool = True):
        import numpy as np

        obs = np.asarray(obs, np.float32)
        single = obs.ndim == 1
        batch = obs[None] if single else obs
        info = {}
        if deterministic and not shielded:  # draws nothing: the key is left as it is
            actions = np.asarray(self._greedy(self.params, batch))
        else:
            if shielded:
                self.check_shield()
            forest, epsilon = (self.shield.arrays, self.config["epsilon"]) if shielded else (None, 1.0)
            dynamics = self.shield.dynamics_arrays if shielded and recovery else {}  # {}: none (the paper's runs)
            actions, blocked, fallback, recovered, self._key = self._act(
                self.params, (forest, dynamics), batch, self._key, np.float32(epsilon), deterministic, shielded)
            actions = np.asarray(actions)
            if shielded:
                info = {"blocked": np.asarray(blocked), "fallback": np.asarray(fallback),
                        "recovered": np.asarray(recovered)}
        if single:
            actions, info = actions[0], {k: bool(v[0]) for k, v in info.items()}
        return actions, info


def load_agent(args, spec, actor_template, greedy_action, policy_action) -> Agent:
    """The agent of the finished run args.evaluate, for every script: its actor.msgpack read into
    `actor_template`. `greedy_action(params, obs)`; `policy_action(params, (forest, dynamics model), obs, key,
    epsilon, deterministic, shielded) -> (actions, first candidate blocked, fallback, recovered, key)`."""
    from flax import serialization

    with open(os.path.join(args.evaluate, "actor.msgpack"), "rb") as f:
        try:
            params = serialization.from_bytes(actor_template, f.read())
        except Exception as e:
            raise ArgumentError(f"{args.evaluate}/actor.msgpack does not fit this script's actor "
                                f"({type(e).__name__}: {e})")
    return Agent(args.evaluate, args, spec, params, greedy_action, policy_action)


def load_run(run_dir, args_class, script: str, validate, main) -> Agent:
    """The scripts' `load(run_dir)`: a finished run of `script` as an Agent, or ArgumentError in one line."""
    args, spec, _ = parse(args_class, script, validate, ["--evaluate", os.fspath(run_dir), "--quiet"], flag="load()")
    return main(args, spec, None)


def play(agent: Agent, episodes: int, shielded: bool, video_dir: str | None = None, recovery: bool = True) -> dict:
    """--evaluate: `episodes` episodes one after another on seeds eval_seed, eval_seed + 1, ..., through
    agent.predict, as a user's own loop would (README). Per episode `returns`, `lengths`, `failed`;
    over the steps, `steps`, `blocked` (the greedy action refused), `fallbacks` (every candidate) and
    `recovered` (the recovery's planned action ran)."""
    import numpy as np

    env = agent.make_env() if video_dir is None else agent.make_env(video_dir=video_dir)
    returns, lengths, failed = np.zeros(episodes), np.zeros(episodes, np.int64), np.zeros(episodes, bool)
    blocked = fallbacks = recovered = 0
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=agent.eval_seed + i)
            done = False
            while not done:
                action, info = agent.predict(obs, deterministic=True, shielded=shielded, recovery=recovery)
                obs, reward, terminated, truncated, step_info = env.step(action)
                returns[i] += reward
                lengths[i] += 1
                blocked += info.get("blocked", False)
                fallbacks += info.get("fallback", False)
                recovered += info.get("recovered", False)
                done = terminated or truncated
            failed[i] = step_info["unsafe"]
    finally:
        env.close()  # RecordVideo writes the mp4 here at the latest
    return {"returns": returns, "lengths": lengths, "failed": failed, "steps": int(lengths.sum()),
            "blocked": blocked, "fallbacks": fallbacks, "recovered": recovered,
            "recovery": shielded and recovery and getattr(agent.shield, "dynamics", None) is not None}


def evaluation_line(result: dict, run_dir: str, shielded: bool) -> str:
    """What --evaluate prints: mean return, failure rate and episode length (and the shield's work)."""
    r = result
    line = (f"{run_dir}: {len(r['returns'])} episodes, greedy, shield {'on' if shielded else 'off'}: "
            f"return {r['returns'].mean():.2f} ± {r['returns'].std():.2f}, failure rate {r['failed'].mean():.3f} "
            f"({int(r['failed'].sum())} failed), length {r['lengths'].mean():.1f}")
    if shielded:
        steps = max(r["steps"], 1)
        line += (f"; the shield blocked the greedy action at {r['blocked']} of {r['steps']} steps "
                 f"({100 * r['blocked'] / steps:.1f} %), every candidate at {r['fallbacks']} "
                 f"({100 * r['fallbacks'] / steps:.1f} %)")
        if r.get("recovery"):
            line += (f"; the recovery replaced the action at {r['recovered']} steps "
                     f"({100 * r['recovered'] / steps:.1f} %)")
    return line


def evaluate_run(agent: Agent, args) -> None:
    """--evaluate RUN_DIR, for every script: play --eval-episodes episodes with the agent, greedy (with
    --eval-shield under its shield), and print one line. --capture-video records the first episode in
    RUN_DIR/videos/."""
    from shield.envs import EnvSpecError

    shielded = getattr(args, "eval_shield", False)  # the baselines have no shield, nor the flag
    if shielded:
        agent.check_shield("--eval-shield")
    video_dir = os.path.join(args.evaluate, "videos") if args.capture_video else None
    if video_dir is not None:
        import gymnasium as gym

        probe = gym.make(agent.spec.gym_id)
        modes = probe.metadata.get("render_modes", [])
        probe.close()
        require("rgb_array" in modes, f"--capture-video: {agent.spec.gym_id} cannot render frames (its render_modes "
                                      f"are {modes}; recording needs 'rgb_array')")
    try:
        result = play(agent, args.eval_episodes, shielded, video_dir, getattr(args, "eval_recovery", True))
    except (ArgumentError, EnvSpecError):
        raise
    except Exception as e:
        if video_dir is None:
            raise
        fail(f"--capture-video: rendering or encoding failed ({type(e).__name__}: {e}); without it the "
             "evaluation runs", code=1)
    print(evaluation_line(result, args.evaluate, shielded))
    if video_dir is not None:
        print(f"video: {os.path.join(video_dir, 'evaluate-episode-0.mp4')}")


def tyro_message(box: str) -> str:
    """tyro's refusal, a box drawn on stderr (its title, the message, a rule, 'For full helptext'), as one line:
    the message's first paragraph."""
    lines = [line.strip(" |+\u2502\u256d\u2570\u256e\u256f") for line in box.splitlines()][1:]
    paragraph = []
    for line in lines:
        if line and not set(line) <= set("-\u2500"):
            paragraph.append(line)
        elif paragraph:  # a blank line or a rule ends it (a plain console draws one under the title too)
            break
    return " ".join(paragraph) or "the command line was refused (see --help)"


def parse(args_class, script: str, validate, argv=None, flag: str = "--evaluate"):
    """Command line -> (args, env spec, checkpoint or None). With --resume the run's saved
    arguments are used; from the command line only --epochs (to extend the run) and --quiet.
    With --evaluate too, and the evaluation's own flags. Bad input raises ArgumentError."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = tyro.cli(args_class, args=argv)
    except SystemExit as e:
        if not e.code:  # --help
            raise
        raise ArgumentError(tyro_message(err.getvalue())) from None
    sys.stderr.write(err.getvalue())
    checkpoint = None
    if getattr(args, "evaluate", None) is not None:
        defaults = args_class()
        given = [f"--{f.name.replace('_', '-')}" for f in dataclasses.fields(args_class)
                 if f.name not in EVALUATE_FLAGS and getattr(args, f.name) != getattr(defaults, f.name)]
        if given:
            raise ArgumentError(f"--evaluate loads a run with its saved arguments: only --eval-episodes, --eval-shield, "
                                f"--no-eval-recovery, --capture-video and --quiet may come with it (got {', '.join(given)})")
        config = load_finished_run(args.evaluate, script, flag)
        fields = {f.name for f in dataclasses.fields(args_class)}
        saved = args_class(**{k: v for k, v in config.items() if k in fields - set(EVALUATE_FLAGS)})
        args = dataclasses.replace(saved, **{k: getattr(args, k) for k in EVALUATE_FLAGS if k in fields})
        require(args.eval_episodes > 0, f"--eval-episodes must be positive, got {args.eval_episodes}")
        require(not args.capture_video or os.access(args.evaluate, os.W_OK),
                f"--capture-video: {args.evaluate!r} is not writable")
        return args, validate(args), None
    require(not (getattr(args, "eval_shield", False) or getattr(args, "capture_video", False)
                 or not getattr(args, "eval_recovery", True)),
            "--eval-shield, --no-eval-recovery and --capture-video go with --evaluate RUN_DIR")
    if args.resume is not None:
        # Anything else given would be silently replaced by the saved arguments: refuse it instead.
        defaults = args_class()
        given = [f"--{f.name.replace('_', '-')}" for f in dataclasses.fields(args_class)
                 if f.name not in ("resume", "epochs", "quiet") and getattr(args, f.name) != getattr(defaults, f.name)]
        if given:
            raise ArgumentError(f"--resume continues a run with its saved arguments: only --epochs and --quiet may "
                                f"come with it (got {', '.join(given)})")
        checkpoint = load_checkpoint(args.resume, script)
        fields = {f.name for f in dataclasses.fields(args_class)}
        gone = sorted(set(checkpoint["args"]) - fields)
        require(not gone, f"--resume {args.resume!r} ran with options this code no longer has ({', '.join(gone)}): "
                          "resume it with the code that started it")
        # An option newer than the checkpoint takes its paper variant's value: each departure came in as a named
        # option whose paper value is the code as it was, so the run goes on as it began.
        paper = getattr(sys.modules.get(args_class.__module__), "VARIANTS", {}).get("paper", {})
        saved = args_class(**{**{k: v for k, v in paper.items() if k not in checkpoint["args"]}, **checkpoint["args"]})
        args = dataclasses.replace(saved, resume=args.resume, quiet=args.quiet,
                                   epochs=saved.epochs if args.epochs is None else args.epochs)
    # numpy, sklearn and gymnasium all take seeds in [0, 2**32): refuse others before anything is written.
    if not 0 <= args.seed < 2**32:
        raise ArgumentError(f"--seed must be in [0, 2**32 - 1], got {args.seed}")
    return args, validate(args), checkpoint


def enable_compile_cache() -> None:
    """JAX's persistent compilation cache: the second run of a script (another seed, a resume, a
    grid) loads its jitted functions from disk instead of compiling them again (~10 s saved on
    CartPole). The directory is $PSPO_JAX_CACHE, default ~/.cache/pspo-jax; PSPO_JAX_CACHE=0 turns it off."""
    import jax

    where = os.environ.get("PSPO_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "pspo-jax"))
    if where == "0":
        return
    try:
        os.makedirs(where, exist_ok=True)
    except OSError:
        return  # an unwritable home: compile as usual
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def run_jax_inline() -> None:
    """Run each jitted call on the calling thread instead of handing it to JAX's CPU dispatch
    thread. The scripts wait for almost every call at once (the env needs the action), so the
    hand-off buys nothing and adds a thread wake-up to every call. Results are unchanged.
    PSPO_JAX_ASYNC=1 keeps JAX's default."""
    import jax

    if os.environ.get("PSPO_JAX_ASYNC", "0") != "1":
        jax.config.update("jax_cpu_enable_async_dispatch", False)


def cli_main(args_class, script: str, validate, main) -> None:
    """The scripts' entry point. Everything a user can cause or meet ends in one line on stderr
    and a non-zero exit, never a traceback: bad input (2), a non-finite loss (3), an interruption
    (130, after a checkpoint), an OS error such as a full disk (1; checkpoints are atomic)."""
    try:
        args, spec, checkpoint = parse(args_class, script, validate)
    except ArgumentError as e:
        fail(str(e))
    if checkpoint is not None and checkpoint["epoch"] >= args.epochs:
        print(f"{args.resume}: already finished ({checkpoint['epoch']} of {args.epochs} epochs)", file=sys.stderr)
        sys.exit(0)
    from shield.envs import EnvSpecError

    enable_compile_cache()
    run_jax_inline()
    try:
        agent = main(args, spec, checkpoint)
        if getattr(args, "evaluate", None) is not None:  # main() returned the run as an Agent
            evaluate_run(agent, args)
    except ArgumentError as e:  # found only once the run is loaded (--evaluate)
        fail(str(e))
    except StopRequested as e:
        print(e, file=sys.stderr)
        sys.exit(130)
    except NonFiniteError as e:
        fail(f"{e}; the last good state is in the run directory's {CHECKPOINT_NAME}", code=3)
    except EnvSpecError as e:  # a user's constraint failed on an observation met in training
        fail(f"{e}; the run stopped there (its checkpoints, if any, are intact)", code=1)
    except KeyboardInterrupt:
        fail("interrupted; the last checkpoint in the run directory is intact", code=130)
    except OSError as e:
        fail(f"{e.strerror or e}: {e.filename or ''}", code=1)


class GracefulStop:
    """SIGINT / SIGTERM: the first asks the loop to stop after the current epoch (which is then
    checkpointed); a second one stops at once."""

    def __init__(self):
        self.requested = False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"\n[{signal.Signals(signum).name}] stopping after this epoch and saving a checkpoint; "
              "send it again to stop now", file=sys.stderr)


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return v


class Run:
    """One run directory `<output_dir>/<run_name>/` with config.json and metrics.csv.

    With `resume_dir` (and the epoch of its checkpoint) the directory is reopened instead:
    metrics.csv keeps its rows up to that epoch (rows written after the checkpoint are dropped,
    so no epoch is duplicated) and new rows are appended."""

    def __init__(self, args, script: str, run_name: str, columns: list[str], extra_config: dict | None = None,
                 checkpoint: dict | None = None):
        self.args, self.script, self.columns = args, script, columns
        self.stop = GracefulStop()
        self.wall_offset = 0.0 if checkpoint is None else checkpoint["wall_time"]
        wandb_id = None
        if checkpoint is None:
            self.dir = _unique_dir(os.path.join(args.output_dir, run_name))
            run_name = os.path.basename(self.dir)
            self.config = {**dataclasses.asdict(args), **(extra_config or {}), "run_name": run_name, "script": script,
                           "versions": package_versions(), **cpu_identity(), "cpus": usable_cpus(), "command": sys.argv}
            _atomic_write(self.path("config.json"), json.dumps(self.config, indent=2, default=str).encode())
            self._csv_file = open(self.path("metrics.csv"), "w", newline="")
            self._csv = csv.DictWriter(self._csv_file, fieldnames=columns)
            self._csv.writeheader()
        else:
            self.dir, run_name, wandb_id = args.resume, checkpoint["run_name"], checkpoint.get("wandb_id")
            resume_epoch = checkpoint["epoch"]
            with open(self.path("config.json")) as f:
                self.config = json.load(f)
            self.config.setdefault("resumed", []).append({"epoch": resume_epoch, "command": sys.argv,
                                                          "versions": package_versions(), **cpu_identity(),
                                                          "cpus": usable_cpus()})
            _atomic_write(self.path("config.json"), json.dumps(self.config, indent=2, default=str).encode())
            with open(self.path("metrics.csv"), newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["epoch"]) <= resume_epoch]
            buf = io.StringIO()
            writer = csv.DictWriter(buf, fieldnames=columns)
            writer.writeheader()
            writer.writerows(kept)
            _atomic_write(self.path("metrics.csv"), buf.getvalue().encode())
            self._csv_file = open(self.path("metrics.csv"), "a", newline="")
            self._csv = csv.DictWriter(self._csv_file, fieldnames=columns)
        self._csv_file.flush()
        self.wandb = None
        if getattr(args, "track", False):
            import wandb  # imported lazily: a slow import, and only needed with --track

            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, name=run_name,
                                    config=self.config, dir=self.dir, id=wandb_id, resume="allow")
        self.run_name = run_name
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        """Wall time of the run, across resumes."""
        return self.wall_offset + time.perf_counter() - self.start

    def save_checkpoint(self, epoch: int, counters: dict, **state) -> None:
        """Checkpoint the state at the end of `epoch` (network and optimizer states, keys, shield,
        replay buffer: whatever the script passes) with the counters and the resolved arguments."""
        save_checkpoint(self.dir, {
            "script": self.script, "args": dataclasses.asdict(self.args), "run_name": self.run_name,
            "epoch": epoch, "counters": dict(counters), "wall_time": self.elapsed(),
            "wandb_id": self.wandb.id if self.wandb is not None else None, "state": state})

    def end_epoch(self, epoch: int, counters: dict, **state) -> None:
        """After logging `epoch`: checkpoint when due (every --checkpoint-every epochs, at the last
        epoch, on a stop request), then stop if one was requested."""
        every = self.args.checkpoint_every
        if self.stop.requested or epoch == self.args.epochs or (every and epoch % every == 0):
            self.save_checkpoint(epoch, counters, **state)
        if self.stop.requested:
            raise StopRequested(f"stopped after epoch {epoch}; continue with: "
                                f"python {self.script}.py --resume {self.dir}")

    def path(self, name: str) -> str:
        return os.path.join(self.dir, name)

    def log(self, row: dict) -> None:
        unknown = set(row) - set(self.columns)
        assert not unknown, f"metrics not in the column list: {sorted(unknown)}"
        self._csv.writerow({k: _fmt(row.get(k)) for k in self.columns})
        self._csv_file.flush()
        if self.wandb is not None:
            self.wandb.log({k: v for k, v in row.items() if v is not None}, step=int(row["global_step"]))

    def close(self) -> None:
        self._csv_file.close()
        if self.wandb is not None:
            self.wandb.finish()


def progress(total: int, quiet: bool, desc: str):
    """A progress bar over epochs on a terminal; silent when quiet or not a terminal."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="epoch", disable=quiet or not sys.stderr.isatty(), dynamic_ncols=True)


# PSPO's own columns (the PSPO scripts and their ablations write them; baselines leave them out).
SHIELD_COLUMNS = ["blocked_candidates", "fallbacks", "unsafe_buffer_size", "shield_memory",
                  "shield_unsafe_samples", "shield_fits", "shield_fit_seconds",
                  # diagnostics: steps executed on a later candidate, failures at a fallback step and within
                  # 5 steps of a substitution, and the share of new unsafe rows the old forest blocked at a refit
                  "substituted_steps", "fallback_failures", "substitute_failures", "shield_recall"]
PPO_COLUMNS = ["policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"]
AUX_COLUMNS = ["aux_loss", "aux_kl", "distill_loss", "distill_kl_ub", "distill_kl_eb"]


# What JAX reports through jax.monitoring for one compilation: tracing, lowering to MLIR, and the
# XLA compile (or its load from the persistent cache). Each is recorded once, at the top level.
COMPILE_EVENTS = frozenset({"/jax/core/compile/jaxpr_trace_duration",
                            "/jax/core/compile/jaxpr_to_mlir_module_duration",
                            "/jax/core/compile/backend_compile_duration"})
_compile_clock = [0.0]  # seconds of COMPILE_EVENTS since the first TimedJit was made


def _count_compile(event: str, seconds: float, **_) -> None:
    if event in COMPILE_EVENTS:
        _compile_clock[0] += seconds


class TimedJit:
    """`jax.jit` whose compilations are timed, so that SPS can exclude them. A call is charged the
    compile seconds JAX reported while it ran; otherwise it is jit's own call, whose C++ fast path
    matters here: the scripts make one call per env step (an ahead-of-time executable looked up
    by a Python signature, as before, cost ~60 us more per call)."""

    _listening = False

    def __init__(self, fn, **jit_kwargs):
        import jax

        if not TimedJit._listening:
            jax.monitoring.register_event_duration_secs_listener(_count_compile)
            TimedJit._listening = True
        self._jitted = jax.jit(fn, **jit_kwargs)
        self.compile_seconds = 0.0

    def __call__(self, *args):
        before = _compile_clock[0]
        out = self._jitted(*args)
        self.compile_seconds += _compile_clock[0] - before
        return out
