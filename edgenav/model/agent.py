"""The LAM as a Habitat agent: keeps the action history the prompt needs and logs exit depth.

``LAMAgent`` follows habitat's ``Agent`` protocol (``reset()``, ``act(obs) -> {"action": int}``)
for one env, and ``act_batch`` serves a gymnasium vector env (observations stacked on axis 0,
``reset(rows)`` when sub-envs autoreset). Every decision's exit layer is logged, so a run writes
its depth trace (one layer per line) for ``edgenav emulate --depth-trace``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from edgenav.env.scene import STOP
from edgenav.model.lam import HISTORY, NavLAM
from edgenav.model.policies import ExitPolicy, write_depth_trace


class LAMAgent:
    """``act_batch(obs, slots)`` is the ``runner.BatchAgent`` interface (slots = which envs the
    stacked observations come from; all of them by default). Observations that carry
    ``prev_actions`` (the runner's, the actions really executed) are used as they are;
    otherwise the agent keeps each slot's history of its own actions.

    ``sample``: draw the action from the deciding head's softmax (seeded) instead of its argmax.
    A deterministic reactive policy that turns in place sees the same views again and repeats
    them: argmax students here turned LEFT, RIGHT, LEFT... for whole episodes. Sampling breaks
    such cycles (Habitat-Web's imitation agents sample too)."""

    def __init__(
        self, lam: NavLAM, policy: ExitPolicy, num_envs: int = 1, sample: bool = True, seed=0
    ):
        self.lam, self.policy = lam, policy
        self.rng = np.random.default_rng(seed) if sample else None
        self.history = np.full((num_envs, HISTORY), -1, dtype=np.int64)  # -1 = no action yet
        self.exit_layers: list[int] = []

    def reset(self, slots: Iterable[int] | None = None) -> None:
        """Forget the history of ``slots`` (all envs by default): a new episode starts there."""
        self.history[slice(None) if slots is None else list(slots)] = -1

    def act_batch(self, observations: dict, slots: Sequence[int] | None = None):
        """(actions [n], {"exit_layer": [n], "entropy": [n, K + 1]}) for the given slots."""
        rows = np.arange(len(self.history)) if slots is None else np.asarray(slots)
        obs = dict(observations)
        obs.setdefault("prev_actions", self.history[rows])
        step = self.lam.act(obs, self.policy)
        actions = step.action.numpy() if self.rng is None else self._sample(step.logits)
        self.history[rows] = np.concatenate([self.history[rows, 1:], actions[:, None]], axis=1)
        self.exit_layers += step.exit_layer.tolist()
        return actions, {"exit_layer": step.exit_layer.numpy(), "entropy": step.entropies.numpy()}

    def _sample(self, logits) -> np.ndarray:
        """Moves drawn from the head's softmax over moves; STOP, which ends the episode for
        good, only where it is the head's first choice."""
        probs = logits.double().softmax(-1).numpy()
        probs[:, STOP] = 0.0
        probs /= probs.sum(1, keepdims=True)
        u = self.rng.random((len(probs), 1))
        drawn = np.minimum((probs.cumsum(1) < u).sum(1), probs.shape[1] - 1)
        return np.where(logits.argmax(-1).numpy() == STOP, STOP, drawn).astype(np.int64)

    def act(self, observations: dict) -> dict:
        """One env, unbatched Habitat observations (habitat's Agent protocol)."""
        batched = {k: np.asarray(v)[None] for k, v in observations.items()}
        actions, extras = self.act_batch(batched, [0])
        return {"action": int(actions[0]), "exit_layer": int(extras["exit_layer"][0])}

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
        keys = [k for k in ("rgb", "depth", "egomap", "objectgoal") if k in obs]
        rows.append({**{k: obs[k] for k in keys}, "prev_actions": np.array(history, np.int64)})
        action = int(env.unwrapped.expert_action())
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        history = [*history[1:], action]
        if terminated or truncated:
            obs, _ = env.reset()
            history = [-1] * HISTORY
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}, np.array(actions)
