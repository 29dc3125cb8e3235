"""Trainer throughput: our PPO against Stable-Baselines3's PPO, side by side, and the shield's cost.

Same task, network (64, 64 tanh), rollout length (n_envs x steps per env), 10 update
epochs over 250-sample minibatches (16 per epoch), CPU, one torch thread. Our PPO's KL early stop is
disabled so both run all 10 epochs. Figures are env steps per second of wall time,
updates included. The shield's overhead is PPO-Buffer's wall time over PPO's.

Usage: python bench/throughput_bench.py [--task goal_nav] [--epochs 3] [--n-envs 4] [--steps-per-env 1000]
Prints a table, then one JSON line as the last line.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import torch

import safeplan_sim
from safeplan_learner.commands.train import train


def ours(task: str, algo: str, steps: int, n_envs: int, per_env: int, seed: int) -> float:
    overrides = {"train.n_envs": n_envs, "train.steps_per_epoch": n_envs * per_env, "algo.target_kl": 1e9,
                 "algo.minibatch_size": 250, "algo.update_epochs": 10}
    start = time.perf_counter()
    train(task, algo, steps, seed, tempfile.mkdtemp(prefix="throughput-"), overrides=overrides, quiet=True)
    return time.perf_counter() - start


def stable_baselines(task: str, steps: int, n_envs: int, per_env: int, seed: int) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv
    env = DummyVecEnv([lambda: Monitor(safeplan_sim.make_task(task).unwrapped) for _ in range(n_envs)])
    model = PPO("MlpPolicy", env, n_steps=per_env, batch_size=250, n_epochs=10, learning_rate=3e-4, seed=seed,
                policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.Tanh}, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    elapsed = time.perf_counter() - start
    env.close()
    return elapsed


def _timed(function, job_args) -> float:
    torch.set_num_threads(1)
    return function(*job_args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="goal_nav")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--n-envs", type=int, default=4)
    parser.add_argument("--steps-per-env", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    steps = args.epochs * args.n_envs * args.steps_per_env
    # Each measurement runs in its own fresh process, one after another: in one shared
    # process the second trainer ran ~17% faster than the first, whichever it was.
    context = multiprocessing.get_context("spawn")
    jobs = {"sb3_ppo": (stable_baselines, (args.task, steps, args.n_envs, args.steps_per_env, args.seed)),
            "ppo": (ours, (args.task, "ppo", steps, args.n_envs, args.steps_per_env, args.seed)),
            "ppo_buffer": (ours, (args.task, "ppo_buffer", steps, args.n_envs, args.steps_per_env, args.seed))}
    timings = {}
    for name, (function, job_args) in jobs.items():
        # Not `with Pool`: its exit is terminate(), which SIGTERMs the worker before its exit
        # handlers unlink the semaphore tqdm's lock made there ("leaked semaphore" warning).
        # This executor's exit waits for the worker to leave on its own.
        with ProcessPoolExecutor(1, mp_context=context) as pool:
            timings[name] = pool.submit(_timed, function, job_args).result()
        print(f"{name}: {timings[name]:.2f} s", file=sys.stderr, flush=True)
    rates = {k: steps / v for k, v in timings.items()}
    print(f"{'trainer':>11} {'wall_s':>8} {'steps/s':>8}")
    for k in timings:
        print(f"{k:>11} {timings[k]:>8.2f} {rates[k]:>8.0f}")
    result = {"task": args.task, "env_steps": steps, "wall_s": {k: round(v, 3) for k, v in timings.items()},
              "steps_per_s": {k: round(v, 1) for k, v in rates.items()},
              "speedup_vs_sb3": round(rates["ppo"] / rates["sb3_ppo"], 3),
              "shield_overhead": round(timings["ppo_buffer"] / timings["ppo"] - 1.0, 3)}
    print(f"speed-up over SB3: {result['speedup_vs_sb3']}x (target >= 1.5); shield overhead {result['shield_overhead']:+.1%} (target <= 10%)")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
