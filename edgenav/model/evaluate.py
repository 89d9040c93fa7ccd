"""Evaluation: a variant (or the oracle / random floor and ceiling) on benchmark episodes.

Every agent runs through ``runner.run_episodes`` on the same seeded episode list, so variants
are compared on the same episodes. The summary carries Habitat's SR, SPL and SoftSPL, the
exit ratio (fraction of steps that left before the final layer) and mean exit layer, each with
a 95% interval and n; per-step logs keep the action, the exit layer, every head's entropy and
the state the step was taken in, for the depth trace and the where-do-exits-happen table.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from edgenav.env.benchmark import DEFAULT_FAMILY, load_benchmark
from edgenav.env.egomap import EgoMapConfig
from edgenav.env.episodes import Episode, EpisodeDataset
from edgenav.env.gym_env import EnvConfig
from edgenav.env.runner import EpisodeRecord, run_episodes
from edgenav.env.scene import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from edgenav.errors import EdgeNavError
from edgenav.model.agent import LAMAgent
from edgenav.stats import bootstrap, wilson
from orin_emu.atomic import atomic_write
from orin_emu.registry import Registry

NEAR_GOAL_M = 1.5  # "near the goal": within 1.5 m geodesic of a view point (success is 0.1 m)
NEAR_OBSTACLE_M = 0.25  # clearance to the navigable edge below which a step is "near obstacles"


class RandomBatchAgent:
    """habitat-challenge's random agent, batched: uniform over the four actions (seeded)."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self, slots=None) -> None:
        pass

    def act_batch(self, obs, slots=None):
        return self.rng.integers(0, 4, len(obs["objectgoal"])), {}


class ExpertBatchAgent:
    """Placeholder actions the runner replaces with the env's expert (``beta = 1``)."""

    def reset(self, slots=None) -> None:
        pass

    def act_batch(self, obs, slots=None):
        return np.zeros(len(obs["objectgoal"]), np.int64), {}


@dataclass
class EvalResult:
    agent: str
    records: list[EpisodeRecord]
    num_layers: int | None  # None: the agent has no exits
    seconds: float
    config: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(sum(len(r.steps.get("action", [])) for r in self.records))

    def summary(self, seed: int = 0) -> dict:
        m = {k: [r.metrics[k] for r in self.records] for k in ("success", "spl", "soft_spl")}
        est = {
            "success_rate": wilson(m["success"]),
            "spl": bootstrap(m["spl"], seed),
            "soft_spl": bootstrap(m["soft_spl"], seed + 1),
        }
        if self.num_layers is not None:
            layers = [np.asarray(r.steps["exit_layer"], np.float64) for r in self.records]
            early = [float((x < self.num_layers).sum()) for x in layers]
            counts = [float(len(x)) for x in layers]
            ratio = [e / c if c else 0.0 for e, c in zip(early, counts, strict=True)]
            mean_layer = [float(x.mean()) if len(x) else 0.0 for x in layers]
            est["exit_ratio"] = bootstrap(ratio, seed + 2, weights=counts)
            est["mean_exit_layer"] = bootstrap(mean_layer, seed + 3, weights=counts)
        out = {"agent": self.agent, "episodes": len(self.records), "steps": self.steps}
        out.update({k: round(v.mean, 6) for k, v in est.items()})
        out["ci95"] = {k: [round(v.low, 6), round(v.high, 6)] for k, v in est.items()}
        out["steps_per_s"] = round(self.steps / self.seconds, 1) if self.seconds else None
        return {**out, **self.config}


def choose_episodes(dataset: EpisodeDataset, n: int, seed: int) -> list[Episode]:
    """The first ``n`` of a seeded permutation: the same episodes for every agent."""
    if n < 1:
        raise EdgeNavError(f"--episodes {n}: must be >= 1")
    if n > len(dataset.episodes):
        raise EdgeNavError(f"--episodes {n}: {dataset.path} has {len(dataset.episodes)} episodes")
    order = np.random.default_rng(seed).permutation(len(dataset.episodes))
    return [dataset.episodes[i] for i in order[:n]]


@dataclass(frozen=True)
class AgentKind:
    """Who acts in an evaluation: the batch agent built for it, and the share ``beta`` of the
    env expert's actions the runner executes instead (1: the expert drives, through the same
    runner, so ceilings and floors are measured exactly like the model)."""

    name: str
    help: str
    make: Callable[..., object]  # (lam, policy, num_envs, seed) -> runner.BatchAgent
    beta: float = 0.0
    expert: str = "geodesic"  # the env's expert (env.gym_env.EXPERTS)
    needs_model: bool = False


AGENT_KINDS: Registry[AgentKind] = Registry("agent")
for _kind in (
    AgentKind(
        "lam",
        "the LAM variant",
        lambda lam, policy, n, seed: LAMAgent(lam, policy, n, seed=seed),
        needs_model=True,
    ),
    AgentKind(
        "oracle", "greedy geodesic expert: the ceiling", lambda *_: ExpertBatchAgent(), beta=1.0
    ),
    AgentKind(
        "frontier",
        "the non-privileged expert the LAM imitates",
        lambda *_: ExpertBatchAgent(),
        beta=1.0,
        expert="frontier",
    ),
    AgentKind(
        "random",
        "uniform over the four actions: the floor",
        lambda lam, policy, n, seed: RandomBatchAgent(seed),
    ),
):
    AGENT_KINDS.register(_kind)


def env_config(expert: str = "geodesic") -> EnvConfig:
    """The env every LAM runs in: Habitat's sensors + the egocentric map."""
    return EnvConfig(egomap=EgoMapConfig(), expert=expert)


def evaluate(
    agent: str,
    episodes: Sequence[Episode],
    dataset: EpisodeDataset,
    *,
    lam=None,
    policy=None,
    num_envs: int = 32,
    seed: int = 0,
    workers: int = 2,
    desc: str | None = None,
) -> EvalResult:
    """``agent``: an ``AGENT_KINDS`` name ("lam" needs ``lam`` and ``policy``).

    ``workers`` env processes step one group of slots while the model acts for another (the
    default 2 keeps both cores busy: one torch thread here, one env process at a time)."""
    kind = AGENT_KINDS.get(agent)
    if kind.needs_model and (lam is None or policy is None):
        raise EdgeNavError(f"agent {agent!r} needs a model and an exit policy")
    batch_agent = kind.make(lam, policy, num_envs, seed)
    num_layers = lam.num_layers if kind.needs_model else None
    t0 = time.perf_counter()
    with torch.no_grad(), torch_threads(1 if workers else torch.get_num_threads()):
        records = run_episodes(dataset, episodes, batch_agent, num_envs, env_config(kind.expert),
                               beta=kind.beta, seed=seed, workers=workers,
                               desc=desc or agent)  # fmt: skip
    return EvalResult(agent, records, num_layers, time.perf_counter() - t0)


@contextmanager
def torch_threads(n: int):
    """Run with ``n`` intra-op threads, then restore the caller's setting."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def step_context(action: int, distance: float, clearance: float) -> str:
    """Where a step was taken, for the exit breakdown (first matching class wins)."""
    if action == STOP or distance < NEAR_GOAL_M:
        return "near goal"
    if action in (TURN_LEFT, TURN_RIGHT):
        return "turn"
    if clearance < NEAR_OBSTACLE_M:
        return "forward, near obstacles"
    return "forward, open space" if action == MOVE_FORWARD else "other"


def exit_breakdown(result: EvalResult) -> list[dict]:
    """Per step context: steps, exit ratio, mean exit layer (pooled over episodes)."""
    rows: dict[str, list[int]] = {}
    for r in result.records:
        s = r.steps
        for a, layer, d, c in zip(s["action"], s["exit_layer"], s["distance_to_goal"],
                                  s["clearance"], strict=True):  # fmt: skip
            rows.setdefault(step_context(a, d, c), []).append(layer)
    out = []
    for ctx in ("forward, open space", "forward, near obstacles", "turn", "near goal"):
        layers = np.asarray(rows.get(ctx, []), np.float64)
        n = len(layers)
        out.append({
            "context": ctx, "steps": n,
            "exit_ratio": float((layers < result.num_layers).mean()) if n else math.nan,
            "mean_exit_layer": float(layers.mean()) if n else math.nan,
        })  # fmt: skip
    return out


def write_outputs(result: EvalResult, out_dir: str | Path, summary: dict) -> list[Path]:
    """episodes.csv, steps.csv, depth_trace.txt (LAM only) and summary.json, atomically."""
    import json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [_write_csv(out / "episodes.csv", _episode_rows(result))]
    written.append(_write_csv(out / "steps.csv", _step_rows(result)))
    if result.num_layers is not None:
        layers = [x for r in result.records for x in r.steps["exit_layer"]]
        written.append(atomic_write(out / "depth_trace.txt", "".join(f"{v}\n" for v in layers)))
    text = json.dumps(summary, indent=2, sort_keys=True) + "\n"
    written.append(atomic_write(out / "summary.json", text))
    return written


def _episode_rows(result: EvalResult) -> list[dict]:
    rows = []
    for r in result.records:
        ep = r.episode
        row = {"episode_id": ep.episode_id, "scene_id": ep.scene_id,
               "category": ep.object_category, **r.metrics}  # fmt: skip
        if result.num_layers is not None:
            layers = np.asarray(r.steps["exit_layer"])
            row["exit_ratio"] = float((layers < result.num_layers).mean()) if len(layers) else 0
            row["mean_exit_layer"] = float(layers.mean()) if len(layers) else 0
        rows.append(row)
    return rows


def _step_rows(result: EvalResult) -> list[dict]:
    rows = []
    for r in result.records:
        s = r.steps
        for t in range(len(s["action"])):
            row = {"episode_id": r.episode.episode_id, "t": t, "action": s["action"][t],
                   "distance_to_goal": round(s["distance_to_goal"][t], 4),
                   "clearance": round(s["clearance"][t], 4)}  # fmt: skip
            if "exit_layer" in s:
                row["exit_layer"] = s["exit_layer"][t]
                for k, h in enumerate(s["entropy"][t]):
                    row[f"entropy_{k}"] = "" if math.isnan(h) else round(h, 5)
            rows.append(row)
    return rows


def _write_csv(path: Path, rows: list[dict]) -> Path:
    import io

    buf = io.StringIO()
    fields = list(rows[0]) if rows else []
    writer = csv.DictWriter(buf, fields)
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write(path, buf.getvalue())


__all__ = ["DEFAULT_FAMILY", "evaluate", "exit_breakdown", "load_benchmark", "choose_episodes"]
