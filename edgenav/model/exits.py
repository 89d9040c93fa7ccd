"""Exit heads, action entropy and the multi-exit training loss.

An exit head maps the hidden state of the LAST token after decoder layer ``l`` to logits over
the four ObjectNav actions (STOP, FORWARD, LEFT, RIGHT). The last token is the one that has
attended to every vision patch, the goal and the history (causal attention), so it is the pooled
summary the final head reads too; pooling over all tokens would break that symmetry.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from edgenav.errors import EdgeNavError
from edgenav.model.variant_table import EXIT_LAYERS

ACTIONS: tuple[str, ...] = ("STOP", "FORWARD", "LEFT", "RIGHT")
NUM_ACTIONS = len(ACTIONS)
MAX_ENTROPY = math.log(NUM_ACTIONS)  # ln 4: the entropy of the uniform distribution
HEAD_HIDDEN = 256  # the seed paper's exit MLP width
DEFAULT_EXIT_LAYERS: tuple[int, ...] = EXIT_LAYERS  # the variant table holds the one list


class ActionHead(nn.Module):
    """norm -> Linear(d, 256) -> SiLU -> Linear(256, 4): the paper's 2-layer exit MLP.

    Each exit head owns an RMSNorm because mid-network hidden states are un-normalised; the
    final head is the same MLP behind the backbone's own final norm (``NavLAM`` applies that
    norm itself and gives the final head ``nn.Identity``, so no weight is registered twice).
    """

    def __init__(self, dim: int, norm: nn.Module, hidden: int = HEAD_HIDDEN):
        super().__init__()
        self.norm = norm
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, NUM_ACTIONS)

    def forward(self, last_hidden: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.silu(self.fc1(self.norm(last_hidden))))


def check_exit_layers(exit_layers: Sequence[int], num_layers: int) -> tuple[int, ...]:
    """Exit layers are 1-based, strictly increasing and strictly inside the depth."""
    layers = tuple(int(x) for x in exit_layers)
    if any(b <= a for a, b in zip(layers, layers[1:], strict=False)):
        raise EdgeNavError(f"exit layers {list(layers)} must be strictly increasing")
    bad = [x for x in layers if not 1 <= x < num_layers]
    if bad:
        raise EdgeNavError(
            f"exit layer(s) {bad} outside 1..{num_layers - 1} for a {num_layers}-layer backbone"
        )
    return layers


def entropy(logits: torch.Tensor) -> torch.Tensor:
    """H(p) in nats of softmax(logits) over the last axis."""
    logp = F.log_softmax(logits.float(), dim=-1)
    return -(logp.exp() * logp).sum(-1)


def exit_weights(exit_layers: Sequence[int], num_layers: int) -> list[float]:
    """alpha_k = 1 - l_k / L: decreasing with depth (6, 12, 18 of 32 -> 0.81, 0.62, 0.44).

    Shallow heads get the most weight because they are the ones the policy relies on most and
    the hardest to train; the final head keeps weight 1 in the loss.
    """
    return [1.0 - layer / num_layers for layer in exit_layers]


def multi_exit_loss(
    final_logits: torch.Tensor,
    exit_logits: Sequence[torch.Tensor],
    targets: torch.Tensor,
    alphas: Sequence[float],
    sample_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_final + sum_k alpha_k L_exit,k: cross-entropy on expert actions, each sample's term
    optionally weighted (a weighted mean, e.g. inflection weighting)."""
    if len(alphas) != len(exit_logits):
        raise EdgeNavError(f"{len(alphas)} exit weights for {len(exit_logits)} exit heads")

    def ce(logits):
        per = F.cross_entropy(logits, targets, reduction="none")
        if sample_weight is None:
            return per.mean()
        return (per * sample_weight).sum() / sample_weight.sum()

    loss = ce(final_logits)
    for alpha, logits in zip(alphas, exit_logits, strict=True):
        loss = loss + alpha * ce(logits)
    return loss
