"""The LAM as a Habitat agent: keeps the action history the prompt needs and logs exit depth.

``LAMAgent`` follows habitat's ``Agent`` protocol (``reset()``, ``act(obs) -> {"action": int}``)
for one env, and ``act_batch`` serves a gymnasium vector env (observations stacked on axis 0,
``reset(rows)`` when sub-envs autoreset). Every decision's exit layer is logged, so a run writes
its depth trace (one layer per line) for ``edgenav emulate --depth-trace``.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from edgenav.model.lam import HISTORY, NavLAM
from edgenav.model.policies import ExitPolicy, PolicyStep, write_depth_trace


class LAMAgent:
    def __init__(self, lam: NavLAM, policy: ExitPolicy, num_envs: int = 1):
        self.lam, self.policy = lam, policy
        self.history = np.full((num_envs, HISTORY), -1, dtype=np.int64)  # -1 = no action yet
        self.exit_layers: list[int] = []
        self.entropies: list[np.ndarray] = []

    def reset(self, rows: Iterable[int] | None = None) -> None:
        """Forget the history of ``rows`` (all envs by default): a new episode starts there."""
        self.history[slice(None) if rows is None else list(rows)] = -1

    def act_batch(self, observations: dict) -> PolicyStep:
        obs = {**observations, "prev_actions": self.history}
        step = self.lam.act(obs, self.policy)
        actions = step.action.numpy()
        self.history = np.concatenate([self.history[:, 1:], actions[:, None]], axis=1)
        self.exit_layers += step.exit_layer.tolist()
        self.entropies.append(step.entropies.numpy())
        return step

    def act(self, observations: dict) -> dict:
        """One env, unbatched Habitat observations."""
        batched = {k: np.asarray(v)[None] for k, v in observations.items()}
        step = self.act_batch(batched)
        return {"action": int(step.action[0]), "exit_layer": int(step.exit_layer[0])}

    def write_depth_trace(self, path: str | Path) -> Path:
        return write_depth_trace(path, self.exit_layers)


def expert_observations(env, steps: int, seed: int = 0) -> tuple[dict, np.ndarray]:
    """``steps`` observations along the greedy geodesic expert's trajectories in ``env``, with
    the expert's own action history as ``prev_actions``; returns (batched obs, expert actions).

    Realistic frames for quantization calibration (and imitation labels for training).
    """
    obs, _ = env.reset(seed=seed)
    history = [-1] * HISTORY
    rows, actions = [], []
    for _ in range(steps):
        rows.append({"rgb": obs["rgb"], "depth": obs["depth"], "objectgoal": obs["objectgoal"],
                     "prev_actions": np.array(history, dtype=np.int64)})  # fmt: skip
        action = int(env.unwrapped.expert_action())
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        history = [*history[1:], action]
        if terminated or truncated:
            obs, _ = env.reset()
            history = [-1] * HISTORY
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}, np.array(actions)
