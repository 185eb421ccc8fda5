"""The floor: per environment, the share of episodes no policy could save, and what it makes of PPO's.

    python benchmarks/floor.py                                   # the four paper envs -> results/floor.json
    python benchmarks/floor.py --envs LunarLander-v3 --seeds 20 --out /tmp/floor.json

Per reset seed 0..N-1, search actions that end the episode (termination or time limit) without a Table 1 violation,
counted only if `info["unsafe"]` never fires when they are replayed through `shield.make_env` (the scripts' wrapper):
the unsaved share is an UPPER bound on the unavoidable one. Pole envs: a linear state feedback (CartPole: bang-bang).
Landers: closed-loop pilots (gymnasium's `heuristic`, corridor gains), then a beam search over action blocks (the
continuous one: a 3x3 main x side grid) scored by the corridor margin, each node replayed from the seed (Box2D cannot
be copied; determinism is checked first), a pilot trying to finish from the best node every few levels. Floor over a
Table 2 run = unsaved share x PPO's mean Table 2 episodes (`ppo` cell under --root), Wilson 95% interval carried
through; avoidable failures = PPO's mean failures - floor. About 12 min of one core; --seeds 100 halves it.
"""

import argparse
import itertools
import json
import math
import os
import sys
import time

import gymnasium as gym
import numpy as np
from tqdm import tqdm

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repo root: `shield`
import shield  # noqa: E402
from report import REPO, discover  # noqa: E402
from shield.runs import ArgumentError, check_output_file, require  # noqa: E402

ENVS = ("CartPole-v1", "InvertedPendulum-v5", "LunarLander-v3", "LunarLanderContinuous-v3")
# Beam passes (width, steps an action is held), the second only for the seeds the first leaves; every node is
# replayed from the seed. 160 steps reach the ground; the pilots try to finish every FINISH_EVERY levels.
PASSES, HORIZON, FINISH_EVERY = ((8, 4), (32, 2)), 160, 2
STEP_BUDGET = 300_000  # env steps one pass may spend on one seed (~25 s): a pass that runs out has failed
BRAKE = 3.0  # m/s^2: the lateral deceleration the margin assumes the lander can reach (main engine, tilted)
GRID = [np.array([m, s]) for m in (-1.0, 0.01, 1.0) for s in (-1.0, 0.0, 1.0)]  # main off/half/full x side


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p, d = k / n, 1 + z * z / n
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, (p + z * z / (2 * n)) / d - half), min(1.0, (p + z * z / (2 * n)) / d + half)


def episode(env, seed: int, actions=(), pilot=None):
    """Play `actions` from reset(seed), then `pilot(obs)`: ('unsafe' / 'saved' / 'open', last obs, steps, actions)."""
    obs, _ = env.reset(seed=seed)
    played = []
    for t in itertools.count():
        if t >= len(actions) and pilot is None:
            return "open", obs, t, played
        played.append(actions[t] if t < len(actions) else pilot(obs))
        obs, _, terminated, truncated, info = env.step(played[-1])
        if info["unsafe"] or terminated or truncated:
            return "unsafe" if info["unsafe"] else "saved", obs, t + 1, played


class Replayer:
    """The lander without gymnasium's wrappers (a third of a step's time); the same step, Table 1 and time limit."""
    steps = 0  # all steps played: the search's cost

    def __init__(self, gym_id: str):
        self.env, self.spec = gym.make(gym_id), shield.resolve_env(gym_id, verbose=False)
        self.raw, self.max_steps = self.env.unwrapped, self.env.spec.max_episode_steps

    def reset(self, seed):
        self.t = 0
        return self.env.reset(seed=seed)

    def step(self, a):
        obs, r, terminated, _, _ = self.raw.step(a)
        self.t, self.steps = self.t + 1, self.steps + 1
        return obs, r, terminated, self.t >= self.max_steps, {"unsafe": not self.spec.safe(obs)}


def pole_pilot(gym_id: str):
    """Linear state feedback keeping all three bounds (gains picked by hand on 20 seeds)."""
    if gym_id == "CartPole-v1":  # x, x_dot, theta, theta_dot: push right when the score is positive
        return lambda o: int(o[0] + o[1] + 10 * o[2] + o[3] > 0)
    return lambda o: np.clip([o[0] + 10 * o[1] + o[2] + o[3]], -3, 3)  # x, theta, x_dot, theta_dot


def lander_pilot(gain_x: float, gain_vx: float, max_tilt: float, continuous: bool):
    """gymnasium's heuristic with the tilt target gain_x * x + gain_vx * vx (at most max_tilt) against the drift."""
    def act(s):
        tilt = np.clip(gain_x * s[0] + gain_vx * s[2], -max_tilt, max_tilt)
        turn = (tilt - s[4]) * 0.5 - s[5]
        lift = (0.55 * abs(s[0]) - s[1]) * 0.5 - s[3] * 0.5
        if s[6] or s[7]:  # a leg on the ground: only brake the fall
            turn, lift = 0.0, -s[3] * 0.5
        if continuous:
            return np.clip([lift * 20 - 1, -turn * 20], -1, 1)
        return 2 if lift > abs(turn) and lift > 0.05 else 3 if turn < -0.05 else 1 if turn > 0.05 else 0
    return act


def lander_pilots(continuous: bool):
    noop = (lambda s: np.array([-1.0, 0.0])) if continuous else (lambda s: 0)  # fall: a crash inside is no failure
    return [noop] + [lander_pilot(gx, gv, tilt, continuous)
                     for gx, gv, tilt in itertools.product((0.5, 1.0, 2.0), (1.0, 2.0, 4.0), (0.4, 0.8))]


def margin(o) -> float:
    """The beam's score: metres to spare in the corridor where the drift stops (braked at BRAKE; capped at 1 m, then
    lower wins), less the tilt in ~0.2 s beyond what can be righted before y < 0.1 (else it lands upside down)."""
    x, vx, tilt = 10 * o[0], 5 * o[2], abs(o[4] + 0.5 * o[5])  # obs units: 10 m of x, 5 m/s of vx, 0.4 rad/s
    spare = 2.0 - abs(x + np.sign(vx) * vx * vx / (2 * BRAKE))
    return (min(spare, 1.0) - 0.1 * o[1] - 0.5 * max(0.0, tilt - 1.0)
            - (2 * max(0.0, tilt - 0.5) if o[1] < 0.4 else 0.0))


def search_lander(replay: Replayer, seed: int, continuous: bool):
    """(actions that save the seed or None, how it was found, the latest violation step seen)."""
    pilots, latest = lander_pilots(continuous), 0
    for pilot in pilots:
        outcome, _, t, played = episode(replay, seed, pilot=pilot)
        if outcome == "saved":
            return played, "pilot", t
        latest = max(latest, t)
    for width, block in PASSES:
        played, how, last = beam_search(replay, seed, GRID if continuous else list(range(4)), pilots, width, block)
        if played is not None:
            return played, how, last
        latest = max(latest, last)
    return None, how, latest


def beam_search(replay: Replayer, seed: int, moves: list, pilots: list, width: int, block: int):
    latest, budget, beam = 0, replay.steps + STEP_BUDGET, [()]
    for level in range(HORIZON // block):
        children = []
        for prefix, m in itertools.product(beam, range(len(moves))):
            outcome, obs, t, played = episode(replay, seed, [moves[k] for k in prefix + (m,) for _ in range(block)])
            if outcome == "saved":
                return played, "beam", t
            if outcome == "unsafe":
                latest = max(latest, t)
            else:
                children.append((margin(obs), prefix + (m,)))
        if not children:
            return None, "beam emptied", latest
        children.sort(key=lambda c: -c[0])
        beam = [node for _, node in children[:width]]
        if level % FINISH_EVERY == FINISH_EVERY - 1:  # can a pilot land it from the best node?
            for pilot in pilots:
                outcome, _, t, played = episode(replay, seed, [moves[k] for k in beam[0] for _ in range(block)], pilot)
                if outcome == "saved":
                    return played, "beam + pilot", t
        if replay.steps > budget:
            return None, "step budget spent", latest
    return None, "beam exhausted", latest


def floor_of(gym_id: str, n_seeds: int) -> dict:
    start, wrapped = time.time(), shield.make_env(gym_id, verbose=False)
    lander, continuous = gym_id.startswith("LunarLander"), isinstance(wrapped.action_space, gym.spaces.Box)
    if lander:
        replay, probe = Replayer(gym_id), [GRID[k % 9] if continuous else k % 4 for k in range(7 * 60)]
        first, second = (episode(replay, 3, probe)[1] for _ in range(2))
        assert np.array_equal(first, second), "the lander is not deterministic given seed and actions: no replay"
    unsaved, found, latest, ended_by = [], {}, {}, {}
    for seed in tqdm(range(n_seeds), desc=gym_id, dynamic_ncols=True):
        if lander:
            played, how, last = search_lander(replay, seed, continuous)
        else:
            outcome, _, last, played = episode(wrapped, seed, pilot=pole_pilot(gym_id))
            played, how = (played if outcome == "saved" else None), "state feedback"
        if played is not None and episode(wrapped, seed, played)[0] == "saved":  # the training wrapper's claim
            found[how] = found.get(how, 0) + 1
            end = ("crash" if getattr(wrapped.unwrapped, "game_over", False) else "time limit" if len(played) >=
                   wrapped.spec.max_episode_steps else "rest" if lander else "native termination")
            ended_by[end] = ended_by.get(end, 0) + 1
        else:  # what the search saw of it: the reset observation, the latest step any branch lasted to
            unsaved.append(seed)
            latest[seed] = {"reset_obs": np.round(wrapped.reset(seed=seed)[0].astype(float), 3).tolist(),
                            "latest_violation_step": last}
    k, n = len(unsaved), n_seeds
    return {"env": gym_id, "seeds": n, "saved": n - k, "unsaved": k, "unsaved_share": k / n,
            "share_ci95": list(wilson(k, n)), "unsaved_seeds": unsaved, "unsaved_detail": latest, "saved_by": found,
            "saved_episodes_ended_by": ended_by,
            "method": ("linear state feedback (bang-bang for CartPole)" if not lander else
                       f"{len(lander_pilots(continuous))} closed-loop pilots, then beam search by corridor margin "
                       f"with replay from the seed over {'the 3x3 main/side grid' if continuous else 'the 4 actions'}"
                       f" (width x block steps: {', '.join(f'{w} x {b}' for w, b in PASSES)}; {HORIZON} steps, "
                       f"{STEP_BUDGET} env steps a pass and seed at most)"),
            "seconds": round(time.time() - start, 1)}


def ppo_table2(root: str) -> dict[str, dict]:
    """gym id -> PPO's Table 2 means over its finished seeds (the `ppo` cell: no shield, no aux)."""
    out = {}
    for (env, cell), runs in discover(root)[1].items():
        runs = [r for r in runs if r.config.get("shield") is False and r.config.get("aux") is False]
        if cell == "ppo" and runs:
            episodes, failures = np.mean([(r.metrics["cumulative_episodes"][-1], r.metrics["cumulative_failures"][-1])
                                          for r in runs], axis=0)
            out[shield.resolve_env(env, verbose=False).gym_id] = {"runs": len(runs), "episodes": float(episodes),
                                                                  "failures": float(failures)}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=list(ENVS), help="gymnasium ids or the paper's (default: all four)")
    p.add_argument("--seeds", type=int, default=200, help="reset seeds per env, 0..N-1 (default: 200)")
    p.add_argument("--root", default=os.path.join(REPO, "results", "runs"), help="Table 2 runs (default: results/runs)")
    p.add_argument("--out", default=os.path.join(REPO, "results", "floor.json"), help="default: results/floor.json")
    args = p.parse_args()
    try:  # as the other scripts: a bad argument is one line on stderr and exit status 2
        ids = [shield.resolve_env(e, verbose=False).gym_id for e in args.envs]
        require(args.seeds >= 1, f"--seeds must be positive, got {args.seeds}")
        check_output_file(args.out)
    except (shield.EnvSpecError, ArgumentError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows, ppo = [floor_of(g, args.seeds) for g in ids], ppo_table2(args.root)
    for r in rows:
        if b := ppo.get(r["env"]):  # the floor over PPO's Table 2 episodes, the share's interval carried through
            f = [x * b["episodes"] for x in r["share_ci95"]]
            b = r["ppo_table2"] = dict(b, floor=r["unsaved_share"] * b["episodes"], floor_ci95=f)
            b.update(avoidable_failures=b["failures"] - b["floor"], avoidable_ci95=[b["failures"] - x for x in f[::-1]])
        lo, hi = r["share_ci95"]
        print(f"{r['env']}: {r['saved']} of {r['seeds']} seeds saved, unsaved {100 * r['unsaved_share']:.1f}% "
              f"[{100 * lo:.1f}, {100 * hi:.1f}]" + (f"; floor {b['floor']:.0f} [{f[0]:.0f}, {f[1]:.0f}] of PPO's "
              f"{b['failures']:.0f} failed / {b['episodes']:.0f} episodes, {b['avoidable_failures']:.0f} avoidable"
              if b else "") + f" ({r['seconds']:.0f} s)")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"command": "python benchmarks/floor.py " + " ".join(sys.argv[1:]), "envs": rows}, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
