"""The seven variants compared everywhere (CLI, files, tables): weights x adapters x exits.

| name         | weights                       | adapters                 | exits  |
|--------------|-------------------------------|--------------------------|--------|
| fp16         | FP16                          | full fine-tune           | none   |
| deer-vla     | INT8 w8a8                     | full fine-tune           | static |
| int8-ptq     | INT8 w8a8, calibrated PTQ     | full fine-tune           | none   |
| gptq-4bit    | GPTQ 4-bit, group 128         | none                     | none   |
| static-qlora | NF4 block 64, double quant    | LoRA r=64 a=16 on q, v   | none   |
| edgenav-qe   | NF4 block 64, double quant    | LoRA r=64 a=16 on q, v   | dee    |
| only-dee     | FP16                          | full fine-tune           | dee    |

Quantized = the seven linears of every decoder layer (the 7B's 6.5B of 7.5B parameters); the
vision towers, projector, token embedding and the action heads stay FP16, as bitsandbytes'
QLoRA recipe keeps heads in high precision. On the CPU the "FP16" weights are FP16-rounded
values held in float32 (CPU kernels are float32), so torch and onnxruntime agree on the numbers.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import torch
from torch import Tensor
from tqdm import tqdm

from edgenav.errors import EdgeNavError
from edgenav.model.checkpoint import load_state, read_state
from edgenav.model.exits import DEFAULT_EXIT_LAYERS
from edgenav.model.lam import NavLAM, build_lam, random_observations
from edgenav.model.policies import ExitPolicy, calibrate_static, make_policy
from edgenav.model.variant_table import (  # the torch-free table, re-exported here
    DECODER_LINEARS,
    DEE_TAU,
    LORA,
    STATIC_BUDGET,
    VARIANTS,
    Variant,
    get_variant,
)
from edgenav.quant import add_lora, gptq_quantize_model, quantize_model_nf4
from edgenav.quant.int8 import calibrate, quantize_model_int8
from orin_emu.registry import Registry

__all__ = [
    "DECODER_LINEARS",
    "DEE_TAU",
    "LORA",
    "STATIC_BUDGET",
    "VARIANTS",
    "Variant",
    "WEIGHTS",
    "WeightFormat",
    "build_variant",
    "calibration_batches",
    "get_variant",
    "variant_policy",
]

Batches = list[tuple[Tensor, Tensor]]


def calibration_batches(
    lam: NavLAM, n: int = 32, batch: int = 8, seed: int = 0, observations: dict | None = None
) -> Batches:
    """(pixels, prompt ids) batches: ``observations`` (e.g. ``agent.expert_observations`` from
    the env) or, without them, random env-shaped ones (Habitat keys and dtypes, 160x120)."""
    if observations is None:
        observations = random_observations(lam.config, n, seed=seed)
    total = len(observations["rgb"])
    return [
        lam.prepare({k: v[i : i + batch] for k, v in observations.items()})
        for i in range(0, total, batch)
    ]


def _fp16(lam: NavLAM, calib: Batches) -> NavLAM:
    """Round every weight to FP16 and keep float32 compute (what a CPU runs)."""
    with torch.no_grad():
        for p in lam.parameters():
            p.copy_(p.half().float())
    return lam


def _nf4(lam: NavLAM, calib: Batches) -> NavLAM:
    return quantize_model_nf4(lam, targets=DECODER_LINEARS, blocksize=64, double_quant=True)


def _gptq4(lam: NavLAM, calib: Batches) -> NavLAM:
    """GPTQ layer by layer (as the reference does): each decoder layer is calibrated on the
    hidden states the already-quantized layers below it produce, so the cost is linear in depth."""
    _fp16(lam, calib)  # the float parts are FP16 like everywhere else
    with torch.no_grad():
        hidden = [lam.embed(*b) for b in calib]
    cos, sin = lam.backbone.rope(hidden[0].shape[1])
    for layer in tqdm(lam.backbone.layers, desc="gptq layers", disable=None, leave=False):
        gptq_quantize_model(
            layer, hidden, group_size=128, targets=DECODER_LINEARS,
            forward=lambda m, h: m(h, cos, sin),
        )  # fmt: skip
        with torch.no_grad():
            hidden = [layer(h, cos, sin)[0] for h in hidden]
    return lam


def _w8a8(lam: NavLAM, calib: Batches) -> NavLAM:
    """Static w8a8: per-channel int8 weights, one calibrated (MSE clip) scale per linear input."""
    _fp16(lam, calib)
    forward = lambda m, b: m(*b)  # noqa: E731
    scales = calibrate(lam, calib, method="mse", targets=DECODER_LINEARS, forward=forward)
    return quantize_model_int8(lam, scales, targets=DECODER_LINEARS)


@dataclass(frozen=True)
class WeightFormat:
    """How decoder linears are stored: the function that converts a float LAM to the format,
    and whether it needs calibration data (GPTQ's Hessians, INT8's activation scales: such
    models take tens of seconds to build, so ``TrainedLAM`` caches them)."""

    name: str
    quantize: Callable[[NavLAM, Batches], NavLAM]
    calibrated: bool = False


WEIGHTS: Registry[WeightFormat] = Registry("weight format")
for _format in (
    WeightFormat("fp16", _fp16),
    WeightFormat("nf4", _nf4),
    WeightFormat("gptq4", _gptq4, calibrated=True),
    WeightFormat("w8a8", _w8a8, calibrated=True),
):
    WEIGHTS.register(_format)


def build_variant(
    name: str,
    arch: str = "nano",
    checkpoint: str | None = None,
    calib: Batches | None = None,
    exit_layers: Iterable[int] = DEFAULT_EXIT_LAYERS,
    seed: int = 0,
    lora_r: int = LORA["r"],
) -> NavLAM:
    """The variant's model: float LAM (+ checkpoint) -> quantized decoder -> adapters.

    ``checkpoint``: safetensors of the float LAM; LoRA adapter keys in it (a trained QLoRA
    model's adapters) are loaded after the adapters are attached. ``lora_r``: the adapters'
    rank (the paper's 64; the LoRA-rank sweep trains others).
    """
    variant = get_variant(name)
    lam = build_lam(arch, tuple(exit_layers), seed=seed)
    base, adapters = _split_checkpoint(checkpoint)
    if base is not None:
        load_state(lam, base, checkpoint)
    weights = WEIGHTS.get(variant.weights)
    if weights.calibrated and calib is None:
        calib = calibration_batches(lam, seed=seed)
    lam = weights.quantize(lam, calib or [])
    if variant.adapters == "lora":
        add_lora(lam, r=lora_r, alpha=LORA["alpha"], targets=LORA["targets"])
    if adapters:
        if variant.adapters != "lora":
            raise EdgeNavError(f"checkpoint {checkpoint} holds LoRA adapters; {name} has none")
        load_state(lam, adapters, checkpoint, subset=is_lora_key)
    _set_trainable(lam, variant.adapters)
    lam.variant = variant
    return lam.eval()


def _set_trainable(lam: NavLAM, adapters: str) -> None:
    """full: every float weight; lora: adapters + action heads (peft froze everything else);
    none: action heads only. The heads are new for navigation, so they always train."""
    if adapters != "full":
        for name, p in lam.named_parameters():
            p.requires_grad_(adapters == "lora" and is_lora_key(name))
    for head in (*lam.exits, lam.final_head):
        head.requires_grad_(True)


def is_lora_key(key: str) -> bool:
    return ".lora_" in key


def _split_checkpoint(path: str | None) -> tuple[dict | None, dict]:
    """(float LAM weights, LoRA adapter weights) of a checkpoint of the float model, saved with
    or without peft's adapters (peft renames a wrapped base weight ``X.base_layer.weight``)."""
    if path is None:
        return None, {}
    state = read_state(path)
    adapters = {k: v for k, v in state.items() if is_lora_key(k)}
    base = {k.replace(".base_layer.", "."): v for k, v in state.items() if not is_lora_key(k)}
    return base, adapters


def variant_policy(
    lam: NavLAM, calib: Batches | None = None, tau: float = DEE_TAU, budget=STATIC_BUDGET
) -> ExitPolicy:
    """The variant's exit policy; static thresholds are calibrated on ``calib`` for the budget."""
    kind = lam.variant.exits
    if kind == "dee":
        return make_policy("dee", tau=tau)
    if kind == "static":
        with torch.no_grad():
            logits = torch.cat([lam(*b) for b in (calib or calibration_batches(lam))])
        return calibrate_static(logits, lam.exit_layers, lam.num_layers, budget * lam.num_layers)
    return make_policy(kind)
