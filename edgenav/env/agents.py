"""Habitat's ``Agent`` protocol, two reference agents and the evaluation loop.

An agent written for habitat-lab (``reset()``, ``act(observations) -> {"action": int}``) runs
unchanged. ``evaluate`` plays episodes through an ``ObjectNavEnv`` and averages Habitat's
metrics, plus the environment's own speed (steps/s and render ms, measured inside the env).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np
from tqdm import tqdm

from edgenav.env.scene import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT

METRIC_KEYS = ("success", "spl", "soft_spl", "distance_to_goal", "steps", "collisions")


@runtime_checkable
class Agent(Protocol):
    """habitat.core.agent.Agent."""

    def reset(self) -> None: ...

    def act(self, observations: dict) -> dict: ...


class RandomAgent:
    """habitat-challenge's random agent: uniform over all actions, STOP included.

    STOP is drawn with probability 1/4 each step, so episodes end after ~4 steps and SR ~ 0,
    which is what Habitat reports for a random ObjectNav agent.
    """

    ACTIONS = (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, observations: dict) -> dict:
        return {"action": int(self.rng.choice(self.ACTIONS))}


class OracleAgent:
    """habitat-lab's ShortestPathFollower agent: the greedy geodesic expert on the env's state.

    Like Habitat's, it reads the simulator (the env), not the observations.
    """

    def __init__(self, env):
        self.env = env.unwrapped

    def reset(self) -> None:
        pass

    def act(self, observations: dict) -> dict:
        return {"action": int(self.env.expert_action())}


def run_episode(agent: Agent, env, episode=None, seed: int | None = None) -> dict:
    """Play one episode to its end; returns the final info (Habitat metrics)."""
    obs, info = env.reset(seed=seed, options=None if episode is None else {"episode": episode})
    agent.reset()
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(agent.act(obs)["action"])
        done = terminated or truncated
    return info


def evaluate(agent: Agent, env, episodes, seed: int | None = None) -> dict:
    """Mean Habitat metrics over ``episodes`` (habitat.Benchmark.local_evaluate) + env speed.

    steps_per_s counts env steps (motion + measures + render) against the wall time spent
    inside env.step only, so the agent's own thinking time and scene loading are excluded.
    """
    episodes = list(episodes)
    base = env.unwrapped
    base.reset_timers()
    rows = []
    for i, ep in enumerate(tqdm(episodes, desc="episodes", unit="ep", leave=False, disable=None)):
        info = run_episode(agent, env, ep, seed=None if seed is None else seed + i)
        rows.append([float(info[k]) for k in METRIC_KEYS])
    mean = np.mean(rows, axis=0) if rows else np.full(len(METRIC_KEYS), np.nan)
    out = {k: float(v) for k, v in zip(METRIC_KEYS, mean, strict=True)}
    out["success_rate"] = out.pop("success")
    out["episodes"] = len(rows)
    out.update(base.timing())
    return out
