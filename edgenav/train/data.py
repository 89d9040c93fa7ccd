"""Imitation data: the inputs the LAM saw and the expert's label, gathered by DAgger rollouts.

A sample is exactly what the policy is fed (``NavInput``: the uint8 resized frame, the uint8
egocentric map, the prompt ids) plus the expert's action in that state, so training sees the
bytes evaluation feeds. ~21 KB per sample at nano scale; the buffer grows in chunks.

DAgger (Ross, Gordon and Bagnell 2011): round i executes pi_i = beta_i pi* + (1 - beta_i) pi_hat
(per step), labels every visited state with the expert, aggregates and retrains. Round 0 is
behaviour cloning (beta = 1): the learner's states are then only reached from round 1 on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from edgenav.env.episodes import Episode, EpisodeDataset
from edgenav.env.gym_env import EnvConfig
from edgenav.env.runner import run_episodes
from edgenav.errors import EdgeNavError
from edgenav.model.agent import LAMAgent
from edgenav.model.lam import NavInput, NavLAM
from edgenav.model.policies import make_policy
from orin_emu.atomic import atomic_path

FIELDS = ("frame", "egomap", "ids", "label", "round", "inflection")


@dataclass
class ImitationBuffer:
    """Aggregated DAgger data (numpy arrays, one row per labelled state)."""

    frame: np.ndarray
    egomap: np.ndarray
    ids: np.ndarray
    label: np.ndarray
    round: np.ndarray
    inflection: np.ndarray  # bool: the expert's label differs from the last executed action

    @classmethod
    def empty(cls) -> ImitationBuffer:
        z = np.zeros
        return cls(z((0, 1, 1, 1), np.uint8), z((0, 1, 1, 1), np.uint8), z((0, 1), np.int64),
                   z(0, np.int64), z(0, np.int64), z(0, bool))  # fmt: skip

    def __len__(self) -> int:
        return len(self.label)

    def extend(self, parts: Sequence[ImitationBuffer]) -> ImitationBuffer:
        parts = [p for p in (self, *parts) if len(p)]
        if not parts:
            return self
        return ImitationBuffer(*(np.concatenate([getattr(p, f) for p in parts]) for f in FIELDS))

    def batch(self, rows: np.ndarray, flip: np.ndarray | None = None):
        """(inputs, labels) of ``rows``; rows where ``flip`` is True are mirrored left-right
        (frame and map columns reversed, LEFT and RIGHT swapped in the labels): the
        world and the task are symmetric, so this doubles the data for free."""
        frame, egomap = self.frame[rows], self.egomap[rows]
        ids, label = torch.from_numpy(self.ids[rows]), torch.from_numpy(self.label[rows])
        if flip is not None and flip.any():
            frame[flip] = frame[flip][:, :, ::-1]  # fancy indexing made copies: safe to edit
            egomap[flip] = egomap[flip][:, :, ::-1]
            f = torch.from_numpy(flip)
            label = torch.where(f & (label >= 2), 5 - label, label)  # LEFT 2 <-> RIGHT 3
        return NavInput(torch.from_numpy(frame), torch.from_numpy(egomap), ids), label

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, **{k: getattr(self, k) for k in FIELDS})
        return path

    @classmethod
    def load(cls, path: str | Path) -> ImitationBuffer:
        try:
            with np.load(path) as data:
                return cls(*(data[k] for k in FIELDS))
        except (OSError, KeyError, ValueError) as err:
            raise EdgeNavError(f"{path}: not a readable imitation buffer ({err})") from None


class _Recorder:
    """The runner's label hook: preprocess the live slots' observations, keep them + labels."""

    def __init__(self, lam: NavLAM, round_: int):
        self.lam, self.round = lam, round_
        self.parts: list[ImitationBuffer] = []

    def __call__(self, obs: dict, slots: list[int], expert: np.ndarray) -> None:
        inp = self.lam.preprocess(obs)
        n = len(expert)
        turn = expert != obs["prev_actions"][:, -1]
        self.parts.append(ImitationBuffer(inp.frame.numpy(), inp.egomap.numpy(), inp.ids.numpy(),
                                          expert.copy(), np.full(n, self.round), turn))  # fmt: skip

    def buffer(self) -> ImitationBuffer:
        return ImitationBuffer.empty().extend(self.parts)


def collect(
    lam: NavLAM,
    dataset: EpisodeDataset,
    episodes: Sequence[Episode],
    env_config: EnvConfig,
    beta: float,
    round_: int,
    num_envs: int = 32,
    seed: int = 0,
    workers: int = 2,
) -> tuple[ImitationBuffer, list]:
    """One DAgger round's data: (labelled states, episode records of the mixture policy).

    Envs (and the expert) step in ``workers`` processes while the learner acts here."""
    from edgenav.model.evaluate import ExpertBatchAgent, torch_threads

    recorder = _Recorder(lam, round_)
    learner = LAMAgent(lam.eval(), make_policy("none"), num_envs, seed=seed) if beta < 1 else None
    agent = learner or ExpertBatchAgent()  # beta = 1: the learner is not run
    with torch.no_grad(), torch_threads(1 if workers else torch.get_num_threads()):
        records = run_episodes(dataset, episodes, agent, num_envs, env_config, label=recorder,
                               beta=beta, seed=seed, workers=workers,
                               desc=f"dagger round {round_}")  # fmt: skip
    return recorder.buffer(), records
