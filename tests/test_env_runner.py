"""Batched episodes: each listed episode exactly once, in order; DAgger hooks and mixing."""

import numpy as np
import pytest

from edgenav.env.episodes import EpisodeDataset, generate_dataset
from edgenav.env.gym_env import EnvConfig
from edgenav.env.runner import run_episodes
from edgenav.env.scene import MOVE_FORWARD, STOP, TURN_LEFT
from edgenav.errors import EdgeNavError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("runner")
    paths = generate_dataset(out, ("apartment",), {"test": 1}, 7, seed=8)
    return EpisodeDataset(paths["test"])


class Scripted:
    """Turns left k times then stops, k = 1 + slot-specific; records what it was shown."""

    def __init__(self):
        self.t, self.seen, self.resets = {}, [], []

    def reset(self, slots=None):
        self.resets.append(list(slots))
        for s in slots:
            self.t[s] = 0

    def act_batch(self, obs, slots=None):
        self.seen.append(obs["prev_actions"].copy())
        out = []
        for s in slots:
            self.t[s] += 1
            out.append(STOP if self.t[s] > 2 + s % 2 else TURN_LEFT)
        return np.array(out), {"tick": np.array([self.t[s] for s in slots])}


def test_every_episode_once_in_order_with_per_step_logs(dataset):
    episodes = dataset.episodes
    records = run_episodes(dataset, episodes, Scripted(), num_envs=3, config=EnvConfig())
    assert [r.episode.episode_id for r in records] == [e.episode_id for e in episodes]
    for r in records:
        n = int(r.metrics["steps"])
        assert r.steps["action"][-1] == STOP and len(r.steps["action"]) == n
        assert r.steps["tick"] == list(range(1, n + 1))
        assert len(r.steps["distance_to_goal"]) == n


def test_prev_actions_are_what_was_executed_and_labels_are_the_experts(dataset):
    agent, labels = Scripted(), []
    run_episodes(dataset, dataset.episodes[:2], agent, num_envs=2, config=EnvConfig(),
                 beta=1.0, label=lambda obs, slots, exp: labels.append(exp.copy()))  # fmt: skip
    assert agent.seen[0].tolist() == [[-1] * 4, [-1] * 4]
    executed = labels[0]  # beta = 1: the expert's actions were executed
    assert agent.seen[1][:, -1].tolist() == executed.tolist()
    assert all(set(x.tolist()) <= {STOP, MOVE_FORWARD, TURN_LEFT, 3} for x in labels)


def test_bad_arguments(dataset):
    with pytest.raises(EdgeNavError, match="num_envs"):
        run_episodes(dataset, dataset.episodes, Scripted(), num_envs=0)
    with pytest.raises(EdgeNavError, match="beta"):
        run_episodes(dataset, dataset.episodes, Scripted(), beta=1.5)


def test_worker_processes_play_the_same_episodes_to_the_same_metrics(dataset):
    """Env stepping in 2 worker processes: each episode once, in order, numbers unchanged."""
    from edgenav.model.evaluate import ExpertBatchAgent

    def play(workers):
        recs = run_episodes(dataset, dataset.episodes, ExpertBatchAgent(), num_envs=4,
                            config=EnvConfig(), beta=1.0, workers=workers)  # fmt: skip
        return [(r.episode.episode_id, r.metrics, r.steps["action"]) for r in recs]

    local = play(0)
    assert play(2) == local and len(local) == len(dataset.episodes)
