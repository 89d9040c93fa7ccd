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

import multiprocessing as mp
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


class LocalEnvs:
    """Env slots in this process (sharing raycasters). ``reset``/``step`` return, per slot, the
    observation, done flag, info and - when ``labels`` - the expert's action in the new state."""

    def __init__(self, dataset: EpisodeDataset, config: EnvConfig | None, slots: list[int]):
        casters: dict = {}
        self.envs = {s: ObjectNavEnv(dataset, config, casters=casters) for s in slots}
        self.labels = False

    def reset(self, jobs: list[tuple[int, Episode]]) -> list[tuple]:
        out = []
        for s, ep in jobs:
            obs, info = self.envs[s].reset(options={"episode": ep})
            out.append((self._send(obs), False, info, self._expert(s)))
        return out

    def step(self, moves: list[tuple[int, int]]) -> list[tuple]:
        out = []
        for s, a in moves:
            obs, _, terminated, truncated, info = self.envs[s].step(a)
            done = terminated or truncated
            out.append((self._send(obs), done, info, None if done else self._expert(s)))
        return out

    def _expert(self, slot: int) -> int | None:
        return int(self.envs[slot].expert_action()) if self.labels else None

    @staticmethod
    def _send(obs: dict) -> dict:
        return {k: v for k, v in obs.items() if k not in UNUSED_KEYS}

    # the command interface a worker process serves
    def __call__(self, cmd: str, arg):
        if cmd == "labels":
            self.labels = bool(arg)
            return None
        return getattr(self, cmd)(arg)


def _serve(conn, dataset, config, slots) -> None:
    envs = LocalEnvs(dataset, config, slots)
    while True:
        cmd, arg = conn.recv()
        if cmd == "close":
            conn.close()
            return
        try:
            conn.send(("ok", envs(cmd, arg)))
        except Exception as err:  # noqa: BLE001 - relayed to the parent, which raises it
            conn.send(("error", err))


class WorkerEnvs:
    """The same interface in a worker process: ``send`` a command now, ``recv`` its reply
    later, so the parent runs the model for one group while a worker steps another."""

    def __init__(self, dataset: EpisodeDataset, config: EnvConfig | None, slots: list[int]):
        ctx = mp.get_context("fork")  # the dataset and loaded scenes are inherited, not sent
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, dataset, config, slots), daemon=True)
        self.proc.start()
        child.close()

    def send(self, cmd: str, arg) -> None:
        self.conn.send((cmd, arg))

    def recv(self):
        status, value = self.conn.recv()
        if status == "error":
            raise value
        return value

    def __call__(self, cmd: str, arg):
        self.send(cmd, arg)
        return self.recv()

    def close(self) -> None:
        self.conn.send(("close", None))
        self.proc.join(timeout=10)


UNUSED_KEYS = frozenset({"semantic"})  # the agent never sees it; 77 KB a step not to ship


@dataclass
class _Slot:
    job: int | None = None
    obs: dict | None = None
    state: dict | None = None
    expert: int | None = None
    log: dict = field(default_factory=dict)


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
    workers: int = 0,
    desc: str = "episodes",
) -> list[EpisodeRecord]:
    """Play every episode once; returns their records in the order given.

    ``workers`` > 0 steps the envs in that many processes, each owning a fixed group of slots;
    the agent acts for one group while the others step (on 2 cores: the model on one, the
    envs on the other). Groups are visited in a fixed order, so results depend on ``num_envs``
    and ``workers`` but never on timing."""
    if num_envs < 1:
        raise EdgeNavError(f"num_envs={num_envs} must be >= 1")
    if not 0.0 <= beta <= 1.0:
        raise EdgeNavError(f"beta={beta} must be in [0, 1]")
    if workers < 0:
        raise EdgeNavError(f"workers={workers} must be >= 0")
    queue = list(enumerate(episodes))
    n = min(num_envs, len(queue))
    groups = [list(range(g, n, max(1, workers))) for g in range(max(1, workers))]
    groups = [g for g in groups if g]
    make = WorkerEnvs if workers else LocalEnvs
    pools = [make(dataset, config, g) for g in groups]
    try:
        return _play(queue, groups, pools, agent, label, observe, beta, seed, history, desc)
    finally:
        for pool in pools:
            if isinstance(pool, WorkerEnvs):
                pool.close()


def _play(queue, groups, pools, agent, label, observe, beta, seed, history, desc):
    episodes = [ep for _, ep in queue]
    n = sum(len(g) for g in groups)
    slots = [_Slot() for _ in range(n)]
    prev = np.full((n, history), -1, np.int64)
    rng = np.random.default_rng(seed)
    records: list[EpisodeRecord | None] = [None] * len(queue)
    want = label is not None or beta > 0
    bar = tqdm(total=len(queue), desc=desc, unit="ep", disable=None, leave=False)

    def start(pool, free: list[int]) -> None:
        jobs = []
        for s in free[: len(queue)]:
            job, ep = queue.pop(0)
            slots[s] = _Slot(job=job)
            prev[s] = -1
            jobs.append((s, ep))
        if jobs:
            for (s, _), reply in zip(jobs, pool("reset", jobs), strict=True):
                slots[s].obs, _, slots[s].state, slots[s].expert = reply
            agent.reset([s for s, _ in jobs])

    def finish(pool, moves, replies) -> None:
        free = []
        for (s, a), (obs, done, info, expert) in zip(moves, replies, strict=True):
            slot = slots[s]
            prev[s] = np.roll(prev[s], -1)
            prev[s, -1] = a
            if done:
                metrics = {k: float(info[k]) for k in INFO_KEYS}
                records[slot.job] = EpisodeRecord(episodes[slot.job], metrics, slot.log)
                slots[s] = _Slot()
                bar.update(1)
                free.append(s)
            else:
                slot.obs, slot.state, slot.expert = obs, info, expert
        start(pool, free)

    for pool, group in zip(pools, groups, strict=True):
        pool("labels", want)
        start(pool, group)
    pending: list = [None] * len(pools)
    while any(s.job is not None for s in slots) or any(p is not None for p in pending):
        for g, (pool, group) in enumerate(zip(pools, groups, strict=True)):
            if pending[g] is not None:  # a worker's step, sent last round, has landed
                moves, pending[g] = pending[g], None
                finish(pool, moves, pool.recv())
            live = [s for s in group if slots[s].job is not None]
            if not live:
                continue
            actions = _decide(agent, slots, live, prev, label, observe, beta, rng)
            moves = list(zip(live, actions.tolist(), strict=True))
            if isinstance(pool, WorkerEnvs):
                pool.send("step", moves)
                pending[g] = moves
            else:
                finish(pool, moves, pool.step(moves))
    bar.close()
    return records


def _decide(agent, slots, live, prev, label, observe, beta, rng) -> np.ndarray:
    """The agent's (and under DAgger mixing, the expert's) actions for the live slots, logged."""
    batch = stack([slots[s].obs for s in live])
    batch["prev_actions"] = prev[live]
    actions, extras = agent.act_batch(batch, live)
    actions = np.asarray(actions, np.int64)
    if observe is not None:
        observe(batch, live)
    if label is not None or beta > 0:
        expert = np.array([slots[s].expert for s in live], np.int64)
        if label is not None:
            label(batch, live, expert)
        if beta > 0:
            actions = np.where(rng.random(len(live)) < beta, expert, actions)
    for i, s in enumerate(live):
        log = slots[s].log
        log.setdefault("action", []).append(int(actions[i]))
        for key, values in extras.items():
            log.setdefault(key, []).append(np.asarray(values[i]).tolist())
        for key in STEP_INFO:  # the state the action was chosen in
            log.setdefault(key, []).append(float(slots[s].state[key]))
    return actions


STEP_INFO = ("distance_to_goal", "clearance")  # logged per step: the state the action met
