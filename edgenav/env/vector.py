"""N ObjectNav environments stepped together (gymnasium's vector API).

``make_vector_env`` builds a ``gymnasium.vector.SyncVectorEnv`` whose sub-envs share one
``EpisodeDataset``, so every scene, goal field and raycaster table is loaded once per process,
not once per env. Observations come back stacked along a leading batch axis with the same
keys and dtypes as the single env; episodes autoreset as gymnasium's vector envs do.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym

from edgenav.env.episodes import EpisodeDataset
from edgenav.env.gym_env import EnvConfig, ObjectNavEnv
from edgenav.errors import EdgeNavError


def make_vector_env(
    dataset: EpisodeDataset | str | Path, num_envs: int, config: EnvConfig | None = None
) -> gym.vector.SyncVectorEnv:
    """``num_envs`` ObjectNavEnvs over one shared dataset; seed them with ``reset(seed=...)``."""
    if num_envs < 1:
        raise EdgeNavError(f"num_envs={num_envs} must be >= 1")
    shared = dataset if isinstance(dataset, EpisodeDataset) else EpisodeDataset(dataset)
    config = config or EnvConfig()
    casters: dict = {}  # one raycaster per scene for all sub-envs (same camera config)
    envs = [ObjectNavEnv(shared, config, casters=casters) for _ in range(num_envs)]
    return gym.vector.SyncVectorEnv([lambda e=e: e for e in envs])
