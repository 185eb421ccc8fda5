"""Run bookkeeping shared by every training script: argument errors, the run directory,
`config.json`, `metrics.csv` (GUIDE 6), wandb and the progress bar. Knows nothing of the algorithms."""

from __future__ import annotations

import csv
import dataclasses
import importlib.metadata
import json
import math
import os
import platform
import sys
import time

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


class ArgumentError(Exception):
    pass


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


def check_output_dir(output_dir: str) -> None:
    """Fail before anything is written if the output directory cannot be created or written."""
    probe = os.path.abspath(output_dir)
    while not os.path.exists(probe):
        probe = os.path.dirname(probe)
    require(os.path.isdir(probe) and os.access(probe, os.W_OK), f"--output-dir {output_dir!r} is not writable")


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return v


class Run:
    """One run directory `<output_dir>/<run_name>/` with config.json and metrics.csv."""

    def __init__(self, args, run_name: str, columns: list[str], extra_config: dict | None = None):
        self.dir = os.path.join(args.output_dir, run_name)
        os.makedirs(self.dir, exist_ok=False)
        self.columns = columns
        self.config = {**dataclasses.asdict(args), **(extra_config or {}), "run_name": run_name,
                       "versions": package_versions(), "command": sys.argv}
        with open(self.path("config.json"), "w") as f:
            json.dump(self.config, f, indent=2, default=str)
        self._csv_file = open(self.path("metrics.csv"), "w", newline="")
        self._csv = csv.DictWriter(self._csv_file, fieldnames=columns)
        self._csv.writeheader()
        self._csv_file.flush()
        self.wandb = None
        if getattr(args, "track", False):
            import wandb  # imported lazily: a slow import, and only needed with --track

            self.wandb = wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, name=run_name,
                                    config=self.config, dir=self.dir)
        self.start = time.perf_counter()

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
                  "shield_unsafe_samples", "shield_fits", "shield_fit_seconds"]
PPO_COLUMNS = ["policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"]
AUX_COLUMNS = ["aux_loss", "aux_kl", "distill_loss", "distill_kl_ub", "distill_kl_eb"]


class TimedJit:
    """`jax.jit` whose compilations are timed, so that SPS can exclude them. One ahead-of-time
    compiled executable per distinct argument shape signature (e.g. per shield capacity)."""

    def __init__(self, fn, **jit_kwargs):
        import jax

        self._jax = jax
        self._jitted = jax.jit(fn, **jit_kwargs)
        self._cache = {}
        self.compile_seconds = 0.0

    def _signature(self, x):
        """(shape, dtype, weak type): what decides whether a compiled executable accepts `x`."""
        if not hasattr(x, "dtype"):  # a Python scalar is a weakly typed 0-d array to jit
            x = self._jax.typeof(x)
        return x.shape, x.dtype, getattr(x, "weak_type", False)

    def __call__(self, *args):
        leaves, treedef = self._jax.tree.flatten(args)
        key = (treedef, tuple(map(self._signature, leaves)))
        exe = self._cache.get(key)
        if exe is None:
            start = time.perf_counter()
            exe = self._cache[key] = self._jitted.lower(*args).compile()
            self.compile_seconds += time.perf_counter() - start
        return exe(*args)
