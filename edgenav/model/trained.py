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

import hashlib
import json
import warnings
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from edgenav.errors import EdgeNavError
from edgenav.model.checkpoint import load_state, read_state
from edgenav.model.lam import NavInput, NavLAM, build_lam
from edgenav.model.policies import EntropyExit, ExitPolicy, StaticExit, make_policy
from edgenav.model.variants import LORA, WEIGHTS, Batches, build_variant, get_variant, is_lora_key
from edgenav.paths import SHIPPED_LAM, cache_root
from edgenav.quant.checkpoint import load_quantized, save_quantized

FILES = ("lam.json", "stage1.safetensors", "stage2.safetensors", "calib.npz")
_ROOT = Path(__file__).resolve().parents[1]
QUANT_CODE = tuple(_ROOT / p for p in ("quant/gptq.py", "quant/int8.py", "model/variants.py"))


@dataclass(frozen=True)
class TrainedLAM:
    root: Path

    @classmethod
    def open(cls, root: str | Path | None = None) -> TrainedLAM:
        root = SHIPPED_LAM if root is None else Path(root)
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
        """The variant's LAM built from this folder (eval mode).

        GPTQ and INT8 calibration take tens of seconds on a CPU, so their result is cached in
        ``$EDGENAV_CACHE/trained`` keyed by the checkpoint, the calibration inputs and the
        quantization code; a damaged cache file is rebuilt."""
        spec = get_variant(variant)
        if WEIGHTS.get(spec.weights).calibrated:
            lam = self._calibrated(spec)
        else:
            lam = build_variant(spec.name, self.meta["arch"], str(self.stage1),
                                exit_layers=self.meta["exit_layers"],
                                lora_r=self.lora_r)  # fmt: skip
        if spec.adapters == "lora":
            path = self.root / "stage2.safetensors"
            state = read_state(path)
            load_state(lam, state, str(path), subset=lambda k: k in state)
            if not any(is_lora_key(k) for k in state):
                raise EdgeNavError(f"{path}: holds no LoRA adapters")
        return lam.eval()

    @property
    def stage1(self) -> Path:
        return self.root / "stage1.safetensors"

    def _calibrated(self, spec) -> NavLAM:
        key = hashlib.sha256()
        for part in (self.stage1, self.root / "calib.npz", *QUANT_CODE):
            key.update(part.read_bytes())
        key.update(f"{spec.weights}/{self.meta['exit_layers']}".encode())
        path = cache_root() / "trained" / f"{spec.weights}-{key.hexdigest()[:24]}.safetensors"
        if path.is_file():
            try:
                lam = load_quantized(build_lam(self.meta["arch"], self.meta["exit_layers"]), path)
                lam.variant = spec
                return lam
            except (EdgeNavError, RuntimeError, KeyError) as err:
                warnings.warn(f"rebuilding damaged cache file {path} ({err})", stacklevel=2)
        layers = self.meta["exit_layers"]
        lam = build_variant(spec.name, self.meta["arch"], str(self.stage1),
                            calib=self.calibration(), exit_layers=layers)  # fmt: skip
        path.parent.mkdir(parents=True, exist_ok=True)
        save_quantized(lam, path)
        return lam

    def policy(self, variant: str, tau: float | None = None) -> ExitPolicy:
        """The variant's exit policy with the calibrated tau / thresholds (``tau`` overrides)."""
        kind = get_variant(variant).exits
        if kind == "dee":
            return EntropyExit(self.tau if tau is None else tau)
        if kind == "static":
            return StaticExit(self.meta["static_thresholds"])
        return make_policy(kind)
