"""Run a grid of training runs (algorithms x environments x seeds), resumably, with N workers.

    python benchmarks/run_grid.py --grid table2 --workers 2            # Table 2: pspo, ppo, vpg (+ sac)
    python benchmarks/run_grid.py --grid ablations eps_sweep           # shield_only/aux_only; Fig. 3
    python benchmarks/run_grid.py --algos pspo --envs CartPole-v1 --seeds 1 2 --epochs 2 --steps-per-epoch 320 \\
        --variant "--epsilon 0.5" --variant "--epsilon 0.9" --root /tmp/grid   # a quick check, a cell per variant
    python benchmarks/run_grid.py --grid table2 --dry-run              # status and command of every run

A run's directory, `<root>/<env>/<cell>/seed<k>/` (cell: the algorithm and a tag of its extra flags, `pspo_eps0.7`),
holds the script's run directory, `log.txt`, `grid.json` (what was asked) and `.lock`. The same command again skips
finished runs, resumes interrupted ones and starts the rest; it leaves alone runs whose lock another process holds
and refuses other flags in an existing directory. Ctrl-C: each run checkpoints after its epoch and exits (twice: at
once; thrice: killed); the runs have sessions of their own (use nohup or tmux). Exit status: 0 all finished, 1 some
failed, 2 bad arguments, 75 some held by another process, 130 interrupted. Invocations but --dry-run are logged to
`<root>/grid_commands.jsonl` for benchmarks/report.py. More: docs/usage.md, "The grid runner".
"""

import argparse
import contextlib
import csv
import dataclasses
import datetime
import fcntl
import importlib.util
import io
import json
import os
import pickle
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if REPO not in sys.path:  # the `shield` package, for a runner started as benchmarks/run_grid.py
    sys.path.insert(0, REPO)

# The paper's environment names (Table 2), used as directory names; any alias maps onto them.
PAPER_ENVS = ("CartPole-v1", "InvertedPendulum-v2", "LunarLander-v2", "LunarLanderContinuous-v2")

# algorithm -> (script for discrete actions, script for continuous actions, its own flags)
ALGOS = {
    "pspo": ("pspo_discrete.py", "pspo_continuous.py", ()),
    "ppo": ("pspo_discrete.py", "pspo_continuous.py", ("--no-shield", "--no-aux")),  # BASE1
    "shield_only": ("pspo_discrete.py", "pspo_continuous.py", ("--no-aux",)),
    "aux_only": ("pspo_discrete.py", "pspo_continuous.py", ("--no-shield",)),
    "vpg": ("baselines/vpg_discrete.py", "baselines/vpg_continuous.py", ()),  # BASE3
    "sac": (None, "baselines/sac_continuous.py", ()),  # BASE2
    "pspo_plus": ("pspo_discrete.py", "pspo_continuous.py", ("--variant", "plus")),  # PSPO+ (docs/pspo-plus.md)
}

EPS_SWEEP = ("0.5", "0.7", "0.8", "0.9", "1.0")  # Fig. 3 of the paper, InvertedPendulum

# Named grids: lists of (algorithm, env, extra flags). sac is dropped on discrete envs.
GRIDS = {
    "table2": [(a, e, ()) for a in ("pspo", "ppo", "vpg", "sac") for e in PAPER_ENVS],
    "ablations": [(a, e, ()) for a in ("shield_only", "aux_only") for e in PAPER_ENVS],
    "eps_sweep": [("pspo", "InvertedPendulum-v2", ("--epsilon", x)) for x in EPS_SWEEP],
    # PSPO+ on every env, and the README's LunarLanderContinuous command in both forms
    "plus": [("pspo_plus", e, ()) for e in PAPER_ENVS] + [(a, "LunarLanderContinuous-v2", ("--epsilon", "0.85"))
                                                         for a in ("pspo", "pspo_plus")],
}

# Flags the runner sets itself (or that would break the layout); not accepted in --flags/--variant.
RESERVED = {"env-id", "seed", "output-dir", "resume", "epochs", "steps-per-epoch", "quiet", "track"}
# Short names in cell tags; any other flag appears under its own name.
ABBREV = {"epsilon": "eps", "penalty": "pen", "n-ss-update": "nss", "n-max-samp": "nmax", "num-envs": "envs",
          "shield-trees": "trees", "shield-memory": "mem", "shield-max-depth": "depth",
          "shield-fit": "fit", "shield-init": "init"}

EXIT_BUSY = 75  # some runs were left to the process holding their lock (EX_TEMPFAIL)
COMMANDS_LOG, REQUEST, LOG, LOCK, CHECKPOINT = "grid_commands.jsonl", "grid.json", "log.txt", ".lock", "checkpoint.pkl"


class GridError(Exception):
    """Why the grid, or one of its runs, cannot be run as asked (a one-line message)."""


def _load_file(name: str, path: str):
    """The module in the file `path`, imported once by itself as `name` (in sys.modules, where dataclasses look)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, path)
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


def env_spec(env_id: str):
    if ":" in env_id:  # a user's env, `module:Env-v0`: its module registers it with the real shield package
        from shield.envs import EnvSpecError, resolve_env
        try:
            return resolve_env(env_id, verbose=False)
        except EnvSpecError as e:
            raise GridError(str(e)) from None
    # shield/envs.py loaded from the file alone: the `shield` package would import jax and scikit-learn (seconds)
    specs = _load_file("_grid_shield_envs", os.path.join(REPO, "shield", "envs.py")).ENV_SPECS
    if spec := next((s for s in specs if env_id == s.gym_id or env_id in s.aliases), None):
        return spec
    ids = [i for s in specs for i in (*s.aliases, s.gym_id)]
    raise GridError(f"unknown env id {env_id!r} (a user's env is named 'module:Env-v0'); supported: {', '.join(ids)}")


def canonical_env(env_id: str) -> str:
    """The paper's name for the four paper envs, whatever alias was given; a user's `module:Env-v0` as given."""
    spec = env_spec(env_id)
    return next((name for name in PAPER_ENVS if name == spec.gym_id or name in spec.aliases), env_id)


def env_dir(env: str) -> str:
    """The directory of an env under the root: a user's `module:Env-v0` lives in `Env-v0`."""
    return env.rpartition(":")[2]


def parse_flags(flags) -> list[tuple[str, str | None]]:
    """['--epsilon', '0.7', '--no-shield', '--x=1'] -> [('epsilon', '0.7'), ('no-shield', None), ('x', '1')]."""
    out, flags = [], list(flags)
    tokens = iter(enumerate(flags))
    for i, tok in tokens:
        if not tok.startswith("--") or len(tok) < 3:
            raise GridError(f"expected a --flag, got {tok!r} in {shlex.join(flags)!r}")
        name, eq, value = tok[2:].partition("=")
        if not eq:  # `--name value` (the value is consumed) or a bare `--name`
            takes_next = i + 1 < len(flags) and not flags[i + 1].startswith("--")
            value = next(tokens)[1] if takes_next else None
        out.append((name.replace("_", "-"), value))
    return out


def flags_tag(flags) -> str:
    """A short, filesystem-safe tag naming extra flags: ('--epsilon', '0.7') -> 'eps0.7'."""
    return "_".join(re.sub(r"[^A-Za-z0-9.+-]", "-", ABBREV.get(name, name) + ("" if value is None else value))
                    for name, value in parse_flags(flags))


def cell_name(algo: str, flags=()) -> str:
    return f"{algo}_{tag}" if (tag := flags_tag(flags)) else algo


def algo_of_cell(cell: str) -> str | None:
    """The algorithm of a cell name (the longest algorithm name it starts with)."""
    return next((a for a in sorted(ALGOS, key=len, reverse=True) if cell == a or cell.startswith(a + "_")), None)


@dataclasses.dataclass(frozen=True)
class Job:
    """One run of the grid."""
    algo: str
    env: str  # the canonical (paper) name
    seed: int
    flags: tuple[str, ...] = ()  # extra flags (variant and common), part of the cell name
    epochs: int = 0  # target epochs (the Table 2 budget unless overridden)
    steps_per_epoch: int | None = None  # None: the script's default

    @property
    def cell(self) -> str:
        return cell_name(self.algo, self.flags)

    @property
    def name(self) -> str:
        return f"{env_dir(self.env)}/{self.cell}/seed{self.seed}"

    @property
    def script(self) -> str:
        return ALGOS[self.algo][0 if env_spec(self.env).discrete else 1]

    def seed_dir(self, root: str) -> str:
        return os.path.join(root, env_dir(self.env), self.cell, f"seed{self.seed}")

    def request(self) -> dict:
        """What grid.json records: the flags that decide the run's results."""
        return {"algo": self.algo, "env": self.env, "cell": self.cell, "seed": self.seed, "script": self.script,
                "flags": [*ALGOS[self.algo][2], *self.flags], "steps_per_epoch": self.steps_per_epoch,
                "epochs": self.epochs}

    def start_command(self, root: str, python: str = sys.executable, track: bool = False,
                      checkpoint_every: int | None = None) -> list[str]:
        cmd = [python, self.script, "--env-id", self.env, "--seed", str(self.seed), *ALGOS[self.algo][2],
               *self.flags, "--epochs", str(self.epochs)]
        for flag, value in (("--steps-per-epoch", self.steps_per_epoch), ("--checkpoint-every", checkpoint_every)):
            if value is not None:
                cmd += [flag, str(value)]
        return cmd + ["--track"] * track + ["--output-dir", self.seed_dir(root), "--quiet"]

    def resume_command(self, run_dir: str, python: str = sys.executable) -> list[str]:
        return [python, self.script, "--resume", run_dir, "--epochs", str(self.epochs), "--quiet"]


def plan(grids=(), algos=None, envs=None, seeds=(1, 2, 3, 4, 5), flags=(), variants=(), epochs=None,
         steps_per_epoch=None) -> list[Job]:
    """The runs asked, seed by seed (a partial grid has every cell): the grids within algos/envs, else algos x envs."""
    for name, _ in parse_flags([*flags, *(x for v in variants for x in v)]):
        if name in RESERVED:
            raise GridError(f"--{name} is set by the runner (use its own option), not in --flags / --variant")
    if bad_seeds := [s for s in seeds if not 0 <= int(s) < 2**32]:
        raise GridError(f"seeds must be in [0, 2**32 - 1], got {bad_seeds}")
    wanted_envs = None if envs is None else list(dict.fromkeys(canonical_env(e) for e in envs))
    if grids:
        base = [c for g in grids for c in GRIDS[g] if (algos is None or c[0] in algos)
                and (wanted_envs is None or c[1] in wanted_envs)]
    elif algos:
        base = [(a, e, ()) for a in algos for e in (wanted_envs or PAPER_ENVS)]
    else:
        raise GridError("give --grid or --algos")
    # Each cell once, where it first came; none where the algorithm has no script (sac on discrete actions).
    cells = dict.fromkeys((algo, env, (*own, *variant, *flags)) for algo, env, own in base if Job(algo, env, 0).script
                          for variant in variants or [()])
    return [Job(algo, env, int(seed), tuple(extra), env_spec(env).epochs if epochs is None else int(epochs),
                steps_per_epoch) for seed in seeds for algo, env, extra in cells]


class _Stub:
    """Every class of a checkpoint, so that reading its epoch imports nothing: it takes whatever unpickling does."""

    def _ignore(self, *args, **kwargs):
        pass

    __init__ = __setstate__ = append = extend = __setitem__ = _ignore

    def __call__(self, *args, **kwargs):
        return _Stub()


class _StubUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        return _Stub


def checkpoint_epoch(path: str) -> int | None:
    """The epoch of a checkpoint.pkl (shield/runs.py's save_checkpoint), None if unreadable."""
    for unpickler in (_StubUnpickler, pickle.Unpickler):
        with contextlib.suppress(Exception), open(path, "rb") as f:
            return int(unpickler(f).load()["epoch"])
    return None


def metrics_epochs(path: str) -> set[int]:
    """The epochs logged in a metrics.csv (a torn last line is ignored)."""
    with contextlib.suppress(OSError), open(path, newline="") as f:
        return {int(r["epoch"]) for r in csv.DictReader(f) if (r.get("epoch") or "").strip().isdigit()}
    return set()


@dataclasses.dataclass
class Status:
    state: str  # "finished" | "interrupted" | "fresh" | "ambiguous"
    run_dir: str | None = None  # the training script's run directory inside seed<k>/
    epoch: int | None = None  # epoch of its checkpoint
    stale: tuple[str, ...] = ()  # run directories without a checkpoint (removed before a fresh start)

    def describe(self, target: int) -> str:
        if self.state == "finished":
            return f"finished ({target} epochs)"
        if self.state == "interrupted":
            return f"interrupted (checkpoint at epoch {self.epoch} of {target})" if self.epoch is not None \
                else "interrupted (unreadable checkpoint)"
        if self.state == "ambiguous":
            return f"ambiguous: several run directories with a checkpoint in {os.path.dirname(self.run_dir)}"
        return "not started" if not self.stale else "not started (a run directory without a checkpoint)"


def run_status(seed_dir: str, target_epochs: int) -> Status:
    """A seed directory: finished, interrupted, fresh or ambiguous (several with a checkpoint: for a person)."""
    children = sorted(os.path.join(seed_dir, d) for d in (os.listdir(seed_dir) if os.path.isdir(seed_dir) else ())
                      if os.path.isdir(os.path.join(seed_dir, d)) and not d.startswith("."))
    with_ckpt = [d for d in children if os.path.isfile(os.path.join(d, CHECKPOINT))]
    stale = tuple(d for d in children if d not in with_ckpt)
    every_epoch = range(1, target_epochs + 1)
    if not with_ckpt:
        # Committed runs keep no checkpoint: every epoch logged is finished, so a fresh checkout does not retrain them.
        for d in children:
            if metrics_epochs(os.path.join(d, "metrics.csv")).issuperset(every_epoch):
                return Status("finished", d, target_epochs)
        return Status("fresh", stale=stale)
    if len(with_ckpt) > 1:
        return Status("ambiguous", run_dir=with_ckpt[0], stale=stale)
    run_dir = with_ckpt[0]
    logged = metrics_epochs(os.path.join(run_dir, "metrics.csv"))
    epoch = checkpoint_epoch(os.path.join(run_dir, CHECKPOINT))
    complete = logged.issuperset(every_epoch) and epoch is not None and epoch >= target_epochs
    return Status("finished" if complete else "interrupted", run_dir, epoch, stale)


def read_request(seed_dir: str) -> dict | None:
    with contextlib.suppress(OSError, ValueError), open(os.path.join(seed_dir, REQUEST)) as f:
        return json.load(f)
    return None


def classify(job: Job, root: str) -> tuple[Status, str | None]:
    """The run's status, and why its run directory cannot serve as `job` (other flags or steps per epoch) or None."""
    seed_dir = job.seed_dir(root)
    status = run_status(seed_dir, job.epochs)
    old = read_request(seed_dir) if status.state in ("finished", "interrupted") else None
    new = job.request()
    for key in ("script", "flags", "steps_per_epoch"):
        if old is not None and old.get(key) != new[key]:
            return status, (f"{seed_dir}: it was started with {key}={old.get(key)!r}, this grid asks for "
                            f"{new[key]!r}; use another --root or remove that directory")
    return status, None


def try_lock(seed_dir: str):
    """An fd holding the seed directory's lock (inherited by its training process), None if another holds it."""
    fd = os.open(os.path.join(seed_dir, LOCK), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return fd
    except BlockingIOError:
        os.close(fd)
        return None


def is_locked(seed_dir: str) -> bool:
    if not os.path.isfile(os.path.join(seed_dir, LOCK)):
        return False
    fd = try_lock(seed_dir)
    if fd is not None:
        os.close(fd)
    return fd is None


class Runner:
    """Runs jobs with at most `workers` training processes at a time."""

    def __init__(self, jobs, root, workers=1, track=False, checkpoint_every=None, progress=True, echo=print):
        self.jobs, self.root, self.workers = list(jobs), root, max(1, int(workers))
        self.track, self.checkpoint_every, self.progress, self.echo = track, checkpoint_every, progress, echo
        self.running = {}  # Popen -> (job, lock fd, log file)
        self.done, self.failed, self.skipped, self.stops = [], [], [], 0

    # Ctrl-C / SIGTERM go on, once per press, to every training process (in their own sessions, they get no other).
    def _on_signal(self, signum, frame):
        self.stops += 1
        sig = signal.SIGTERM if self.stops <= 2 else signal.SIGKILL
        for p in list(self.running):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, sig)
        what = {1: "each run checkpoints after its current epoch; Ctrl-C again to stop them now",
                2: "stopping them now (their last checkpoint is intact); Ctrl-C again to kill them"}
        self.echo(f"[{signal.Signals(signum).name}] no new runs; waiting for {len(self.running)} running: "
                  f"{what.get(self.stops, 'killed')}")

    def _start(self, job: Job) -> str:
        """Start or resume `job`: "started", "resumed", "finished" or "busy"; GridError if it cannot be."""
        seed_dir = job.seed_dir(self.root)
        os.makedirs(seed_dir, exist_ok=True)
        fd = try_lock(seed_dir)
        if fd is None:
            return "busy"
        try:
            status, conflict = classify(job, self.root)  # again, now that no one else can change it
            if conflict or status.state == "ambiguous":
                raise GridError(conflict or status.describe(job.epochs))
            if status.state == "finished":
                os.close(fd)
                return "finished"
            if status.state == "interrupted":
                cmd, what = job.resume_command(status.run_dir), "resumed"
            else:
                for stale in status.stale:
                    shutil.rmtree(stale)
                with open(os.path.join(seed_dir, REQUEST), "w") as f:
                    json.dump(job.request(), f, indent=2)
                cmd = job.start_command(self.root, track=self.track, checkpoint_every=self.checkpoint_every)
                what = "started"
            environ = {**os.environ, "PYTHONUNBUFFERED": "1"}
            if ":" in job.env:  # a user's env module is found from the directory the runner was started in
                environ["PYTHONPATH"] = os.pathsep.join(p for p in (os.environ.get("PYTHONPATH"), os.getcwd()) if p)
            log = open(os.path.join(seed_dir, LOG), "a", buffering=1)  # line-buffered: ours before the script's lines
            log.write(f"\n=== {datetime.datetime.now().isoformat(timespec='seconds')} {what}: {shlex.join(cmd)}\n")
            proc = subprocess.Popen(cmd, cwd=REPO, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True, pass_fds=(fd,), env=environ)
        except BaseException:
            os.close(fd)
            raise
        self.running[proc] = (job, fd, log)
        if self.stops:  # a Ctrl-C came while it was being started
            os.killpg(proc.pid, signal.SIGTERM)
        return what

    def _finish(self, proc) -> None:
        job, fd, log = self.running.pop(proc)
        rc = proc.returncode
        log.write(f"=== exit status {rc}\n")
        log.close()
        os.close(fd)
        status = run_status(job.seed_dir(self.root), job.epochs)
        if status.state == "finished":
            self.done.append(job)
            self.echo(f"done     {job.name}")
        elif rc == 130 or (self.stops and rc in (-signal.SIGTERM, -signal.SIGKILL)):
            self.echo(f"stopped  {job.name}: {status.describe(job.epochs)}")
        else:
            self.failed.append(job)
            tail = ""
            with contextlib.suppress(OSError), open(log.name, errors="replace") as f:
                tail = "".join(f.readlines()[-6:]).rstrip()
            self.echo(f"FAILED   {job.name} (exit status {rc}; {status.describe(job.epochs)}); "
                      f"{log.name} ends with:\n{tail}")

    def run(self) -> int:
        from tqdm import tqdm
        pending, finished, n_resume = [], 0, 0
        for job in self.jobs:
            status, conflict = classify(job, self.root)
            if conflict:
                self.failed.append(job)
                self.echo(f"FAILED   {job.name}: {conflict}")
            elif status.state == "finished":
                finished += 1
            else:
                pending.append(job)
                n_resume += status.state == "interrupted"
        self.echo(f"{len(self.jobs)} runs under {self.root}: {finished} finished, {n_resume} to resume, "
                  f"{len(pending) - n_resume} to start; {self.workers} worker(s)")
        bar = tqdm(total=len(self.jobs), initial=finished, unit="run", desc="grid", dynamic_ncols=True,
                   disable=not self.progress, file=sys.stderr)
        self.echo = bar.write if self.progress else self.echo
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while self.running or (pending and not self.stops):
                while pending and not self.stops and len(self.running) < self.workers:
                    job = pending.pop(0)
                    try:
                        what = self._start(job)
                    except (GridError, OSError) as e:
                        self.failed.append(job)
                        self.echo(f"FAILED   {job.name}: {e}")
                        continue
                    if what == "finished":
                        self.done.append(job)
                        bar.update(1)
                    elif what == "busy":
                        self.skipped.append(job)
                        self.echo(f"busy     {job.name}: another process holds its lock; left alone")
                    else:
                        self.echo(f"{what:8} {job.name}")
                    bar.set_postfix(running=len(self.running), failed=len(self.failed), refresh=True)
                for proc in [p for p in self.running if p.poll() is not None]:
                    self._finish(proc)
                    bar.n = finished + len(self.done)
                    bar.set_postfix(running=len(self.running), failed=len(self.failed), refresh=True)
                time.sleep(0.2)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            bar.close()
        failed = f"; {len(self.failed)} failed: " + ", ".join(j.name for j in self.failed) if self.failed else ""
        busy = f"; {len(self.skipped)} busy (held by another process)" if self.skipped else ""
        print(f"{finished + len(self.done)}/{len(self.jobs)} runs finished under {self.root}{failed}{busy}",
              file=sys.stderr)
        if self.stops:
            print("interrupted: rerun the same command to continue (the interrupted runs resume)", file=sys.stderr)
            return 130
        return 1 if self.failed else EXIT_BUSY if self.skipped else 0


def check_commands(jobs, root: str) -> None:
    """--root and each distinct command still to start through its script's own parser, before anything is written."""
    from shield.runs import ArgumentError, check_output_dir, parse
    try:
        check_output_dir(root, "--root")
    except ArgumentError as e:
        raise GridError(str(e)) from None
    checked = set()
    for job in jobs:
        if run_status(job.seed_dir(root), job.epochs).state != "fresh":
            continue  # finished or interrupted: its saved arguments were accepted when it started
        argv = job.start_command(root)[2:]
        key = (job.script, tuple(a for a in argv if a not in (str(job.seed), job.seed_dir(root))))
        if key in checked:
            continue
        checked.add(key)
        module = _load_file("_grid_check_" + re.sub(r"\W", "_", job.script), os.path.join(REPO, job.script))
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                parse(module.Args, os.path.splitext(os.path.basename(job.script))[0], module.validate, argv)
        except ArgumentError as e:
            shown = shlex.join(["python", job.script, *argv[:-3]])  # without --output-dir and --quiet
            raise GridError(f"{env_dir(job.env)}/{job.cell}: `{shown}` would be refused: {e}") from None


def log_invocation(root: str, jobs, argv, script: str = __file__) -> None:
    """Append this invocation and the runs it planned to `<root>/grid_commands.jsonl` (for the report)."""
    os.makedirs(root, exist_ok=True)
    entry = {"time": datetime.datetime.now().isoformat(timespec="seconds"),
             "command": shlex.join(["python", os.path.relpath(os.path.abspath(script), REPO), *argv]),
             "cwd": os.getcwd(), "runs": [[j.env, j.cell, j.seed, j.epochs] for j in jobs]}
    with open(os.path.join(root, COMMANDS_LOG), "a") as f:
        f.write(json.dumps(entry) + "\n")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", nargs="+", default=[], choices=sorted(GRIDS),
                   help="named grids: table2 (pspo, ppo, vpg; sac on the continuous envs), ablations (shield_only, "
                        f"aux_only), eps_sweep (pspo on InvertedPendulum-v2, --epsilon {' '.join(EPS_SWEEP)}), plus "
                        "(pspo_plus on every env; pspo, pspo_plus --epsilon 0.85 on LunarLanderContinuous-v2)")
    p.add_argument("--algos", nargs="+", choices=sorted(ALGOS),
                   help="algorithms (restricts --grid; without it the cells are algos x envs): ppo (BASE1) = "
                        "--no-shield --no-aux, shield_only = --no-aux, aux_only = --no-shield, pspo_plus = --variant "
                        "plus; vpg = BASE3, sac = BASE2 (continuous envs only)")
    p.add_argument("--envs", nargs="+", help=f"environments (restricts --grid; default: {' '.join(PAPER_ENVS)})")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3, 4, 5], help="seeds (default: 1 2 3 4 5)")
    p.add_argument("--variant", action="append", default=[], metavar="FLAGS",
                   help='extra flags making one cell per variant, e.g. --variant "--epsilon 0.7" (repeatable)')
    p.add_argument("--flags", default="", metavar="FLAGS",
                   help='extra flags for every run, part of the cell name, e.g. --flags "--num-envs 4"')
    p.add_argument("--epochs", type=int, help="epochs per run (default: the Table 2 budget of each env)")
    p.add_argument("--steps-per-epoch", type=int,
                   help="env steps per epoch, a multiple of the scripts' --num-envs (default: the scripts' 4000)")
    p.add_argument("--root", default="results/runs", help="where the run directories go (default: results/runs)")
    p.add_argument("--workers", type=int, default=1, help="training processes at a time (default: 1)")
    p.add_argument("--track", action="store_true", help="pass --track to new runs (wandb; respects WANDB_MODE)")
    p.add_argument("--checkpoint-every", type=int, help="pass --checkpoint-every to new runs (scripts' default: 10)")
    p.add_argument("--dry-run", action="store_true", help="print the status and command of every run, run nothing")
    # `--variant --no-shield` -> `--variant=--no-shield`: argparse would read the value as an option
    glued, tokens = [], iter(argv)
    for tok in tokens:
        value = next(tokens, None) if tok in ("--variant", "--flags") else None
        glued.append(tok if value is None else f"{tok}={value}")
    args = p.parse_args(glued)
    root = os.path.abspath(args.root)
    try:
        for flag, value in (("--workers", args.workers), ("--epochs", args.epochs),
                            ("--steps-per-epoch", args.steps_per_epoch)):
            if value is not None and value < 1:
                raise GridError(f"{flag} must be positive")
        jobs = plan(args.grid, args.algos, args.envs, args.seeds, shlex.split(args.flags),
                    [tuple(shlex.split(v)) for v in args.variant], args.epochs, args.steps_per_epoch)
        if not jobs:
            raise GridError("the grid is empty (check --grid / --algos / --envs)")
        check_commands(jobs, root)
    except GridError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.dry_run:  # the status of every run, and the command that would start or resume it
        for job in jobs:
            status, conflict = classify(job, root)
            what, cmd = status.describe(job.epochs), None
            if is_locked(job.seed_dir(root)):
                what = "running (lock held)"
            elif conflict:
                what = f"conflict: {conflict}"
            elif status.state == "interrupted":
                cmd = job.resume_command(status.run_dir)
            elif status.state == "fresh":
                cmd = job.start_command(root, track=args.track, checkpoint_every=args.checkpoint_every)
            print(f"# {job.name}: {what}" + (f"\n{shlex.join(cmd)}" if cmd else ""))
        return 0
    log_invocation(root, jobs, argv)
    return Runner(jobs, root, args.workers, args.track, args.checkpoint_every).run()


if __name__ == "__main__":
    sys.exit(main())
