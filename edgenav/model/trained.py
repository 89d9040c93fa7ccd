"""Trained LAMs: a folder of checkpoints + config, and the seven variants built from it.

A trained folder (what ``edgenav train --out DIR`` writes; the repository ships one under
``edgenav/data/lam``) holds:

- ``stage1.safetensors``: the full-precision LAM after DAgger imitation (every weight);
- ``stage2.safetensors``: the QLoRA stage, LoRA adapters + exit/final heads trained on the
  frozen NF4 backbone (NF4 codes are re-derived from stage 1 at load: deterministic and cheap,
  so they are not stored);
- ``calib.npz``: expert-path inputs from the train split on which GPTQ and INT8 calibrate;
- ``lam.json``: architecture, exit layers, the calibrated tau and DeeR-VLA thresholds, and how
  training went (seeds, data sizes, wall time, validation numbers).

Each variant comes from these exactly as ``variants.py``'s table says: fp16 and only-dee are
stage 1 rounded to FP16; int8-ptq and deer-vla are stage 1 quantized w8a8 (calibrated);
gptq-4bit is stage 1 through GPTQ with its stage-1 heads (no adapters); static-qlora and
edgenav-qe are NF4(stage 1) + the stage-2 adapters and heads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from edgenav.errors import EdgeNavError
from edgenav.model.checkpoint import load_state, read_state
from edgenav.model.lam import NavInput, NavLAM
from edgenav.model.policies import EntropyExit, ExitPolicy, StaticExit, make_policy
from edgenav.model.variants import LORA, Batches, build_variant, get_variant, is_lora_key

SHIPPED = Path(__file__).resolve().parents[1] / "data" / "lam"
FILES = ("lam.json", "stage1.safetensors", "stage2.safetensors", "calib.npz")


@dataclass(frozen=True)
class TrainedLAM:
    root: Path

    @classmethod
    def open(cls, root: str | Path | None = None) -> TrainedLAM:
        root = SHIPPED if root is None else Path(root)
        missing = [f for f in FILES if not (root / f).is_file()]
        if missing:
            raise EdgeNavError(f"{root}: not a trained LAM folder (missing {', '.join(missing)})")
        return cls(root)

    @cached_property
    def meta(self) -> dict:
        path = self.root / "lam.json"
        try:
            meta = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise EdgeNavError(f"{path}: unreadable ({err})") from None
        for key in ("arch", "exit_layers", "tau", "static_thresholds"):
            if key not in meta:
                raise EdgeNavError(f"{path}: missing key {key!r}")
        return meta

    @property
    def tau(self) -> float:
        return float(self.meta["tau"])

    @property
    def lora_r(self) -> int:
        """The stage-2 adapters' rank (``lora_r`` in lam.json; the paper's 64 by default)."""
        return int(self.meta.get("lora_r", LORA["r"]))

    def calibration(self, batch: int = 16) -> Batches:
        """GPTQ/INT8 calibration batches (pixels, ids, map) from ``calib.npz``."""
        path = self.root / "calib.npz"
        try:
            with np.load(path) as d:
                inp = NavInput(*(torch.from_numpy(d[k]) for k in ("frame", "egomap", "ids")))
        except (OSError, KeyError, ValueError) as err:
            raise EdgeNavError(f"{path}: unreadable calibration inputs ({err})") from None
        n = len(inp.ids)
        return [
            NavInput(inp.frame[i : i + batch], inp.egomap[i : i + batch], inp.ids[i : i + batch])
            .tensors()
            for i in range(0, n, batch)
        ]  # fmt: skip

    def model(self, variant: str) -> NavLAM:
        """The variant's LAM built from this folder (eval mode)."""
        spec = get_variant(variant)
        calib = self.calibration() if spec.weights in ("gptq4", "w8a8") else None
        lam = build_variant(spec.name, self.meta["arch"], str(self.root / "stage1.safetensors"),
                            calib=calib, exit_layers=self.meta["exit_layers"],
                            lora_r=self.lora_r)  # fmt: skip
        if spec.adapters == "lora":
            path = self.root / "stage2.safetensors"
            state = read_state(path)
            load_state(lam, state, str(path), subset=lambda k: k in state)
            if not any(is_lora_key(k) for k in state):
                raise EdgeNavError(f"{path}: holds no LoRA adapters")
        return lam.eval()

    def policy(self, variant: str, tau: float | None = None) -> ExitPolicy:
        """The variant's exit policy with the calibrated tau / thresholds (``tau`` overrides)."""
        kind = get_variant(variant).exits
        if kind == "dee":
            return EntropyExit(self.tau if tau is None else tau)
        if kind == "static":
            return StaticExit(self.meta["static_thresholds"])
        return make_policy(kind)
