"""Choosing the exit thresholds on the val split (never on test).

tau (EdgeNav-QE's entropy gate) is swept closed-loop: each candidate runs the same val episodes
and is scored by

    saved(tau) = 1 - mean decoder layers per step / L        (the latency it saves)
    kept(tau)  = min(1, SR(tau) / SR(full depth))             (the success it keeps)
    score(tau) = F_beta(saved, kept) with beta = 2
               = 5 * saved * kept / (4 * saved + kept)

the paper's "F1 between latency saved and success kept", with success weighted twice as much
as latency (beta = 2): a point of SR is worth more than a point of compute, because the
project's targets allow 2 SR points of loss and ask for >= 40% exits. The highest score wins;
ties go to the smaller tau (more conservative).

DeeR-VLA's static thresholds are then set for the *same mean compute* as the chosen tau
(layers per step on the same val episodes), greedily on the INT8 model's own head logits along
its val trajectories (``policies.calibrate_static``), so the two exit rules are compared at
equal cost.

Each exit variant's exit mix (how often a step leaves at each exit layer) is then measured with
its calibrated policy on the same val episodes (``measure_exit_mix``); exports carry it, so an
early-exit variant priced without an agent's depth trace leaves where the trained agent does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from edgenav.env.episodes import Episode, EpisodeDataset
from edgenav.errors import EdgeNavError
from edgenav.model.evaluate import evaluate
from edgenav.model.exits import MAX_ENTROPY
from edgenav.model.lam import NavLAM
from edgenav.model.policies import EntropyExit, StaticExit, calibrate_static, make_policy
from edgenav.model.variant_table import VARIANTS

TAU_GRID = (0.1, 0.25, 0.4, 0.6, 0.8, 1.0)  # nats, within (0, ln 4]
F_BETA = 2.0


@dataclass(frozen=True)
class TauPoint:
    tau: float | None  # None: full depth
    success_rate: float
    spl: float
    mean_layers: float
    exit_ratio: float
    saved: float = 0.0
    kept: float = 1.0
    score: float = 0.0

    def as_dict(self) -> dict:
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in vars(self).items()}


def f_beta(saved: float, kept: float, beta: float = F_BETA) -> float:
    b2 = beta * beta
    denom = b2 * saved + kept
    return (1 + b2) * saved * kept / denom if denom > 0 else 0.0


def _point(lam, policy, episodes, dataset, num_envs, tau) -> TauPoint:
    res = evaluate("lam", episodes, dataset, lam=lam, policy=policy, num_envs=num_envs,
                   desc=f"tau {tau}" if tau is not None else "full depth")  # fmt: skip
    s = res.summary()
    layers = [x for r in res.records for x in r.steps["exit_layer"]]
    return TauPoint(tau, s["success_rate"], s["spl"], float(np.mean(layers)), s["exit_ratio"])


def sweep_tau(
    lam: NavLAM,
    dataset: EpisodeDataset,
    episodes: Sequence[Episode],
    grid: Sequence[float] = TAU_GRID,
    num_envs: int = 32,
) -> tuple[float, list[TauPoint]]:
    """(chosen tau, every point incl. full depth) by the F_beta criterion above."""
    bad = [t for t in grid if not 0 < t <= MAX_ENTROPY]
    if bad:
        raise EdgeNavError(f"tau grid {bad} outside (0, ln 4]")
    full = _point(lam, make_policy("none"), episodes, dataset, num_envs, None)
    points = [full]
    for tau in grid:
        p = _point(lam, EntropyExit(tau), episodes, dataset, num_envs, tau)
        saved = 1.0 - p.mean_layers / lam.num_layers
        kept = min(1.0, p.success_rate / full.success_rate) if full.success_rate > 0 else 0.0
        points.append(TauPoint(**{**vars(p), "saved": saved, "kept": kept,
                                  "score": f_beta(saved, kept)}))  # fmt: skip
    return choose_tau(points), points


def choose_tau(points: Sequence[TauPoint]) -> float:
    """The highest F_beta score among the swept points (full depth excluded); ties: smaller tau."""
    best = max((p for p in points if p.tau is not None), key=lambda p: (round(p.score, 9), -p.tau))
    return float(best.tau)


def static_for_budget(
    lam: NavLAM,
    dataset: EpisodeDataset,
    episodes: Sequence[Episode],
    budget_layers: float,
    num_envs: int = 32,
) -> StaticExit:
    """DeeR-VLA thresholds whose mean depth on the model's own val states is <= the budget (or
    the shallowest DeeR can reach, when tau's depth is below its first decision point)."""
    frames = []

    def keep(obs, slots):
        frames.append(lam.prepare(obs))

    from edgenav.env.runner import run_episodes
    from edgenav.model.agent import LAMAgent
    from edgenav.model.evaluate import env_config

    agent = LAMAgent(lam, make_policy("none"), num_envs)
    with torch.no_grad():
        run_episodes(dataset, episodes, agent, num_envs, env_config(), observe=keep,
                     desc="deer-vla states")  # fmt: skip
        logits = torch.cat([lam(*f) for f in frames])
    if not math.isfinite(budget_layers):
        raise EdgeNavError(f"static budget {budget_layers} layers is not finite")
    return calibrate_static(logits, lam.exit_layers, lam.num_layers, budget_layers, nearest=True)


def measure_exit_mix(
    trained, dataset: EpisodeDataset, episodes: Sequence[Episode], num_envs: int = 32
) -> dict[str, dict]:
    """Per variant with an exit policy: the fraction of val steps that leave at each exit layer
    (the rest run full depth) under its calibrated policy, as a manifest ``exit_mix``."""
    out = {}
    for name, spec in VARIANTS.items():
        if not spec.exit_layers:
            continue
        res = evaluate("lam", episodes, dataset, lam=trained.model(name),
                       policy=trained.policy(name), num_envs=num_envs,
                       desc=f"{name} exit mix")  # fmt: skip
        layers = np.concatenate([np.asarray(r.steps["exit_layer"]) for r in res.records])
        probs = [round(float(np.mean(layers == e)), 5) for e in trained.meta["exit_layers"]]
        out[name] = {
            "probs": probs,
            "source": f"{name} of the trained LAM on {len(episodes)} val episodes, "
            f"{len(layers)} steps",
        }
    return out
