"""A worker's navigation: one ``EvalUnit`` -> its per-episode and per-step tables.

The model of each (folder, variant) is built once per process (GPTQ and INT8 calibrate at
build) and reused by every unit that process runs. Each unit runs with one torch thread and
the spec's ``chunk`` env slots whatever the process, so its numbers are the same in every executor.
"""

from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache

import numpy as np
import pandas as pd

from edgenav.errors import EdgeNavError
from edgenav.profile.spec import EvalSpec, EvalUnit, dataset_size

EPISODE_COLUMNS = ("success", "spl", "soft_spl", "distance_to_goal")


@contextmanager
def one_thread():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@lru_cache(maxsize=8)
def model_of(checkpoint: str, variant: str):
    from edgenav.model.trained import TrainedLAM

    with one_thread():
        return TrainedLAM.open(checkpoint).model(variant)


class ExitsAllowed:
    """An exit policy restricted to some of the trained heads (the exit-layer study)."""

    def __init__(self, policy, allowed_heads: set[int]):
        self.policy, self.allowed = policy, allowed_heads
        self.name = f"{policy.name}@{sorted(allowed_heads)}"

    def exit_mask(self, k, logits, prev_logits):
        return self.policy.exit_mask(k, logits, prev_logits) & (k in self.allowed)


def policy_for(spec: EvalSpec, exit_layers: tuple[int, ...]):
    """The variant's calibrated policy, with ``spec``'s tau and exit-layer overrides."""
    from edgenav.model.trained import TrainedLAM

    policy = TrainedLAM.open(spec.checkpoint).policy(spec.variant, spec.tau)
    if spec.exits is None:
        return policy
    unknown = sorted(set(spec.exits) - set(exit_layers))
    if unknown:
        raise EdgeNavError(f"exit layers {unknown}: the trained heads are at {list(exit_layers)}")
    return ExitsAllowed(policy, {exit_layers.index(x) for x in spec.exits})


def episodes_of(spec: EvalSpec, seed: int):
    """(dataset, the seeded list of ``spec.episodes`` episodes): the same for every variant."""
    from edgenav.env.benchmark import load_benchmark
    from edgenav.model.evaluate import choose_episodes

    dataset = load_benchmark(spec.split, spec.family, seed, dataset_size(spec.split, spec.episodes))
    return dataset, choose_episodes(dataset, spec.episodes, seed)


def run_eval_unit(unit: EvalUnit) -> dict[str, pd.DataFrame]:
    """Play the unit's episodes; ``{"episodes": one row each, "steps": one row per step}``."""
    from edgenav.model.evaluate import evaluate

    spec = unit.spec
    dataset, episodes = episodes_of(spec, unit.seed)
    start, stop = unit.span
    lam = model_of(spec.checkpoint, spec.variant)
    policy = policy_for(spec, tuple(lam.exit_layers))
    with one_thread():
        result = evaluate(
            "lam",
            episodes[start:stop],
            dataset,
            lam=lam,
            policy=policy,
            num_envs=spec.chunk,
            seed=unit.seed,
            workers=0,  # a unit is one process: the pool or cluster is the parallelism
            desc=spec.variant,
        )
    return tables(result.records, unit.seed, start, lam.num_layers)


def tables(records, seed: int, first: int, num_layers: int) -> dict[str, pd.DataFrame]:
    """Episode and step tables of played records (``first``: index of the first in the list)."""
    episodes, steps = [], []
    for i, r in enumerate(records):
        ep = r.episode
        layers = np.asarray(r.steps["exit_layer"], np.int64)
        episodes.append(
            {
                "seed": seed,
                "index": first + i,
                "episode_id": ep.episode_id,
                "scene_id": ep.scene_id,
                "category": ep.object_category,
                **{k: float(r.metrics[k]) for k in EPISODE_COLUMNS},
                "steps": len(layers),
                "exit_ratio": float((layers < num_layers).mean()),
                "mean_exit_layer": float(layers.mean()),
            }
        )
        entropy = np.asarray(r.steps["entropy"], np.float32)
        step = pd.DataFrame(
            {
                "seed": seed,
                "index": first + i,
                "t": np.arange(len(layers)),
                "action": np.asarray(r.steps["action"], np.int8),
                "exit_layer": layers.astype(np.int16),
                "distance_to_goal": np.asarray(r.steps["distance_to_goal"], np.float32),
                "clearance": np.asarray(r.steps["clearance"], np.float32),
            }
        )
        for k in range(entropy.shape[1]):
            step[f"entropy_{k}"] = entropy[:, k]
        steps.append(step)
    return {"episodes": pd.DataFrame(episodes), "steps": pd.concat(steps, ignore_index=True)}
