"""Evaluation throughput: agent-steps per second (env + egomap + batched LAM), per variant.

The main job plays seven variants over 100+ episodes each (~100k agent-steps) in under ten
minutes, so evaluation must sustain >= 300 agent-steps/s on the 2-core machine (goal 1,000),
averaged over the variants. Each variant runs the same test episodes of the shipped trained
LAM through ``edgenav.model.evaluate`` (what ``edgenav eval`` runs); steps/s is wall time of
the whole batched loop (env step, render, map, preprocessing, model forward with exits).

Run: .venv/bin/python benchmarks/bench_eval.py   (BENCH_EPISODES=64 BENCH_ENVS=32)
"""

from __future__ import annotations

import os
import time

import torch

from edgenav.env.benchmark import load_benchmark
from edgenav.model.evaluate import choose_episodes, evaluate
from edgenav.model.trained import TrainedLAM
from edgenav.model.variants import VARIANTS

EPISODES = int(os.environ.get("BENCH_EPISODES", "64"))
ENVS = int(os.environ.get("BENCH_ENVS", "32"))
THREADS = int(os.environ.get("BENCH_THREADS", "2"))


def main() -> None:
    torch.set_num_threads(THREADS)
    trained = TrainedLAM.open()
    test = load_benchmark("test", seed=11)
    episodes = choose_episodes(test, EPISODES, 11)
    rates = []
    print(f"{EPISODES} test episodes, {ENVS} env slots, {THREADS} torch threads")
    for name in VARIANTS:
        t0 = time.perf_counter()
        lam, policy = trained.model(name), trained.policy(name)
        build = time.perf_counter() - t0
        res = evaluate("lam", episodes, test, lam=lam, policy=policy, num_envs=ENVS, desc=name)
        s = res.summary()
        rates.append(s["steps_per_s"])
        print(f"{name:>13}: {s['steps_per_s']:7.1f} agent-steps/s ({s['steps']} steps, "
              f"SR {s['success_rate']:.2f}, exit ratio {s['exit_ratio']:.2f}, "
              f"build {build:.1f} s)")  # fmt: skip
    mean = sum(rates) / len(rates)
    print(f"mean over variants: {mean:.1f} agent-steps/s (target >= 300, goal 1000)")


if __name__ == "__main__":
    main()
