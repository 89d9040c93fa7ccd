"""Batched episodes: N env slots play a fixed list of episodes, one batched agent call a step.

Why not gymnasium's vector env: evaluation must play *each listed episode exactly once* (so
every variant sees the same episodes and comparisons are paired), and a vector env's autoreset
draws the next episode itself. Here a slot that finishes takes the next episode of the list;
the agent is told which slots restarted. Results come back in list order, so the order of
completion (which depends on episode lengths) never shows in the output.

``BatchAgent.act_batch(obs, slots)`` gets the stacked observations of the live slots and returns
their actions plus optional per-step arrays (exit layer, entropies, ...). The observations
carry ``prev_actions`` [n, history]: the actions last *executed* in each slot (oldest first,
-1 before the episode's first), which under DAgger mixing are not always the agent's own.
An optional ``label`` callback (DAgger) sees each step's observations with the expert's
actions (and ``observe`` the observations alone), and
``beta`` mixes expert actions into what is executed (DAgger's pi_i = beta pi* + (1 - beta) pi).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from tqdm import tqdm

from edgenav.env.episodes import Episode, EpisodeDataset
from edgenav.env.gym_env import INFO_KEYS, EnvConfig, ObjectNavEnv
from edgenav.errors import EdgeNavError


class BatchAgent(Protocol):
    def reset(self, slots: Sequence[int] | None = None) -> None:
        """New episodes start in ``slots``: forget their memory."""

    def act_batch(
        self, obs: dict[str, np.ndarray], slots: Sequence[int] | None = None
    ) -> tuple[np.ndarray, dict]:
        """Actions [n] for the live ``slots`` (obs stacked in that order) + per-step arrays."""


@dataclass
class EpisodeRecord:
    """One played episode: Habitat metrics and, per step, what the agent logged."""

    episode: Episode
    metrics: dict[str, float]
    steps: dict[str, list] = field(default_factory=dict)


StepHook = Callable[[dict[str, np.ndarray], list[int], np.ndarray], None]


def stack(observations: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([o[k] for o in observations]) for k in observations[0]}


def run_episodes(
    dataset: EpisodeDataset,
    episodes: Sequence[Episode],
    agent: BatchAgent,
    num_envs: int = 16,
    config: EnvConfig | None = None,
    *,
    label: StepHook | None = None,
    observe: Callable[[dict[str, np.ndarray], list[int]], None] | None = None,
    beta: float = 0.0,
    seed: int = 0,
    history: int = 4,
    desc: str = "episodes",
) -> list[EpisodeRecord]:
    """Play every episode once; returns their records in the order given."""
    if num_envs < 1:
        raise EdgeNavError(f"num_envs={num_envs} must be >= 1")
    if not 0.0 <= beta <= 1.0:
        raise EdgeNavError(f"beta={beta} must be in [0, 1]")
    queue = list(enumerate(episodes))
    n = min(num_envs, len(queue))
    casters: dict = {}
    envs = [ObjectNavEnv(dataset, config, casters=casters) for _ in range(n)]
    rng = np.random.default_rng(seed)
    records: list[EpisodeRecord | None] = [None] * len(queue)
    slot_job: list[int | None] = [None] * n
    obs: list[dict | None] = [None] * n
    state: list[dict | None] = [None] * n  # info of the state each slot's next action is taken in
    logs: list[dict] = [{} for _ in range(n)]
    prev = np.full((n, history), -1, np.int64)
    bar = tqdm(total=len(queue), desc=desc, unit="ep", disable=None, leave=False)

    def start(slots: list[int]) -> None:
        slots = slots[: len(queue)]
        for s in slots:
            job, ep = queue.pop(0)
            slot_job[s], logs[s] = job, {}
            obs[s], state[s] = envs[s].reset(options={"episode": ep})
            prev[s] = -1
        agent.reset(slots)

    start([s for s in range(n)])
    while any(j is not None for j in slot_job):
        live = [s for s in range(n) if slot_job[s] is not None]
        batch = stack([obs[s] for s in live])
        batch["prev_actions"] = prev[live]
        actions, extras = agent.act_batch(batch, live)
        actions = np.asarray(actions, np.int64)
        if observe is not None:
            observe(batch, live)
        if label is not None or beta > 0:
            expert = np.array([envs[s].expert_action() for s in live], np.int64)
            if label is not None:
                label(batch, live, expert)
            if beta > 0:
                actions = np.where(rng.random(len(live)) < beta, expert, actions)
        finished = []
        for i, s in enumerate(live):
            log = logs[s]
            log.setdefault("action", []).append(int(actions[i]))
            for key, values in extras.items():
                log.setdefault(key, []).append(np.asarray(values[i]).tolist())
            for key in STEP_INFO:  # the state the action was chosen in
                log.setdefault(key, []).append(float(state[s][key]))
            obs[s], _, terminated, truncated, info = envs[s].step(int(actions[i]))
            state[s] = info
            prev[s] = np.roll(prev[s], -1)
            prev[s, -1] = actions[i]
            if terminated or truncated:
                job = slot_job[s]
                metrics = {k: float(info[k]) for k in INFO_KEYS}
                records[job] = EpisodeRecord(episodes[job], metrics, log)
                slot_job[s] = None
                bar.update(1)
                finished.append(s)
        if finished:
            start(finished)
    bar.close()
    return records  # type: ignore[return-value]


STEP_INFO = ("distance_to_goal", "clearance")  # logged per step: the state the action met
