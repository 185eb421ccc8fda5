"""The benchmark's own bookkeeping (benchmarks/speed.py): the smaller-memory copy of a shield and
the fit-share grouping by shield flags. The timings themselves are never asserted."""

import csv
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import speed  # noqa: E402
from shield import AdaptiveShield  # noqa: E402


def test_smaller_memory_keeps_every_unsafe_row_and_leaves_the_original_alone():
    shield = AdaptiveShield(3, n_actions=2, memory_cap=50, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(200, 3)).astype(np.float32)
    unsafe = np.zeros(200, bool)
    unsafe[[5, 70, 150]] = True
    shield.record(obs, rng.integers(0, 2, 200), unsafe)
    x_before, y_before = shield.memory()

    small = speed.smaller_memory(shield, 20)
    x, y = small.memory()
    assert small.n_safe == 20 and small.n_unsafe == 3
    np.testing.assert_array_equal(x[:20], x_before[:20])  # the first slots of the reservoir
    np.testing.assert_array_equal(x[20:], obs[[5, 70, 150]])  # every unsafe row
    np.testing.assert_array_equal(y, np.concatenate([np.zeros(20), y_before[50:]]))
    small.record(obs[:10], np.zeros(10), np.zeros(10, bool))  # the copy stays a working reservoir
    assert small.n_safe == 20
    x_after, _ = shield.memory()
    assert shield.n_safe == 50 and np.array_equal(x_after, x_before)


def _run(tmp_path, name, config, fit_per_epoch, epochs, wall_per_epoch=10.0):
    d = tmp_path / name
    d.mkdir()
    (d / "config.json").write_text(json.dumps(config))
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["epoch", "shield_fit_seconds", "wall_time"])
        w.writeheader()
        for e in range(1, epochs + 1):
            w.writerow({"epoch": e, "shield_fit_seconds": fit_per_epoch, "wall_time": wall_per_epoch * e})
    return str(d)


def test_fit_share_targets_keep_non_default_memory_apart(tmp_path):
    base = {"gym_id": "LunarLander-v3", "epochs": 200, "steps_per_epoch": 4000, "epsilon": 0.85}
    default = _run(tmp_path, "default", dict(base, shield_memory=20000), 3.0, 200)  # 30% of the wall time
    small = _run(tmp_path, "small", dict(base, shield_memory=5000), 0.5, 200)       # 5%
    shares = speed.fit_share(default) + speed.fit_share(small)
    assert [s["flags"] for s in shares] == ["", "--shield-memory 5000"]
    assert all(s["table2"] for s in shares)
    np.testing.assert_allclose([s["share"] for s in shares], [0.3, 0.05])
    rows = {name: ok for name, _, ok in speed.targets({"envs": {}, "shares": shares, "full": []})}
    assert rows["LunarLander-v3: shield fitting <= 10% of the run's wall time"] is False
    assert rows["LunarLander-v3 (--shield-memory 5000): shield fitting <= 10% of the run's wall time"] is True


def test_free_policy_bound_is_env_steps_at_the_limit_then_the_update():
    # 4000 steps at 40,000 steps/s take 0.1 s; with a 0.1 s update an epoch is 0.2 s: 20,000 steps/s.
    assert speed.free_policy_bound(40_000, 0.1, 4000) == 20_000
    assert speed.free_policy_bound(None, 0.1, 4000) is None
    env = {"gym_id": "CartPole-v1", "limit": {"sps": 40_000}, "variants": [],
           "runs": {"ppo": {"sps": 12_000, "update_s": 0.1, "steps_per_epoch": 4000}}, "shield": {"queries": []}}
    rows = {name: (measured, ok) for name, measured, ok in speed.targets({"envs": {"CartPole-v1": env}, "shares": [],
                                                                          "full": []})}
    measured, ok = rows["CartPole-v1: PPO ablation >= 15,000 sps"]
    assert ok is False and measured.startswith("12,000") and "at most 20,000" in measured
