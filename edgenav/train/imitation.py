"""Supervised steps on an imitation buffer with the multi-exit loss, logged and resumable.

Loss: L_final + sum_k alpha_k L_exit,k (``exits.multi_exit_loss``) with alpha_k = 1 - l_k / L
(``exits.exit_weights``: 0.75, 0.5, 0.25 for exits 6, 12, 18 of 24). Shallow heads weigh most
because the entropy gate relies on them most and they are the hardest to make confident; all
heads train the backbone jointly (detaching them would protect the final head but weaken early
exits). Steps where the expert changes its action are weighted ``inflection`` x (Habitat-Web's
inflection weighting, Ramrakhya et al. 2022): they are the decisions (turn here, stop here), and
runs of the same action would otherwise dominate the loss. Classes are NOT re-weighted: up-
weighting the rare STOP moves the decision boundary, and one premature STOP ends an episode.

Progress: a tqdm bar with rate and ETA; every ``log_every`` steps a CSV row (and TensorBoard
scalars when tensorboard is installed) beside the checkpoint.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from edgenav.model.exits import exit_weights, multi_exit_loss
from edgenav.model.lam import NavLAM
from edgenav.train.data import ImitationBuffer

CSV_FIELDS = ("stage", "round", "step", "loss", "acc_final", "acc_exits", "lr", "samples_per_s")


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up then cosine decay (per training phase)."""

    lr: float = 2e-3  # assumption: a 1.7M-parameter model from scratch tolerates a high rate
    weight_decay: float = 0.01
    batch: int = 128
    warmup: int = 100
    grad_clip: float = 1.0
    log_every: int = 50
    mirror: bool = True  # left-right mirrored samples (data.ImitationBuffer.batch)
    inflection: float = 3.0  # weight of steps where the expert's action changes


class CurveLog:
    """Training curves: CSV always, TensorBoard event files when tensorboard is installed."""

    def __init__(self, out_dir: Path):
        self.path = out_dir / "curves.csv"
        fresh = not self.path.is_file()
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 (closed in close())
        self._csv = csv.DictWriter(self._file, CSV_FIELDS)
        if fresh:
            self._csv.writeheader()
        try:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(out_dir / "tensorboard"))
        except ImportError:
            self._tb = None

    def write(self, row: dict, global_step: int) -> None:
        self._csv.writerow(row)
        self._file.flush()
        if self._tb is not None:
            for key in ("loss", "acc_final", "acc_exits", "lr"):
                self._tb.add_scalar(f"{row['stage']}/{key}", row[key], global_step)

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def trainable(lam: NavLAM) -> list[torch.nn.Parameter]:
    return [p for p in lam.parameters() if p.requires_grad]


def make_optimizer(lam: NavLAM, cfg: OptimConfig, total_steps: int):
    opt = torch.optim.AdamW(trainable(lam), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def factor(step: int) -> float:
        if step < cfg.warmup:
            return (step + 1) / cfg.warmup
        t = (step - cfg.warmup) / max(1, total_steps - cfg.warmup)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def train_steps(
    lam: NavLAM,
    buffer: ImitationBuffer,
    opt,
    sched,
    steps: range,
    cfg: OptimConfig,
    rng: np.random.Generator,
    log: CurveLog,
    tag: dict,
    on_checkpoint=None,
    checkpoint_every: int = 500,
) -> dict:
    """SGD steps ``steps`` (a range of global step numbers, so a resumed run continues the
    count) on uniformly drawn minibatches; returns the last logged row."""
    lam.train()
    alphas = exit_weights(lam.exit_layers, lam.num_layers)
    row, acc, t0, seen = {}, [], time.perf_counter(), 0
    for step in tqdm(steps, desc=f"{tag['stage']} round {tag['round']}", unit="step",
                     disable=None, leave=False):  # fmt: skip
        rows = rng.integers(0, len(buffer), cfg.batch)
        flip = rng.random(cfg.batch) < 0.5 if cfg.mirror else None
        inp, y = buffer.batch(rows, flip)
        w = torch.where(torch.from_numpy(buffer.inflection[rows]), cfg.inflection, 1.0)
        logits = lam(*inp.tensors())
        loss = multi_exit_loss(logits[:, -1], list(logits[:, :-1].unbind(1)), y, alphas, w)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable(lam), cfg.grad_clip)
        opt.step()
        sched.step()
        with torch.no_grad():
            pred = logits.argmax(-1)
            acc.append([float(loss), *(pred == y[:, None]).float().mean(0).tolist()])
        seen += cfg.batch
        if (step + 1) % cfg.log_every == 0 or step + 1 == steps.stop:
            a = np.mean(acc, axis=0)
            row = {**tag, "step": step + 1, "loss": round(float(a[0]), 5),
                   "acc_final": round(float(a[-1]), 4),
                   "acc_exits": round(float(a[1:-1].mean()), 4),
                   "lr": float(sched.get_last_lr()[0]),
                   "samples_per_s": round(seen / (time.perf_counter() - t0), 1)}  # fmt: skip
            log.write(row, step + 1)
            acc, t0, seen = [], time.perf_counter(), 0
        if on_checkpoint is not None and (step + 1) % checkpoint_every == 0:
            on_checkpoint(step + 1)
    lam.eval()
    return row
