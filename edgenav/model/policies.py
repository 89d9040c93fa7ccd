"""Exit policies: which exit head ends a step, decided head by head as the backbone runs.

A policy sees the logits of exit head ``k`` (and of the head before it) for the samples still
running and returns which of them stop there; the final head always stops the rest. The LAM's
``act`` runs the backbone only for the samples that have not stopped, so depth really varies.
``run_offline`` replays the same decisions on precomputed logits of every head (calibration,
evaluation), so both paths share one decision rule.

- ``dee`` (EdgeNav-QE): stop at the first head whose action entropy H(p) <= tau.
- ``static`` (DeeR-VLA): stop at head k >= 2 when ||p_k - p_{k-1}||_2 <= T_k (the L2 distance
  between the action probability vectors stands in for DeeR's L2 on continuous actions). The
  first head has no predecessor, so it only serves as the reference for the second.
- ``none``: full depth.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from edgenav.errors import EdgeNavError
from edgenav.model.exits import MAX_ENTROPY, entropy
from orin_emu.atomic import atomic_write


@dataclass
class PolicyStep:
    """One decision per observation: action, the layer it left at, entropy of every head run.

    ``entropies[i, k]`` is NaN for heads that sample ``i`` never reached.
    """

    action: torch.Tensor  # [B] int64
    exit_layer: torch.Tensor  # [B] int64, 1-based; num_layers = full depth
    entropies: torch.Tensor  # [B, K + 1] float32
    logits: torch.Tensor  # [B, 4] logits of the head that decided


class ExitPolicy:
    """Full depth: the base class never stops early (the ``none`` policy)."""

    name = "none"

    def exit_mask(
        self, k: int, logits: torch.Tensor, prev_logits: torch.Tensor | None
    ) -> torch.Tensor:
        return torch.zeros(logits.shape[0], dtype=torch.bool)


class EntropyExit(ExitPolicy):
    """DEE: the first head that is confident enough (H <= tau nats) answers."""

    name = "dee"

    def __init__(self, tau: float):
        if not 0.0 < float(tau) <= MAX_ENTROPY:
            raise EdgeNavError(f"dee tau={tau} outside (0, ln 4 = {MAX_ENTROPY:.4f}] nats")
        self.tau = float(tau)

    def exit_mask(self, k, logits, prev_logits):
        return entropy(logits) <= self.tau


class StaticExit(ExitPolicy):
    """DeeR-VLA: stop when two consecutive heads agree within T_k (thresholds[k-1] for head k)."""

    name = "static"

    def __init__(self, thresholds: Sequence[float]):
        self.thresholds = [float(t) for t in thresholds]
        if any(math.isnan(t) for t in self.thresholds):
            raise EdgeNavError(f"static thresholds {self.thresholds} contain NaN")

    def exit_mask(self, k, logits, prev_logits):
        if prev_logits is None:
            return torch.zeros(logits.shape[0], dtype=torch.bool)
        if k - 1 >= len(self.thresholds):
            raise EdgeNavError(f"static policy has {len(self.thresholds)} thresholds, head {k}")
        return agreement_distance(logits, prev_logits) <= self.thresholds[k - 1]


def agreement_distance(logits: torch.Tensor, prev_logits: torch.Tensor) -> torch.Tensor:
    """L2 distance between the two heads' action probability vectors (0..sqrt 2)."""
    return (logits.float().softmax(-1) - prev_logits.float().softmax(-1)).norm(dim=-1)


POLICIES: dict[str, Callable[..., ExitPolicy]] = {
    "none": ExitPolicy,
    "dee": EntropyExit,
    "static": StaticExit,
}


def make_policy(name: str, **kwargs) -> ExitPolicy:
    if name not in POLICIES:
        raise EdgeNavError(f"unknown exit policy {name!r}; valid: {', '.join(POLICIES)}")
    return POLICIES[name](**kwargs)


def run_offline(
    policy: ExitPolicy, head_logits: torch.Tensor, exit_layers: Sequence[int], num_layers: int
) -> PolicyStep:
    """Replay ``policy`` on logits of every head [B, K + 1, 4] (K exits, then the final head)."""
    batch, heads = head_logits.shape[:2]
    layers = [*exit_layers, num_layers]
    if heads != len(layers):
        raise EdgeNavError(f"{heads} heads of logits for exit layers {list(exit_layers)} + final")
    decider = DecisionLog(batch, layers)
    alive = torch.arange(batch)
    prev = None
    for k in range(heads):
        logits = head_logits[alive, k]
        keep = decider.record(policy, k, alive, logits, prev)
        alive, prev = alive[keep], logits[keep]
        if alive.numel() == 0:
            break
    return decider.result()


class DecisionLog:
    """Book-keeping shared by the online (LAM) and offline loops: who stopped where."""

    def __init__(self, batch: int, layers: Sequence[int]):
        self.layers = list(layers)
        self.action = torch.full((batch,), -1, dtype=torch.int64)
        self.exit_layer = torch.full((batch,), -1, dtype=torch.int64)
        self.entropies = torch.full((batch, len(layers)), float("nan"))
        self.logits = torch.zeros(batch, 4)

    def record(
        self,
        policy: ExitPolicy,
        k: int,
        alive: torch.Tensor,
        logits: torch.Tensor,
        prev: torch.Tensor | None,
    ) -> torch.Tensor:
        """Note head ``k``'s verdict on the ``alive`` samples; return the mask of who runs on."""
        logits = logits.detach().float()
        self.entropies[alive, k] = entropy(logits)
        if k == len(self.layers) - 1:
            stop = torch.ones_like(alive, dtype=torch.bool)
        else:
            stop = policy.exit_mask(k, logits, prev)
        done = alive[stop]
        self.action[done] = logits[stop].argmax(-1)
        self.exit_layer[done] = self.layers[k]
        self.logits[done] = logits[stop]
        return ~stop

    def result(self) -> PolicyStep:
        return PolicyStep(self.action, self.exit_layer, self.entropies, self.logits)


def target_fractions(ratio: float, num_points: int) -> np.ndarray:
    """DeeR-VLA's budget shape: fraction stopping at decision point k proportional to r^k."""
    weights = ratio ** np.arange(1, num_points + 1, dtype=np.float64)
    return weights / weights.sum()


def static_thresholds(head_logits: torch.Tensor, fractions: Sequence[float]) -> list[float]:
    """Greedy DeeR-VLA thresholds: T_k lets floor(N p_k) of the not-yet-stopped samples stop.

    ``head_logits`` [N, K + 1, 4]; decision points are heads 1..K (head 0 is only a reference),
    so ``fractions`` has K entries; the last (final head) threshold is infinite.
    """
    n, heads = head_logits.shape[:2]
    if len(fractions) != heads - 1:
        raise EdgeNavError(f"{len(fractions)} exit fractions for {heads - 1} decision points")
    alive = torch.arange(n)
    thresholds = []
    for k in range(1, heads - 1):
        dist = agreement_distance(head_logits[alive, k], head_logits[alive, k - 1])
        count = min(math.floor(n * fractions[k - 1]), alive.numel())
        threshold = _cut(dist.sort().values, count)
        thresholds.append(threshold)
        alive = alive[dist > threshold]
    return [*thresholds, math.inf]


def _cut(sorted_dist: torch.Tensor, count: int) -> float:
    """A threshold that lets exactly the ``count`` smallest pass: midway to the next one, so
    rounding noise between batched and unbatched runs cannot move a sample across it."""
    if count == 0:
        return -math.inf
    if count == sorted_dist.numel():
        return float(sorted_dist[-1])
    return float(sorted_dist[count - 1] + sorted_dist[count]) / 2


def calibrate_static(
    head_logits: torch.Tensor,
    exit_layers: Sequence[int],
    num_layers: int,
    budget_layers: float,
    ratios: Sequence[float] = tuple(np.geomspace(0.05, 20.0, 121)),
    nearest: bool = False,
) -> StaticExit:
    """The thresholds whose mean depth on ``head_logits`` is the largest within the budget.

    Compute is counted in decoder layers run per step (exit heads are ~0.1% of a layer at 7B).
    DeeR-VLA cannot leave before its first decision point (the second head, compared with the
    first), so small budgets can be out of reach: an error, or with ``nearest`` the shallowest
    thresholds there are.
    """
    best: tuple[float, StaticExit] | None = None
    shallowest: tuple[float, StaticExit] | None = None
    for ratio in ratios:
        policy = StaticExit(
            static_thresholds(head_logits, target_fractions(ratio, len(exit_layers)))
        )
        depth = run_offline(policy, head_logits, exit_layers, num_layers).exit_layer.float().mean()
        if depth <= budget_layers and (best is None or depth > best[0]):
            best = (float(depth), policy)
        if shallowest is None or depth < shallowest[0]:
            shallowest = (float(depth), policy)
    if best is None and not nearest:
        raise EdgeNavError(f"no static thresholds meet a budget of {budget_layers} layers/step")
    return (best or shallowest)[1]


def write_depth_trace(path: str | Path, exit_layers: Sequence[int] | torch.Tensor) -> Path:
    """One exit layer (1-based integer) per line, as ``edgenav emulate --depth-trace`` reads."""
    path = Path(path)
    values = [
        int(x) for x in (exit_layers.tolist() if torch.is_tensor(exit_layers) else exit_layers)
    ]
    if any(v < 1 for v in values):
        raise EdgeNavError(f"{path}: exit layers must be >= 1, got {min(values)}")
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, "".join(f"{v}\n" for v in values))
