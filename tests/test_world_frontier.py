"""The frontier expert: finds goals without knowing where they are, and says so by test."""

import numpy as np
import pytest

from edgenav.env.episodes import EpisodeDataset, generate_dataset
from edgenav.env.gym_env import EnvConfig, ObjectNavEnv


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("frontier")
    paths = generate_dataset(out, ("apartment",), {"test": 2}, 6, seed=21)
    return EpisodeDataset(paths["test"])


def play(env, episode, limit=500):
    obs, info = env.reset(options={"episode": episode})
    actions, modes = [], []
    done = False
    while not done and len(actions) < limit:
        actions.append(env.expert_action())
        modes.append(env._expert.expert.mode)
        obs, _, terminated, truncated, info = env.step(actions[-1])
        done = terminated or truncated
    return actions, modes, info


def test_frontier_expert_finds_most_goals(dataset):
    env = ObjectNavEnv(dataset, EnvConfig(expert="frontier"))
    results = [play(env, ep)[2] for ep in dataset.episodes]
    sr = np.mean([r["success"] for r in results])
    assert sr >= 0.75, f"frontier expert SR {sr:.2f} on {len(results)} episodes"


def test_exploration_does_not_read_the_goal_field(dataset):
    """Until a goal is seen, the actions are the same whatever the goal field says."""
    env = ObjectNavEnv(dataset, EnvConfig(expert="frontier"))
    episode = next(ep for ep in dataset.episodes if ep.info["geodesic_distance"] > 4)
    actions, modes, _ = play(env, episode)
    field = env.sim.field
    saved = field.distance.copy()
    try:
        field.distance[:] = np.random.default_rng(0).random(field.distance.shape) * 50
        scrambled, modes2, _ = play(env, episode)
    finally:
        field.distance[:] = saved
    explore = modes.index("approach") if "approach" in modes else len(modes)
    assert explore > 3 and scrambled[:explore] == actions[:explore]
    assert modes2[:explore] == ["explore"] * explore
