"""Manipulation task throughput next to the bare gymnasium-robotics env it wraps (issue 14).

For each manipulation task: steps/s of ``task.step`` (random valid actions, resets
excluded from the timed steps, as in bench/sim_bench.py) next to steps/s of the bare
gymnasium-robotics env's ``step`` with the same actions. ratio = ours / bare; the
target is >= 0.9.

The bare reference is built with the same class and keyword arguments as the task's
inner env, from gymnasium-robotics' own registration, with no wrappers:
  pen  -> gymnasium.make("HandManipulatePenDense-v1").unwrapped
  egg  -> gymnasium.make("HandManipulateEgg_ContinuousTouchSensorsDense-v1").unwrapped
  fetch_push -> MujocoFetchPushEnv(reward_type="dense") on the task's tall-block model
        (stock FetchPush-v4 code, only the compiled XML differs: a 5 cm cube made a
        20 cm block, so the contacts match ours); the stock cube FetchPushDense-v4 is
        timed too, as the "stock" column, for reference.
(The Dense ids, because the tasks keep the dense reward; sparse vs dense differs by one
comparison.) Each bare reset uses the very seed our task hands its inner env, and both
reset at the same steps, so the two simulate the same states and the difference is our
wrapper's overhead alone. Blocks of ``--block`` steps alternate ours/bare (the order
flips every block) so load changes on the machine hit both; the reported rates are the
medians over blocks, and ratio is the median of the per-block ratios.

Usage: python bench/manipulation_bench.py [--blocks 8] [--block 250] [--tasks fetch_push pen egg]
Prints a table, then one JSON line {"rows": [...]} as the last line.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import gymnasium as gym
import numpy as np

import safeplan_sim

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sim_bench import frame_skip_of  # noqa: E402  (the shared convention: frame skip of a task)

MANIPULATION = ("fetch_push", "pen", "egg")
BARE_IDS = {"fetch_push": "FetchPushDense-v4", "pen": "HandManipulatePenDense-v1",
            "egg": "HandManipulateEgg_ContinuousTouchSensorsDense-v1"}
TARGET = 0.9


def bare_env(name: str, task):
    """The bare gymnasium-robotics env that ``task`` wraps (see the module docstring)."""
    import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    if name == "fetch_push":
        from safeplan_sim.manipulation import _TallBlockFetchPush
        from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv
        # The tall-block model built exactly as the task builds it, stepped by the stock class.
        env = _TallBlockFetchPush(task.config.block_half_height, reward_type="dense")
        assert type(env).step is MujocoFetchPushEnv.step
        return env
    return gym.make(BARE_IDS[name]).unwrapped


def inner_seed(seed: int) -> int:
    """The seed a task draws for its inner env on ``reset(seed=seed)``."""
    return int(gym.utils.seeding.np_random(seed)[0].integers(2**31 - 1))


def timed_ours(env, actions, seeds):
    """Seconds spent in env.step over ``actions``; resets (seeded from ``seeds``) untimed.
    Returns (seconds, reset step indices)."""
    env.reset(seed=next(seeds))
    stepping, resets = 0.0, []
    for i, action in enumerate(actions):
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        stepping += time.perf_counter() - start
        if terminated or truncated:
            env.reset(seed=next(seeds))
            resets.append(i)
    return stepping, resets


def timed_bare(env, actions, seeds, resets):
    """The same for the bare env, reset at our reset points with our inner seeds."""
    env.reset(seed=inner_seed(next(seeds)))
    reset_at, stepping = set(resets), 0.0
    for i, action in enumerate(actions):
        start = time.perf_counter()
        env.step(action)
        stepping += time.perf_counter() - start
        if i in reset_at:
            env.reset(seed=inner_seed(next(seeds)))
    return stepping


def measure(name: str, blocks: int, block: int, seed: int, stock: bool = True) -> dict:
    ours = safeplan_sim.make_task(name).unwrapped
    bare = bare_env(name, ours)
    stock_env = gym.make(BARE_IDS[name]).unwrapped if (stock and name == "fetch_push") else None
    rng = np.random.default_rng(seed)
    ours_rates, bare_rates, stock_rates, ratios, episodes = [], [], [], [], 0
    for b in range(blocks):
        actions = list(rng.uniform(-1, 1, size=(block,) + ours.action_space.shape).astype(np.float32))
        first = seed * 100_003 + b * 1000  # episode seeds of this block: first, first + 1, ...
        def run_ours():
            return timed_ours(ours, actions, iter(range(first, first + block + 1)))
        def run_bare(resets):
            return timed_bare(bare, actions, iter(range(first, first + block + 1)), resets)
        if b % 2 == 0:
            t_ours, resets = run_ours()
            t_bare = run_bare(resets)
        else:
            # bare first: its reset points come from a dry run of ours' terminations, which are
            # deterministic; re-time ours afterwards.
            _, resets = timed_ours(ours, actions[: block], iter(range(first, first + block + 1)))
            t_bare = run_bare(resets)
            t_ours, resets2 = run_ours()
            assert resets2 == resets
        if stock_env is not None:
            t_stock = timed_bare(stock_env, actions, iter(range(first, first + block + 1)), resets)
            stock_rates.append(block / t_stock)
        episodes += len(resets)
        ours_rates.append(block / t_ours)
        bare_rates.append(block / t_bare)
        ratios.append(t_bare / t_ours)
    skip = frame_skip_of(ours)
    ours.close()
    bare.close()
    row = {"task": name, "bare": BARE_IDS[name] + (" (tall-block model)" if name == "fetch_push" else ""),
           "frame_skip": skip, "ours_steps_per_s": round(statistics.median(ours_rates), 1),
           "bare_steps_per_s": round(statistics.median(bare_rates), 1),
           "ratio": round(statistics.median(ratios), 3), "ratio_min": round(min(ratios), 3),
           "ratio_max": round(max(ratios), 3), "target": TARGET, "blocks": blocks, "block_steps": block,
           "episodes": episodes}
    row["met"] = row["ratio"] >= TARGET
    if stock_rates:
        row["stock_cube_steps_per_s"] = round(statistics.median(stock_rates), 1)
    return row


def check_same_states(name: str, seed: int = 0, steps: int = 30) -> None:
    """Sanity check of the pairing: ours and bare see the same observations step for step."""
    ours = safeplan_sim.make_task(name).unwrapped
    bare = bare_env(name, ours)
    rng = np.random.default_rng(seed)
    obs, _ = ours.reset(seed=seed)
    bare_obs, _ = bare.reset(seed=inner_seed(seed))
    n = bare_obs["observation"].shape[0]
    assert np.array_equal(obs[:n], bare_obs["observation"]), name
    for _ in range(steps):
        action = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
        obs, _, terminated, truncated, _ = ours.step(action)
        bare_obs = bare.step(action)[0]
        assert np.array_equal(obs[:n], bare_obs["observation"]), name
        if terminated or truncated:
            break
    ours.close()
    bare.close()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=8, help="alternating ours/bare blocks per task")
    parser.add_argument("--block", type=int, default=250, help="steps per block")
    parser.add_argument("--tasks", nargs="+", default=list(MANIPULATION), choices=list(MANIPULATION))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(f"load average: {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f} {os.getloadavg()[2]:.2f} on {os.cpu_count()} CPUs", flush=True)
    print(f"{'task':>10} {'skip':>4} {'ours/s':>8} {'bare/s':>8} {'ratio':>6} {'min':>6} {'max':>6} {'>=0.9':>5}  bare env", flush=True)
    rows = []
    for name in args.tasks:
        check_same_states(name)
        row = measure(name, args.blocks, args.block, args.seed)
        rows.append(row)
        extra = f"; stock cube {row['stock_cube_steps_per_s']}/s" if "stock_cube_steps_per_s" in row else ""
        print(f"{name:>10} {row['frame_skip']:>4} {row['ours_steps_per_s']:>8} {row['bare_steps_per_s']:>8} "
              f"{row['ratio']:>6} {row['ratio_min']:>6} {row['ratio_max']:>6} {'yes' if row['met'] else 'NO':>5}  "
              f"{row['bare']}{extra}", flush=True)
    print(json.dumps({"load_average": [round(x, 2) for x in os.getloadavg()], "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
